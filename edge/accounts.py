"""The appliance's own accounts: secure by default, with nothing to set up (docs/security.md).

``ensure(b)`` is the one bootstrap every path calls before a broker starts (``edge run``,
``edge demo``, ``edge broker``, and ``edge.broker.running`` itself); it is idempotent and locked,
so the parent of ``edge run`` and its broker child may both call it:

- with ``broker.open = true`` it does nothing and warns: the broker has no accounts;
- when there is no users file it makes one, at ``broker.users_file`` when that place is
  writable, else in the state directory (``state_dir()``), with an ``admin`` account whose
  generated password is shown once (``Setup.admin``) and kept in ``credentials/admin``;
- it makes edge's own daemon account, ``_edge-daemon``, whose random password lives only in
  ``credentials/_edge-daemon``: never in the users file, so a site's file needs no change and
  ``edge users`` never shows it. ``accounts(b)`` hands the broker these internal accounts beside
  the users file's; ``daemon_config(cfg)`` hands the daemon its login.

``credentials/`` is in the state directory (``$STATE_DIRECTORY`` under systemd, else
``$XDG_STATE_HOME/edge`` when that is set, ``/var/lib/edge`` as root, ``~/.local/state/edge``
otherwise), mode 0750, each file 0640:
as root its group is the service group ``edge`` when that exists, so only root and the service
group can read a password. Each file is one line ``name:password``.

Client commands run on the box (``edge tune``, ``edge status``…) find the admin login with
``admin_config(cfg)``; ``missing_admin(cfg)`` says what to do when they cannot read it.
``standin(b, sensor)`` is ``edge demo``'s sensor account (``_edge-standin-<sensor>``).
"""

from __future__ import annotations

import contextlib
import fcntl
import grp
import logging
import os
import socket
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

from edge import atomic, config, users
from edge.errors import ConfigError, EdgeError

log = logging.getLogger("edge.accounts")

SERVICE_GROUP = "edge"
ADMIN = "admin"
DAEMON = f"{users.INTERNAL}daemon"
STANDIN = f"{users.INTERNAL}standin-"
SYSTEM_STATE = Path("/var/lib/edge")
INTERNAL_ITERATIONS = 1000  # a random 128-bit secret needs no slow hash: the broker starts fast


@dataclass(frozen=True)
class Setup:
    """What ``ensure`` found or made."""

    open: bool
    users_file: Path | None = None  # the users file in force (None when open)
    credentials: Path | None = None  # the directory of the passwords
    created: bool = False  # the users file was made now
    admin: tuple[str, str] | None = None  # (name, password) of an admin made now: show it once


def state_dir() -> Path:
    """Where edge keeps its own state on this machine (see the module docstring)."""
    runtime = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    if runtime:
        return Path(runtime)
    xdg = os.environ.get("XDG_STATE_HOME", "")
    if xdg:
        return Path(xdg) / "edge"
    if os.geteuid() == 0:
        return SYSTEM_STATE
    return Path.home() / ".local" / "state" / "edge"


def _state_dirs() -> list[Path]:
    """Where a client looks for credentials: its own state directory, then the system one."""
    out: list[Path] = []
    for d in (state_dir(), SYSTEM_STATE):
        if d not in out:
            out.append(d)
    return out


def _writable(path: Path) -> bool:
    """Could this process create ``path`` (its nearest existing ancestor is writable)?"""
    d = path.parent
    while not d.exists():
        if d.parent == d:
            return False
        d = d.parent
    return os.access(d, os.W_OK | os.X_OK)


def users_path(b: config.Broker) -> Path:
    """The users file in force: ``broker.users_file`` when it exists, else the state
    directory's; when neither exists, where ``ensure`` will make it."""
    configured = Path(b.users_file)
    fallback = state_dir() / "users"
    if configured.exists():
        return configured
    if fallback.exists() or not _writable(configured):
        return fallback
    return configured


def _group() -> int | None:
    """The service group's id when we are root and it exists (files are chgrp'd to it)."""
    if os.geteuid() != 0:
        return None
    try:
        return grp.getgrnam(SERVICE_GROUP).gr_gid
    except KeyError:
        return None


def _private_dir(d: Path) -> None:
    try:
        d.mkdir(mode=0o750, parents=True, exist_ok=True)
    except OSError as exc:
        raise EdgeError(f"cannot make {d} for edge's credentials ({exc.strerror or exc}): "
                        "run as root, as the service user, or set $STATE_DIRECTORY") from None
    gid = _group()
    with contextlib.suppress(OSError):
        if gid is not None:
            os.chown(d, 0, gid)
        d.chmod(0o750)


def _write_secret(path: Path, text: str) -> None:
    atomic.write_text(path, text, mode=0o640)
    gid = _group()
    if gid is not None:
        os.chown(path, 0, gid)


@contextlib.contextmanager
def _locked(d: Path) -> Iterator[None]:
    _private_dir(d)
    with open(d / ".lock", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def read_login(path: Path) -> tuple[str, str] | None:
    """(name, password) from a credentials file, None when absent or unreadable."""
    try:
        name, _, password = path.read_text().strip().partition(":")
    except OSError:
        return None
    return (name, password) if name and password else None


def _ensure_secret(creds: Path, name: str) -> tuple[str, str, bool]:
    """The login kept in ``creds/name``, made when missing: (name, password, made now)."""
    path = creds / name
    found = read_login(path)
    if found is not None:
        return found[0], found[1], False
    password = users.new_password()
    _write_secret(path, f"{name}:{password}\n")
    return name, password, True


def ensure(b: config.Broker) -> Setup:
    """The users file, the admin and the daemon's account, made when missing (see above)."""
    if b.open:
        log.warning("broker.open = true: no accounts, anyone who can reach the broker may "
                    "publish anything (raw frames, corrected frames, control requests)")
        return Setup(open=True)
    creds = state_dir() / "credentials"
    with _locked(state_dir()):
        _private_dir(creds)
        path = users_path(b)
        created = not path.exists()
        try:
            found = {} if created else users.load(path)
        except OSError as exc:
            raise ConfigError(f"broker.users_file = {str(path)!r}: cannot read it "
                              f"({exc.strerror or exc})") from None
        admin = None
        if not any(u.role == "admin" for u in found.values()) and ADMIN not in found:
            password = users.new_password()
            found[ADMIN] = users.User(ADMIN, "admin", "", users.hash_password(password))
            try:
                users.save(path, found)
            except OSError as exc:
                if created:
                    raise EdgeError(f"cannot write the users file {path} "
                                    f"({exc.strerror or exc})") from None
                log.warning("%s has no admin account and cannot be given one (%s): add one "
                            "with: sudo edge users add NAME --role admin", path,
                            exc.strerror or exc)
                del found[ADMIN]
            else:
                gid = _group()
                if gid is not None:
                    os.chown(path, 0, gid)
                _write_secret(creds / ADMIN, f"{ADMIN}:{password}\n")
                admin = (ADMIN, password)
        _ensure_secret(creds, DAEMON)
    setup = Setup(False, path, creds, created, admin)
    _announce(setup, b)
    return setup


def _announce(setup: Setup, b: config.Broker) -> None:
    where = setup.users_file
    if setup.created:
        why = "" if str(where) == b.users_file else (
            f" (broker.users_file = {b.users_file} is not writable here)")
        log.warning("made the users file %s%s: anonymous clients may only read; publishing "
                    "needs an account", where, why)
    if setup.admin is not None:
        secret = setup.credentials / ADMIN if setup.credentials else ADMIN
        if os.environ.get("INVOCATION_ID"):  # under systemd: keep it out of the journal
            shown = f"read it with: sudo cat {secret}"
        else:
            shown = f"password {setup.admin[1]} (shown only now; kept in {secret})"
        log.warning("made the admin account %r: %s", ADMIN, shown)
    if setup.created:
        conf = os.environ.get("EDGE_CONFIG", "")
        log.warning("no sensor account yet; add one with: edge%s users add kinect1 --role "
                    "sensor --sensor kinect1   (then restart edge)",
                    f" --config {conf}" if conf else "")


def internal_accounts(creds: Path) -> dict[str, users.User]:
    """edge's own accounts (``_edge-*`` files in ``creds``), hashed now for this broker run."""
    out: dict[str, users.User] = {}
    with contextlib.suppress(OSError):
        for path in sorted(creds.iterdir()):
            if not path.name.startswith(users.INTERNAL):
                continue
            login = read_login(path)
            if login is None or login[0] != path.name:
                continue
            name, password = login
            role, sensor = ("daemon", "")
            if name.startswith(STANDIN):
                role, sensor = "sensor", name[len(STANDIN):]
            elif name != DAEMON:
                continue
            out[name] = users.User(name, role, sensor,
                                   users.hash_password(password, INTERNAL_ITERATIONS))
    return out


def access(b: config.Broker) -> users.Access:
    """The broker's accounts: ``ensure``, then the users file and edge's own accounts."""
    setup = ensure(b)
    if setup.open or setup.users_file is None or setup.credentials is None:
        return users.Access(None)
    return users.Access.load(setup.users_file, b.allow_anonymous,
                             internal_accounts(setup.credentials))


def standin(b: config.Broker, sensor: str) -> tuple[str, str] | None:
    """``edge demo``'s stand-in sensor account (made when missing; None when open). Call it
    before the broker starts: the broker reads its accounts at start."""
    if b.open:
        return None
    name = f"{STANDIN}{sensor}"
    users.check(name, "sensor", sensor, internal=True)
    creds = state_dir() / "credentials"
    with _locked(state_dir()):
        _private_dir(creds)
        found = _ensure_secret(creds, name)
    return found[0], found[1]


def is_local(host: str) -> bool:
    """Is ``host`` this machine (loopback, or its own host name)?"""
    name = socket.gethostname()
    return (host in ("localhost", "::1", "", "0.0.0.0", "::", name, f"{name}.local")
            or host.startswith("127."))


def find_login(name: str) -> tuple[str, str] | None:
    """The login kept for account file ``name`` in a credentials directory this process may
    read (its own state directory, then the system's), or None."""
    for d in _state_dirs():
        found = read_login(d / "credentials" / name)
        if found is not None:
            return found
    return None


def with_login(cfg: config.Config, login: tuple[str, str]) -> config.Config:
    return replace(cfg, mqtt=replace(cfg.mqtt, username=login[0], password=login[1]))


def daemon_config(cfg: config.Config) -> config.Config:
    """``cfg`` with the daemon's own login, unless one is set or the broker is open/remote."""
    if cfg.broker.open or cfg.mqtt.username or not is_local(cfg.mqtt.host):
        return cfg
    login = find_login(DAEMON)
    if login is None:
        log.warning("no credentials for edge's daemon account in %s: start the broker once "
                  "(edge broker or edge run makes them), or set mqtt.username and "
                  "mqtt.password; connecting anonymously (read only)",
                  " or ".join(str(d / "credentials") for d in _state_dirs()))
        return cfg
    return with_login(cfg, login)


_FOUND: set[tuple[str, str]] = set()  # the logins ``admin_config`` found on the box


def found(cfg: config.Mqtt) -> bool:
    """Is ``cfg``'s login one ``admin_config`` found on the box, not one the user gave? (A
    broker that refuses it is not this box's: the command goes on anonymously.)"""
    return (cfg.username, cfg.password) in _FOUND


def admin_config(cfg: config.Config) -> config.Config:
    """``cfg`` with the local admin login for a client command run on the box itself, unless
    a user was given or the broker is elsewhere; unchanged when it cannot be read, or when the
    users file in force (``cfg.broker``) does not hold that password any more (a site changed
    it): then the command goes on anonymously rather than be refused."""
    if cfg.mqtt.username or cfg.broker.open or not is_local(cfg.mqtt.host):
        return cfg
    login = find_login(ADMIN)
    if login is None:
        return cfg
    try:
        account = users.load(users_path(cfg.broker)).get(login[0])
    except (OSError, ConfigError):
        return cfg
    if account is None or not users.verify(login[1], account.hash):
        return cfg
    _FOUND.add(login)
    return with_login(cfg, login)


def missing_admin(cfg: config.Config) -> str:
    """What to do when a command needs the admin account and has none."""
    if cfg.mqtt.username:
        return (f"the broker refused user {cfg.mqtt.username!r}: check --user/--password "
                "(EDGE_USER/EDGE_PASSWORD)")
    places = " or ".join(str(d / "credentials" / ADMIN) for d in _state_dirs())
    return (f"this needs the admin account: run it on the appliance as root or as a member of "
            f"group {SERVICE_GROUP} (it reads {places}), or give --user and --password "
            "(EDGE_USER/EDGE_PASSWORD)")
