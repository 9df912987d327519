"""What both backends share: the ``[broker]`` checks, the users file read at start, the
``edge/broker`` report and ``Running``, the lifetime ``edge.broker.running`` yields."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from typing import Any

from edge import __version__, accounts, config, limits, users
from edge.errors import ConfigError

log = logging.getLogger("edge.broker")

CLOSE_GRACE = 2.0  # s: a closed connection's unsent data may flush this long, then it is aborted
REPORT_TOPIC = "edge/broker"  # retained JSON: clients, breaches (docs/topics.md)
SYS_CLIENTS = "$SYS/broker/clients/connected"
REPORT_CHECK = 1.0  # s: edge/broker is republished this soon after a count changes…
REPORT_EVERY = 10.0  # s: …and at least this often
MAX_FILTERS = 256  # edge/broker lists the filters clients hold when there are at most this many

def _bind(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

def check_tls(b: config.Broker) -> None:
    """A TLS listener needs both files, and a port of its own."""
    if not b.tls_port:
        return
    if not b.tls_cert or not b.tls_key:
        raise ConfigError(f"broker.tls_port = {b.tls_port} needs broker.tls_cert and "
                          "broker.tls_key (PEM files)")
    if b.tls_port in (b.port, b.ws_port):
        raise ConfigError(f"broker.tls_port = {b.tls_port}: already broker.port or ws_port")

def report(backend: str, clients: int, breaches: dict[str, int], access: users.Access,
           started: float, filters: tuple[str, ...] | None = None) -> dict[str, Any]:
    """The ``edge/broker`` document (docs/topics.md). ``filters``: the distinct topic filters
    the clients hold now, so that a daemon in another process solves work (the rig) only
    while someone reads it; None (sent as null) when the broker cannot tell, or there are more
    than ``MAX_FILTERS``."""
    if filters is not None and len(filters) > MAX_FILTERS:
        filters = None
    return {"backend": backend, "version": __version__, "clients": clients,
            "accounts": not access.open, "anonymous": access.open or access.allow_anonymous,
            "breaches": breaches, "filters": None if filters is None else list(filters),
            "uptime": round(time.monotonic() - started, 1), "time": round(time.time(), 3)}

@dataclass
class Running:
    """A listening broker: where it listens, and ``exited``, resolved with an exit code if the
    broker stops by itself (Mosquitto died); it never resolves for amqtt."""

    backend: str
    host: str
    port: int
    ws_port: int
    exited: asyncio.Future[int]
    tls_port: int = 0
    breaches: limits.Breaches | None = None  # what the broker refused, by kind
    embedded: Any = None  # the amqtt broker object itself (None for Mosquitto): edge.appliance
    interest: Any = None  # Mosquitto's subscriptions (edge.broker.interest), None for amqtt

    @property
    def local_host(self) -> str:
        """The address a client on this machine connects to."""
        return {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(self.host, self.host)

def _access(b: config.Broker) -> users.Access:
    """The accounts, read once at start (``edge users`` changes need a broker restart); the
    users file and edge's own accounts are made first when missing (``edge.accounts``)."""
    access = accounts.access(b)
    if access.users is not None:
        log.info("%d accounts from %s; anonymous clients %s", len(access.users),
                 accounts.users_path(b), "may read (never publish)" if access.allow_anonymous
                 else "refused")
    return access


def _check_tls_files(b: config.Broker) -> None:
    check_tls(b)
    if not b.tls_port:
        return
    for key, path in (("tls_cert", b.tls_cert), ("tls_key", b.tls_key)):
        try:
            with open(path, "rb"):
                pass
        except OSError as exc:
            raise ConfigError(f"broker.{key} = {path!r}: cannot read it "
                              f"({exc.strerror or exc})") from None

def _ports(b: config.Broker) -> str:
    return "".join(f" / {p}" for p in (b.ws_port, b.tls_port) if p)

def _log_crash(task: asyncio.Task[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("%s crashed", task.get_name(), exc_info=task.exception())
