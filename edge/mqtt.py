"""paho-mqtt clients made the same way everywhere: MQTT 3.1.1, TCP_NODELAY, credentials, ids."""

from __future__ import annotations

import os
import random
import socket
from typing import Any

import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from edge import config
from edge.retry import Backoff

__all__ = ["Backoff", "client"]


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
