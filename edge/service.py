"""systemd, in one module (STYLE 9): readiness, watchdog, status line, journal logging.

Nothing else in edge knows about systemd. Off systemd (no ``NOTIFY_SOCKET``) every call is a
no-op costing one attribute test, so the daemon and the broker call these unconditionally:

- ``ready()`` once the broker listens / the daemon has its SUBACK (sends ``READY=1`` once);
- ``watchdog()`` from the loop that does the work, every iteration: it sends ``WATCHDOG=1`` at
  most every ``WATCHDOG_USEC / 2`` (sd_watchdog_enabled(3)), so a hung loop stops the pings and
  systemd restarts the service after ``WatchdogSec=``;
- ``status(text)`` with a one-line live summary (``STATUS=``, shown by ``systemctl status``);
- ``stopping()`` when shutdown begins (``STOPPING=1``);
- ``heartbeat(alive=None)``: an asyncio task that calls ``watchdog()`` from the event loop;
- ``setup_logging(name, level)``: the journal, with a field per ``extra=`` key (``sensor`` →
  ``SENSOR=``), when running under systemd (``INVOCATION_ID`` set, or stderr is the
  ``JOURNAL_STREAM``); plain stderr otherwise.

python-systemd (the ``systemd`` extra; Debian's python3-systemd on the appliance) sends the
datagrams when it is importable; otherwise a pure-socket implementation of the same protocols
(sd_notify(3), the journal's native protocol) does, so behaviour is the same in a plain venv.

Fault hook, for tests of the watchdog: with ``EDGE_FAULT_STALL_AFTER=S`` in the environment,
the ``watchdog()`` call made S seconds after the first one blocks for ``EDGE_FAULT_STALL_FOR``
seconds (default 3600), exactly as a hung pipeline would: no code path other than the working
loop can keep the pings going.
"""

from __future__ import annotations

import asyncio
import importlib
import logging
import math
import os
import re
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

log = logging.getLogger("edge.service")

JOURNAL_SOCKET = "/run/systemd/journal/socket"
STALL_AFTER_ENV = "EDGE_FAULT_STALL_AFTER"
STALL_FOR_ENV = "EDGE_FAULT_STALL_FOR"
HANDLER_NAME = "edge.service"  # the root handler setup_logging installed
STATUS_MAX = 200  # characters of STATUS= kept; systemctl shows one line


def _libsystemd() -> tuple[Any, Any]:
    """python-systemd's ``daemon`` and ``journal`` modules, or (None, None) without it."""
    try:
        return importlib.import_module("systemd.daemon"), importlib.import_module("systemd.journal")
    except ImportError:
        return None, None


_SD_DAEMON, _SD_JOURNAL = _libsystemd()


# -- sd_notify(3), pure functions ------------------------------------------------------------
def notify_address(value: str | None) -> str | None:
    """``NOTIFY_SOCKET`` → an AF_UNIX address: a path, or ``"\\0name"`` for ``@name``.

    None when unset or not an AF_UNIX socket (systemd ≥ 254 may also hand out ``vsock:``).
    """
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None


def watchdog_usec(environ: Mapping[str, str], pid: int) -> int | None:
    """``WATCHDOG_USEC`` in µs when the watchdog is on for process ``pid``, else None.

    As sd_watchdog_enabled(3): ``WATCHDOG_PID``, when set, must name this process.
    """
    try:
        usec = int(environ.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    owner = environ.get("WATCHDOG_PID")
    if owner:
        try:
            if int(owner) != pid:
                return None
        except ValueError:
            return None
    return usec


def send_datagram(address: str, message: str) -> bool:
    """Send one notification datagram, never blocking; False if it could not be sent."""
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.setblocking(False)
            sock.sendto(message.encode(), address)
    except OSError:
        return False
    return True


def one_line(text: str, limit: int = STATUS_MAX) -> str:
    """A status text squeezed to one line of at most ``limit`` characters."""
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[: limit - 1] + "…"


@dataclass
class Stall:
    """The fault hook: the call ``after`` s past the first one sleeps ``duration`` s, once."""

    after: float
    duration: float
    start: float | None = None
    done: bool = False

    @classmethod
    def from_env(cls, environ: Mapping[str, str]) -> Stall | None:
        after = environ.get(STALL_AFTER_ENV)
        if not after:
            return None
        try:
            return cls(float(after), float(environ.get(STALL_FOR_ENV) or 3600.0))
        except ValueError:
            return None

    def check(self, now: float) -> None:
        if self.done:
            return
        if self.start is None:
            self.start = now
        elif now - self.start >= self.after:
            self.done = True
            log.warning("fault hook: the working loop stalls for %.1f s (%s)", self.duration,
                        STALL_AFTER_ENV)
            time.sleep(self.duration)


# -- the notifier ----------------------------------------------------------------------------
class Notifier:
    """sd_notify for one process: READY and STOPPING once, WATCHDOG rate-limited, STATUS.

    ``environ`` defaults to ``os.environ`` (read once, here); ``send(message) -> bool``
    defaults to python-systemd's ``daemon.notify`` when it is importable and ``environ`` is the
    process environment (libsystemd reads the same variable), else to ``send_datagram``.
    """

    def __init__(self, environ: Mapping[str, str] | None = None,
                 send: Callable[[str], bool] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self.address = notify_address(env.get("NOTIFY_SOCKET"))
        usec = watchdog_usec(env, os.getpid()) if self.address else None
        self.interval: float | None = usec / 1e6 if usec else None
        self.clock = clock
        self.stall = Stall.from_env(env) if self.interval else None
        if self.stall is not None:
            log.warning("fault hook armed: %s=%s", STALL_AFTER_ENV, self.stall.after)
        if send is not None:
            self._send = send
        elif _SD_DAEMON is not None and environ is None:
            self._send = _libsystemd_notify
        else:
            address = self.address
            self._send = (lambda m: send_datagram(address, m)) if address else _nowhere
        self._next_ping = -math.inf
        self._ready = self._stopping = False

    @property
    def enabled(self) -> bool:
        """True when a service manager listens (``NOTIFY_SOCKET`` is an AF_UNIX socket)."""
        return self.address is not None

    def notify(self, message: str) -> bool:
        """Send raw ``KEY=value`` lines; False when off systemd or the send failed."""
        if self.address is None:
            return False
        return self._send(message)

    def ready(self, status: str | None = None) -> None:
        """``READY=1`` (once), optionally with a first status line."""
        if self._ready or self.address is None:
            return
        self._ready = True
        self.notify("READY=1" + (f"\nSTATUS={one_line(status)}" if status else ""))

    def status(self, text: str) -> None:
        """``STATUS=`` one line of live summary."""
        if self.address is not None:
            self.notify(f"STATUS={one_line(text)}")

    def watchdog(self) -> None:
        """``WATCHDOG=1`` at most every ``WATCHDOG_USEC / 2``; cheap enough for every tick."""
        if self.interval is None:
            return
        now = self.clock()
        if self.stall is not None:
            self.stall.check(now)
            now = self.clock()
        if now < self._next_ping:
            return
        self._next_ping = now + self.interval / 2
        self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> None:
        """``STOPPING=1`` (once), optionally with a last status line."""
        if self._stopping or self.address is None:
            return
        self._stopping = True
        self.notify("STOPPING=1" + (f"\nSTATUS={one_line(status)}" if status else ""))


def _libsystemd_notify(message: str) -> bool:
    return bool(_SD_DAEMON.notify(message))


def _nowhere(_message: str) -> bool:
    return False


_default: Notifier | None = None
_default_lock = threading.Lock()


def notifier() -> Notifier:
    """The process's notifier, made on first use from the environment."""
    global _default  # noqa: PLW0603 - one per process, by definition of sd_notify
    if _default is None:
        with _default_lock:
            if _default is None:
                _default = Notifier()
    return _default


def ready(status: str | None = None) -> None:
    """Tell systemd the service is up: the broker listens / the daemon has subscribed."""
    notifier().ready(status)


def status(text: str) -> None:
    """One line of live summary for ``systemctl status`` (bodies, rates)."""
    notifier().status(text)


def watchdog() -> None:
    """Call from the loop that does the work, every iteration; pings at half the interval."""
    notifier().watchdog()


def stopping(status: str | None = None) -> None:
    """Tell systemd shutdown has begun."""
    notifier().stopping(status)


def watchdog_interval() -> float | None:
    """``WatchdogSec=`` in seconds when systemd expects pings from this process, else None."""
    return notifier().interval


async def heartbeat(alive: Callable[[], bool] | None = None) -> None:
    """For asyncio programs (the broker): ping from the event loop until cancelled.

    A task running this proves the loop turns; with ``alive`` given, pings are sent only while
    it returns True (a Mosquitto child that answers, say). Returns at once off the watchdog.
    """
    n = notifier()
    if n.interval is None:
        return
    while True:
        if alive is None or alive():
            n.watchdog()
        await asyncio.sleep(n.interval / 4)


def enabled() -> bool:
    """True when running under a service manager that listens for notifications."""
    return notifier().enabled


# -- the journal -----------------------------------------------------------------------------
_STANDARD = frozenset(logging.LogRecord("", 0, "", 0, "", None, None).__dict__) | {
    "message", "asctime", "taskName"}
_FIELD = re.compile(r"[A-Za-z][A-Za-z0-9_]*\Z")


def extras(record: logging.LogRecord) -> dict[str, str]:
    """The ``extra=`` keys of a record (``sensor``, ``body``, ``reason``…) as strings."""
    return {k: str(v) for k, v in record.__dict__.items()
            if k not in _STANDARD and _FIELD.match(k)}


def priority(levelno: int) -> int:
    """logging level → syslog priority (3 err, 4 warning, 6 info, 7 debug)."""
    if levelno <= logging.DEBUG:
        return 7
    if levelno <= logging.INFO:
        return 6
    if levelno <= logging.WARNING:
        return 4
    if levelno <= logging.ERROR:
        return 3
    return 2


def encode_entry(fields: Mapping[str, str]) -> bytes:
    """One entry in the journal's native protocol: ``KEY=value\\n``, or for a value holding a
    newline ``KEY\\n`` + little-endian u64 length + value + ``\\n``."""
    out = bytearray()
    for key, value in fields.items():
        data = value.encode("utf-8", "replace")
        if b"\n" in data:
            out += key.encode() + b"\n" + struct.pack("<Q", len(data)) + data + b"\n"
        else:
            out += key.encode() + b"=" + data + b"\n"
    return bytes(out)


class JournalHandler(logging.Handler):
    """Log records → journal entries with MESSAGE, PRIORITY, SYSLOG_IDENTIFIER, LOGGER, CODE_*,
    and one upper-case field per ``extra=`` key (``extra={"sensor": "k1"}`` → ``SENSOR=k1``).

    Sent by python-systemd's ``journal.send`` when importable and ``address`` is the system
    journal, else as one datagram of the native protocol to ``address``.
    """

    MAX_MESSAGE = 48 * 1024  # keeps a datagram under the socket's default size limit

    def __init__(self, identifier: str, level: int = logging.NOTSET,
                 address: str = JOURNAL_SOCKET) -> None:
        super().__init__(level)
        self.identifier = identifier
        self.address = address
        self.libsystemd = _SD_JOURNAL is not None and address == JOURNAL_SOCKET
        self._sock: socket.socket | None = None

    def fields(self, record: logging.LogRecord) -> dict[str, str]:
        message = self.format(record)[: self.MAX_MESSAGE]
        out = {
            "MESSAGE": message,
            "PRIORITY": str(priority(record.levelno)),
            "SYSLOG_IDENTIFIER": self.identifier,
            "LOGGER": record.name,
            "CODE_FILE": record.pathname,
            "CODE_LINE": str(record.lineno),
            "CODE_FUNC": record.funcName,
            "THREAD_NAME": record.threadName or "",
        }
        for key, value in extras(record).items():
            out.setdefault(key.upper(), value)
        return out

    def emit(self, record: logging.LogRecord) -> None:
        try:
            fields = self.fields(record)
            if self.libsystemd:
                # python-systemd formats CODE_LINE with %d (235 on Debian): give it the int
                line = int(fields.pop("CODE_LINE"))
                _SD_JOURNAL.send(fields.pop("MESSAGE"), CODE_LINE=line, **fields)
                return
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX,
                                           socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(encode_entry(fields), self.address)
        except Exception:  # logging must never raise into the caller
            self.handleError(record)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        super().close()


class StderrFormatter(logging.Formatter):
    """``time level logger: message [key=value …]``: the extras a journal entry would carry."""

    def __init__(self) -> None:
        super().__init__("%(asctime)s %(levelname)s %(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        more = extras(record)
        if more:
            text += " [" + " ".join(f"{k}={v}" for k, v in more.items()) + "]"
        return text


def _stderr_is_journal(value: str | None) -> bool:
    """``JOURNAL_STREAM=dev:ino`` names our stderr (systemd.exec(5))."""
    if not value:
        return False
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat(sys.stderr.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


def under_systemd(environ: Mapping[str, str] | None = None) -> bool:
    """True when run by systemd: ``INVOCATION_ID`` set, or stderr is the ``JOURNAL_STREAM``."""
    env = os.environ if environ is None else environ
    return bool(env.get("INVOCATION_ID")) or _stderr_is_journal(env.get("JOURNAL_STREAM"))


def setup_logging(name: str, level: int = logging.INFO) -> logging.Handler:
    """Route the root logger to the journal (identifier ``name``) under systemd, else stderr.

    Idempotent: a second call replaces the handler the first one installed. Returns it.
    """
    root = logging.getLogger()
    for old in [h for h in root.handlers if h.get_name() == HANDLER_NAME]:
        root.removeHandler(old)
        old.close()
    handler: logging.Handler
    if under_systemd() and Path(JOURNAL_SOCKET).exists():
        handler = JournalHandler(name)
        handler.setFormatter(logging.Formatter("%(message)s"))
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(StderrFormatter())
    handler.set_name(HANDLER_NAME)
    root.addHandler(handler)
    root.setLevel(level)
    logging.captureWarnings(True)
    return handler
