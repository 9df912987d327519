"""paho-mqtt clients made the same way everywhere: MQTT 3.1.1, TCP_NODELAY, credentials, ids;
and ``loop``, paho's network loop for a client one thread both reads and publishes with."""

from __future__ import annotations

import os
import random
import select
import socket
from typing import Any

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion, MQTTErrorCode

from edge import config
from edge.retry import Backoff

__all__ = ["Backoff", "client", "loop"]


def client(cfg: config.Mqtt, role: str, transport: str = "tcp") -> paho.Client:
    """A paho client for ``role`` (``correct``, ``status``…), not yet connected.

    TCP_NODELAY is set on the socket: without it Nagle's algorithm holds small publishes back
    by 25–33 ms (shared/notes/brokers.md).
    """
    prefix = cfg.client_id or f"edge-{role}"
    cid = f"{prefix}-{os.getpid()}-{random.randrange(1 << 16):04x}"
    c = paho.Client(CallbackAPIVersion.VERSION2, client_id=cid,
                    protocol=paho.MQTTv311, transport=transport)  # type: ignore[arg-type]
    if cfg.username:
        c.username_pw_set(cfg.username, cfg.password or None)

    def nodelay(_c: paho.Client, _u: Any, sock: Any) -> None:
        if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    c.on_socket_open = nodelay
    return c


def loop(c: paho.Client, timeout: float) -> MQTTErrorCode:
    """``c.loop(timeout)`` without the wake-up socket pair paho adds for publishers in other
    threads: where one thread reads and publishes (the daemon), that pair costs a pass of the
    loop (a select, a send and a recv) per publish. Built on paho's own external-loop calls."""
    sock = c.socket()
    if sock is None:
        return MQTTErrorCode.MQTT_ERR_NO_CONN
    pending = getattr(sock, "pending", None)  # TLS: bytes already decrypted, select won't see
    waiting = bool(pending and pending())
    try:
        readable, _, _ = select.select([sock], [sock] if c.want_write() else [], [],
                                       0.0 if waiting else timeout)
    except (OSError, ValueError, TypeError):  # closed under us: as paho's loop says it
        return MQTTErrorCode.MQTT_ERR_CONN_LOST
    ok = MQTTErrorCode.MQTT_ERR_SUCCESS
    rc = c.loop_read() if readable or waiting else ok
    if rc == ok and c.want_write():
        rc = c.loop_write()
    return c.loop_misc() if rc == ok else rc
