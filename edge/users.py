"""Users, roles and topic rules, one source for both broker backends.

The users file (``broker.users_file``, default ``/etc/edge/users``) has one line per account::

    <name>:<role>:<sensor or empty>:<hash>

``hash`` is Mosquitto's own PBKDF2-SHA512 format, ``$7$<iterations>$<salt b64>$<hash b64>``, so
the Mosquitto backend reads the same hashes from a generated ``password_file`` and the amqtt
plugin verifies them with ``hashlib``. Roles:

- anonymous (no account): read ``skeleton/corrected/#``, ``skeleton/rig/#``, ``edge/info``,
  ``edge/status``, ``edge/bridges/#``;
- ``sensor``: that, and publish ``skeleton/raw/<its sensor>``;
- ``daemon`` (edge's own account): read raw frames, control requests and the broker's
  counters (``edge/broker``, ``$SYS/broker/#``), publish corrected and rig frames, info,
  status, control replies and bridge entries (``edge/bridges/#``);
- ``admin``: what anonymous may, read the broker's counters, publish ``edge/control`` and
  ``edge/bridges/#`` (an ``edge osc`` bridge's status) and read the control replies.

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

ROLES = ("sensor", "daemon", "admin")
ITERATIONS = 20_000  # PBKDF2-SHA512; ~10 ms per check here, once per CONNECT
_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

READ_ALL = ("skeleton/corrected/#", "skeleton/rig/#", "edge/info", "edge/status",
            "edge/bridges/#")
BROKER = ("edge/broker", "$SYS/broker/#")  # the broker's own counters and client count
RULES: dict[str | None, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # role: (may read, may write); "{sensor}" is the account's sensor
    None: (READ_ALL, ()),
    "sensor": (READ_ALL, ("skeleton/raw/{sensor}",)),
    "daemon": ((*READ_ALL, *BROKER, "skeleton/raw/+", "edge/control"),
               ("skeleton/corrected/#", "skeleton/rig/#", "edge/info", "edge/status",
                "edge/control/reply/#", "edge/bridges/#")),
    "admin": ((*READ_ALL, *BROKER, "edge/control/reply/#"), ("edge/control", "edge/bridges/#")),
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


def check(name: str, role: str, sensor: str) -> None:
    """Refuse a bad account definition, naming what is wrong."""
    if not _NAME.match(name):
        raise ConfigError(f"user name {name!r}: expected 1-64 of A-Z a-z 0-9 _ . -")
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
    """Write the users file atomically, readable by its owner and group only."""
    text = "# edge users: name:role:sensor:hash (edge users add/remove/list)\n"
    text += "".join(u.line() + "\n" for u in sorted(users.values(), key=lambda u: u.name))
    atomic.write_text(path, text, mode=0o640)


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
    sensor = user.sensor if user else ""
    return read, tuple(w.replace("{sensor}", sensor) for w in write)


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
    """The broker's view of the users file: ``users`` is None while the file does not exist
    (then the broker is open: anyone may connect and do anything, as before accounts)."""

    users: dict[str, User] | None
    allow_anonymous: bool = True

    @classmethod
    def load(cls, path: str | os.PathLike[str], allow_anonymous: bool = True) -> Access:
        """Read ``broker.users_file``; a file that exists but cannot be read is a ConfigError."""
        p = Path(path)
        try:
            return cls(load(p), allow_anonymous)
        except FileNotFoundError:
            return cls(None, True)
        except OSError as exc:
            raise ConfigError(f"broker.users_file = {str(p)!r}: cannot read it "
                              f"({exc.strerror or exc})") from None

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
