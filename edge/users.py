"""Users, roles and topic rules, one source for both broker backends.

The users file (``broker.users_file``, default ``/etc/edge/users``) has one line per account::

    <name>:<role>:<sensor or empty>:<hash>

``hash`` is Mosquitto's own PBKDF2-SHA512 format, ``$7$<iterations>$<salt b64>$<hash b64>``, so
the Mosquitto backend reads the same hashes from a generated ``password_file`` and the amqtt
plugin verifies them with ``hashlib``. Roles:

- anonymous (no account): read ``skeleton/corrected/#``, ``skeleton/raw/+``, ``skeleton/rig/#``,
  ``edge/info``, ``edge/status``, ``edge/calibration``; publish nothing;
- ``sensor``: that, and publish ``skeleton/raw/<its sensor>``;
- ``bridge``: that, and publish its own status on ``edge/bridges/<its name>``;
- ``daemon`` (edge's own account, made by the appliance: ``edge.accounts``): read raw frames,
  control requests, ``edge/#`` and the broker's counters (``$SYS/broker/#``), publish corrected
  frames, rig streams and every ``edge/`` topic it owns (info, status, calibration, control
  replies…);
- ``admin``: what anonymous may, read the broker's counters and ``edge/#``, publish
  ``edge/control`` and ``edge/bridges/#``.

A subscription is allowed only when every topic it could match is readable (``within``), so an
anonymous ``#`` is refused instead of silently leaking raw frames or control replies.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path

from edge import atomic
from edge.errors import ConfigError

ROLES = ("sensor", "bridge", "daemon", "admin")
ITERATIONS = 20_000  # PBKDF2-SHA512; ~10 ms per check here, once per CONNECT
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
INTERNAL = "_edge-"  # names edge keeps for its own accounts (edge.accounts), never a site's

READ_ALL = ("skeleton/corrected/#", "skeleton/raw/+", "skeleton/rig/#", "edge/info",
            "edge/status", "edge/calibration")
BROKER = ("edge/broker", "$SYS/broker/#")  # the broker's own counters and client count
RULES: dict[str | None, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # role: (may read, may write); "{sensor}" is the account's sensor, "{name}" its name
    None: (READ_ALL, ()),
    "sensor": (READ_ALL, ("skeleton/raw/{sensor}",)),
    "bridge": (READ_ALL, ("edge/bridges/{name}",)),
    "daemon": ((*READ_ALL, "edge/#", "$SYS/broker/#"),
               ("skeleton/corrected/#", "skeleton/rig/#", "edge/#")),
    "admin": ((*READ_ALL, "edge/#", "$SYS/broker/#"), ("edge/control", "edge/bridges/#")),
}


@dataclass(frozen=True)
class User:
    """One account."""

    name: str
    role: str
    sensor: str
    hash: str

    def line(self) -> str:
        return f"{self.name}:{self.role}:{self.sensor}:{self.hash}"


def hash_password(password: str, iterations: int = ITERATIONS, salt: bytes | None = None) -> str:
    """Mosquitto's ``$7$`` PBKDF2-SHA512 hash of ``password``."""
    salt = salt if salt is not None else os.urandom(12)
    digest = hashlib.pbkdf2_hmac("sha512", password.encode(), salt, iterations)
    return (f"$7${iterations}${base64.b64encode(salt).decode()}$"
            f"{base64.b64encode(digest).decode()}")


def verify(password: str, hashed: str) -> bool:
    """True when ``password`` matches a ``$7$`` hash (constant-time compare)."""
    parts = hashed.split("$")
    if len(parts) != 5 or parts[1] != "7":
        return False
    try:
        iterations = int(parts[2])
        salt, want = base64.b64decode(parts[3]), base64.b64decode(parts[4])
    except ValueError:
        return False
    got = hashlib.pbkdf2_hmac("sha512", password.encode(), salt, iterations)
    return hmac.compare_digest(got, want)


def new_password() -> str:
    """A random password that survives copying from a text file (22 url-safe characters)."""
    return secrets.token_urlsafe(16)


def check(name: str, role: str, sensor: str, internal: bool = False) -> None:
    """Refuse a bad account definition, naming what is wrong (``internal``: one of edge's own
    ``_edge-`` accounts, which a users file may not hold)."""
    if not _NAME.match(name):
        raise ConfigError(f"user name {name!r}: expected 1-64 of A-Z a-z 0-9 _ . -")
    if name.startswith(INTERNAL) != internal:
        raise ConfigError(f"user name {name!r}: names starting {INTERNAL} are edge's own")
    if role not in ROLES:
        raise ConfigError(f"role {role!r}: expected one of {', '.join(ROLES)}")
    if role == "sensor" and not _NAME.match(sensor):
        raise ConfigError(f"a sensor account needs --sensor NAME (the <sensor> of its topic), "
                          f"got {sensor!r}")
    if role != "sensor" and sensor:
        raise ConfigError(f"--sensor is only for role sensor, not {role}")


def load(path: str | os.PathLike[str]) -> dict[str, User]:
    """Read a users file; a malformed line is a ConfigError naming the file and line."""
    users: dict[str, User] = {}
    for lineno, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split(":", 3)
        if len(parts) != 4:
            raise ConfigError(f"{path}:{lineno}: expected name:role:sensor:hash")
        name, role, sensor, hashed = parts
        try:
            check(name, role, sensor)
        except ConfigError as exc:
            raise ConfigError(f"{path}:{lineno}: {exc}") from None
        users[name] = User(name, role, sensor, hashed)
    return users


def save(path: str | os.PathLike[str], users: dict[str, User]) -> None:
    """Write the users file atomically, readable by its owner and group only. A file replaced
    by root keeps its owner and group (the broker's service user must still read it)."""
    text = "# edge users: name:role:sensor:hash (edge users add/remove/list)\n"
    text += "".join(u.line() + "\n" for u in sorted(users.values(), key=lambda u: u.name))
    try:
        before = os.stat(path)
    except OSError:
        before = None
    atomic.write_text(path, text, mode=0o640)
    if before is not None and os.geteuid() == 0:
        os.chown(path, before.st_uid, before.st_gid)


def add(path: str | os.PathLike[str], name: str, role: str, sensor: str, password: str) -> User:
    """Add or replace an account."""
    check(name, role, sensor)
    p = Path(path)
    users = load(p) if p.exists() else {}
    users[name] = User(name, role, sensor, hash_password(password))
    save(p, users)
    return users[name]


def remove(path: str | os.PathLike[str], name: str) -> bool:
    """Remove an account; False when there was none."""
    p = Path(path)
    users = load(p) if p.exists() else {}
    if users.pop(name, None) is None:
        return False
    save(p, users)
    return True


# -- topic rules -----------------------------------------------------------------------------
def matches(pattern: str, topic: str) -> bool:
    """MQTT filter ``pattern`` (with + and #) matches the concrete ``topic``."""
    return within(topic, pattern)


def within(filt: str, pattern: str) -> bool:
    """Every topic ``filt`` can match is matched by ``pattern`` (both MQTT filters)."""
    f, p = filt.split("/"), pattern.split("/")
    for i, part in enumerate(p):
        if part == "#":
            return True
        if i >= len(f):
            return False
        if f[i] == "#":
            return False
        if part == "+":
            continue
        if f[i] == "+" or f[i] != part:
            return False
    return len(f) == len(p)


def _rules(user: User | None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    read, write = RULES[user.role if user else None]
    sensor, name = (user.sensor, user.name) if user else ("", "")
    return read, tuple(w.replace("{sensor}", sensor).replace("{name}", name) for w in write)


def may_publish(user: User | None, topic: str) -> bool:
    """May this account (None: anonymous) publish on ``topic``?"""
    if "+" in topic or "#" in topic:
        return False
    return any(matches(w, topic) for w in _rules(user)[1])


def may_subscribe(user: User | None, filt: str) -> bool:
    """May it subscribe to ``filt``: is everything the filter can match readable?"""
    return any(within(filt, r) for r in _rules(user)[0])


# -- who may connect -------------------------------------------------------------------------
ANONYMOUS_REFUSED = "anonymous_refused"  # CONNACK 5, not authorized
BAD_CREDENTIALS = "auth_failed"  # CONNACK 4, bad user name or password
_DUMMY: list[str] = []  # a hash to check unknown names against, so they take as long


@dataclass(frozen=True)
class Access:
    """The broker's view of the users file: ``users`` is None only for ``broker.open = true``
    (then anyone may connect and do anything, as before accounts)."""

    users: dict[str, User] | None
    allow_anonymous: bool = True

    @classmethod
    def load(cls, path: str | os.PathLike[str], allow_anonymous: bool = True,
             extra: dict[str, User] | None = None) -> Access:
        """Read ``broker.users_file`` (and add ``extra``, edge's own accounts); a missing or
        unreadable file is a ConfigError: an open broker is ``Access(None)``, asked for."""
        p = Path(path)
        try:
            found = load(p)
        except FileNotFoundError:
            raise ConfigError(f"broker.users_file = {str(p)!r} does not exist (edge users add, "
                              "or broker.open = true for a broker without accounts)") from None
        except OSError as exc:
            raise ConfigError(f"broker.users_file = {str(p)!r}: cannot read it "
                              f"({exc.strerror or exc})") from None
        return cls({**found, **(extra or {})}, allow_anonymous)

    @property
    def open(self) -> bool:
        return self.users is None

    def check(self, username: str | None, password: str | None) -> tuple[User | None, str | None]:
        """``(account or None for anonymous, None)`` when the client may connect, else
        ``(None, ANONYMOUS_REFUSED | BAD_CREDENTIALS)``. Runs PBKDF2 (~10 ms): call it off the
        event loop. A name given to an open broker is accepted as anonymous."""
        if self.users is None:
            return None, None
        if not username:
            return None, (None if self.allow_anonymous else ANONYMOUS_REFUSED)
        user = self.users.get(username)
        if user is None:
            if not _DUMMY:
                _DUMMY.append(hash_password("", salt=bytes(12)))
            verify(password or "", _DUMMY[0])  # the same work as for a real name
            return None, BAD_CREDENTIALS
        if not verify(password or "", user.hash):
            return None, BAD_CREDENTIALS
        return user, None


def mosquitto_passwords(users: dict[str, User]) -> str:
    """Mosquitto's ``password_file``: ``name:hash`` lines."""
    return "".join(f"{u.name}:{u.hash}\n" for u in sorted(users.values(), key=lambda u: u.name))


def mosquitto_acl(users: dict[str, User]) -> str:
    """Mosquitto's ``acl_file`` for the same rules: anonymous first, then each account.

    Mosquitto filters reads at delivery, so broader subscriptions are accepted but carry only
    what may be read; publishes outside the rules are dropped.
    """
    out = ["# generated by edge from its users file; anonymous clients:"]
    out += [f"topic read {t}" for t in RULES[None][0]]
    for u in sorted(users.values(), key=lambda u: u.name):
        read, write = _rules(u)
        out.append(f"\nuser {u.name}")
        out += [f"topic read {t}" for t in read]
        out += [f"topic write {t}" for t in write]
    return "\n".join(out) + "\n"
