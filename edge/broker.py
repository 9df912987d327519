"""The MQTT broker: embedded amqtt with edge's connection guard, or Mosquitto as a child process.

``serve(cfg, on_ready)`` is ``edge broker``: it blocks until SIGTERM/SIGINT and returns the exit
code; ``async with running(cfg) as b:`` is the same broker as a lifetime (listening on entry).
Both backends are built from the one ``[broker]`` section.

amqtt 0.12 as shipped must not face a network (shared/notes/brokers.md): a subscriber that stops
reading leaks memory without bound (amqtt #308), keep-alive is not enforced, a PUBLISH of any
size is buffered, a connection that never sends CONNECT is kept forever and ``max_connections``
queues clients instead of refusing them. ``_GuardedBroker`` fixes these at the connection, where
a plugin cannot reach (plugins see a client only after its CONNECT, and only through a task per
packet): every connection's reader is wrapped to stamp the time of each read and to follow the
MQTT framing, so an oversize packet is refused from its header, before its body is buffered; one
task checks every connection a few times a second (``drop_reason``) and aborts the ones that
stalled, went silent or never sent CONNECT.

Accounts and topic rules (``edge.users``; docs/security.md) are hooks in the same subclass, not
amqtt plugins: the client is authenticated before amqtt touches any session (PBKDF2 off the
event loop), its will topic is checked as a publish, a SUBSCRIBE is checked once per filter and
a PUBLISH once per received message (cached per connection) — never per delivered copy, which is
what makes amqtt's stock topic plugin cost half its throughput. The reader also paces each
client's PUBLISH packets (``broker.max_publish_rate``, a token bucket: past it the socket is
simply not read, so TCP pushes back) and the listener refuses more than
``broker.max_connections_per_address`` from one address. Every refusal is counted
(``edge.limits.Breaches``) and published, retained, on ``edge/broker`` with the number of
clients, which amqtt also gives as ``$SYS/broker/clients/connected``.

Mosquitto gets the same rules as a ``password_file`` and an ``acl_file`` generated from the
users file (readable by the ``mosquitto`` user it drops to when started as root); its log is
relayed and its refusals counted, and a small client of the broker process publishes
``edge/broker`` there too.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import importlib.util
import json
import logging
import os
import pwd
import re
import secrets
import signal
import socket
import struct
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

import websockets
from amqtt.adapters import (
    ReaderAdapter,
    StreamReaderAdapter,
    StreamWriterAdapter,
    WebSocketsReader,
    WebSocketsWriter,
    WriterAdapter,
)
from amqtt.broker import Broker as _AmqttBroker
from amqtt.contexts import Action, ListenerType
from amqtt.errors import BrokerError, MQTTError
from amqtt.mqtt.connack import (
    BAD_USERNAME_PASSWORD,
    IDENTIFIER_REJECTED,
    NOT_AUTHORIZED,
    ConnackPacket,
)
from amqtt.mqtt.protocol.broker_handler import BrokerProtocolHandler
from amqtt.utils import gen_client_id
from websockets.exceptions import ConnectionClosed

from edge import __version__, config, discovery, limits, service, users
from edge.errors import ConfigError, EdgeError

log = logging.getLogger("edge.broker")

T = TypeVar("T")

SHUTDOWN_TIMEOUT = 3.0  # s: amqtt's shutdown() can hang (notes); then every socket is aborted
READY_TIMEOUT = 10.0  # s: Mosquitto must listen this soon after it starts
STOP_TIMEOUT = 5.0  # s: Mosquitto gets this long after SIGTERM, then SIGKILL
CLOSE_GRACE = 2.0  # s: a closed connection's unsent data may flush this long, then it is aborted
TICK_MAX = 0.5  # s: the guard looks at every connection at least this often
KEEPALIVE_FACTOR = 1.5  # MQTT 3.1.1 §3.1.2.10: silent for 1.5 × keep-alive means gone
REPORT_TOPIC = "edge/broker"  # retained JSON: clients, breaches (docs/topics.md)
SYS_CLIENTS = "$SYS/broker/clients/connected"
REPORT_CHECK = 1.0  # s: edge/broker is republished this soon after a count changes…
REPORT_EVERY = 10.0  # s: …and at least this often
REPORTER = "_edge-broker"  # Mosquitto: the account of the broker process's own reporter
USER_KEY = "edge.user"  # Session.attributes: the edge.users.User, None for anonymous
CONN_KEY = "edge.conn"

# Broker plugins by dotted path → their config. edge's own amqtt broker authenticates and checks
# topics in _GuardedBroker and never asks the plugins; the entry is what plain amqtt (the
# benchmark's reference) needs to accept anyone. amqtt loads its event logger, packet logger and
# $SYS plugins (a task per packet) whenever this dict is absent, so it is always passed.
PLUGINS: dict[str, dict[str, Any]] = {
    "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True},
}


# ---- pure parts ------------------------------------------------------------------------------

def _bind(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def amqtt_config(b: config.Broker, plugins: dict[str, dict[str, Any]] | None = None
                 ) -> dict[str, Any]:
    """amqtt's BrokerConfig as a dict: the TCP (and WebSocket) listener and an explicit plugin set.

    ``max_connections`` is left to the guard: amqtt's own limit makes extra clients wait.
    """
    listeners: dict[str, Any] = {"default": {"type": "tcp", "bind": _bind(b.host, b.port)}}
    if b.ws_port:
        listeners["ws"] = {"type": "ws", "bind": _bind(b.host, b.ws_port)}
    if b.tls_port:
        check_tls(b)
        listeners["tls"] = {"type": "tcp", "bind": _bind(b.host, b.tls_port), "ssl": True,
                            "certfile": b.tls_cert, "keyfile": b.tls_key}
    return {"listeners": listeners, "timeout_disconnect_delay": 0,
            "plugins": dict(PLUGINS if plugins is None else plugins)}


def check_tls(b: config.Broker) -> None:
    """A TLS listener needs both files, and a port of its own."""
    if not b.tls_port:
        return
    if not b.tls_cert or not b.tls_key:
        raise ConfigError(f"broker.tls_port = {b.tls_port} needs broker.tls_cert and "
                          "broker.tls_key (PEM files)")
    if b.tls_port in (b.port, b.ws_port):
        raise ConfigError(f"broker.tls_port = {b.tls_port}: already broker.port or ws_port")


_WORD = re.compile(r"^[^\s#]+$")


@dataclass(frozen=True)
class MosquittoFiles:
    """The files beside mosquitto.conf that carry the users file's accounts and rules."""

    password_file: str | None = None  # None: no users file, the broker is open
    acl_file: str | None = None
    allow_anonymous: bool = True
    certfile: str | None = None  # the TLS pair, when copied for the mosquitto user
    keyfile: str | None = None
    user: str | None = None  # ``user`` option: "root" only when there is no mosquitto user


def mosquitto_conf(b: config.Broker, files: MosquittoFiles | None = None) -> str:
    """mosquitto.conf (2.0) for the same ``[broker]`` settings as amqtt gets.

    ``max_packet_size`` counts 1 + the remaining length, as the guard does for amqtt (2.0.11
    does not apply it to WebSockets). ``max_connections`` is per listener there, and only
    approximate: the count drifts below zero as clients leave (Mosquitto #1460) and WebSocket
    listeners ignore it (#3455). The WebSocket listener also ignores the bind address (#3045).
    Mosquitto 2.0 has no per-client publish rate nor per-address connection limit.
    """
    if not _WORD.match(b.host):
        raise ConfigError(f"broker.host = {b.host!r}: expected an address or host name")
    check_tls(b)
    f = files or MosquittoFiles()
    for path in (f.password_file, f.acl_file, f.certfile, f.keyfile, b.tls_cert, b.tls_key):
        if path and "\n" in path:
            raise ConfigError(f"{path!r}: a file name with a line break")
    lines = [
        "# Written by edge from its [broker] settings on every start; edit edge.toml instead.",
        "per_listener_settings false",
        f"allow_anonymous {'true' if f.allow_anonymous else 'false'}",
    ]
    if f.password_file:
        lines.append(f"password_file {f.password_file}")
    if f.acl_file:
        lines.append(f"acl_file {f.acl_file}")
    if f.user:
        lines.append(f"user {f.user}")
    lines += [
        "persistence false",
        "set_tcp_nodelay true",
        f"max_keepalive {b.keepalive_max}",
        "max_queued_messages 100",  # a slow consumer loses QoS 0 frames instead of growing memory
        f"max_packet_size {b.max_message_bytes}",
        "log_dest stderr",
        "log_type error",
        "log_type warning",
        "log_type notice",
        "log_type information",
        "log_timestamp_format %Y-%m-%dT%H:%M:%S",
        "sys_interval 5",  # $SYS/broker/clients/connected, relayed into edge/broker
        "",
        f"listener {b.port} {b.host}",
        f"max_connections {b.max_connections}",
    ]
    if b.ws_port:
        lines += ["", f"listener {b.ws_port} {b.host}", "protocol websockets",
                  f"max_connections {b.max_connections}"]
    if b.tls_port:
        lines += ["", f"listener {b.tls_port} {b.host}", f"certfile {f.certfile or b.tls_cert}",
                  f"keyfile {f.keyfile or b.tls_key}", f"max_connections {b.max_connections}"]
    return "\n".join(lines) + "\n"


def drop_reason(*, now: float, opened: float, last_read: float, keep_alive: int | None,
                stalled_since: float | None, connect_timeout: float,
                stall_seconds: float) -> str | None:
    """Why the guard must drop a connection now, or None to keep it (times in s, one clock).

    ``keep_alive`` is None until the CONNECT was accepted, 0 for none; ``stalled_since`` is when
    its send buffer was first seen above the high-water mark in the current run of such checks.
    """
    if keep_alive is None:
        if now - opened > connect_timeout:
            return f"no CONNECT within {connect_timeout:g} s"
        return None
    if stalled_since is not None and now - stalled_since >= stall_seconds:
        return f"not reading: send buffer full for {now - stalled_since:.1f} s"
    # MQTT 3.1.1 §3.1.2.10: drop after 1.5 × keep-alive without a packet from the client
    if keep_alive and now - last_read > KEEPALIVE_FACTOR * keep_alive:
        return f"silent for {now - last_read:.1f} s (keep-alive {keep_alive} s)"
    return None


class Framer:
    """Follows MQTT packet boundaries in the bytes read from a client, to size each packet early.

    Fixed header (MQTT 3.1.1 §2.2): one type byte, then the remaining length in 1–4 bytes, 7 bits
    each, least significant first, bit 7 set on all but the last. A packet's size is counted as
    Mosquitto's ``max_packet_size`` counts it: 1 + remaining length.
    """

    __slots__ = ("body", "length", "limit", "publishes", "scale")

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.body = 0  # bytes of the current packet's body still to come
        self.scale = 0  # 0: a type byte comes next; else the weight of the next length byte
        self.length = 0
        self.publishes = 0  # PUBLISH packets begun so far (type 3, §2.2.1)

    def feed(self, data: bytes) -> str | None:
        """Account for ``data``; a reason to drop the client (oversize, malformed) or None."""
        n = len(data)
        if self.body >= n:  # inside a body: the common case, one comparison
            self.body -= n
            return None
        i = 0
        while i < n:
            if self.body:
                step = min(self.body, n - i)
                self.body -= step
                i += step
            elif not self.scale:
                if data[i] >> 4 == 3:  # the type byte: PUBLISH
                    self.publishes += 1
                self.scale, self.length = 1, 0
                i += 1
            else:
                byte = data[i]
                i += 1
                self.length += (byte & 0x7F) * self.scale  # L = Σ (bₖ & 0x7F)·128ᵏ
                if byte & 0x80:
                    self.scale *= 128
                    if self.scale > 128**3:
                        return "malformed packet length"
                    continue
                self.scale = 0
                if 1 + self.length > self.limit:
                    return f"packet of {1 + self.length} bytes > max_message_bytes {self.limit}"
                self.body = self.length
        return None


# ---- amqtt with the guard --------------------------------------------------------------------

def breach_kind(reason: str) -> str:
    """The counter a guard drop reason (``drop_reason``, ``Framer.feed``) goes to."""
    for prefix, kind in (("no CONNECT", "no_connect"), ("not reading", "stalled"),
                         ("silent", "silent"), ("packet of", "oversize"),
                         ("malformed", "malformed")):
        if reason.startswith(prefix):
            return kind
    return "dropped"


class _Conn:
    """What the guard knows about one client connection."""

    __slots__ = ("accepted", "allowed", "breaches", "bucket", "client_id", "dropped", "framer",
                 "high_water", "host", "keep_alive", "last_read", "opened", "peer",
                 "stalled_since", "transport", "user")

    def __init__(self, transport: asyncio.WriteTransport, limit: int,
                 breaches: limits.Breaches | None = None, publish_rate: float = 0.0,
                 publish_burst: int = 1) -> None:
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.host = str(peer[0]) if isinstance(peer, tuple) else str(peer)
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        self.opened = self.last_read = time.monotonic()
        self.framer = Framer(limit)
        self.high_water = transport.get_write_buffer_limits()[1]
        self.keep_alive: int | None = None
        self.client_id = ""
        self.stalled_since: float | None = None
        self.dropped: str | None = None
        self.breaches = breaches
        self.accepted = False  # CONNACK 0 sent
        self.user: users.User | None = None
        self.allowed: dict[str, bool] = {}  # topic → may publish, for this connection's account
        self.bucket = (limits.TokenBucket(publish_rate, publish_burst, self.opened)
                       if publish_rate > 0 and not limits.exempt(self.host) else None)

    @property
    def who(self) -> str:
        return f"{self.client_id or '-'} ({self.host})"

    def drop(self, reason: str, level: int = logging.WARNING) -> None:
        """Reset the connection: no flush, no wait, so a peer that never reads cannot hold it
        (SO_LINGER 0 also frees the kernel's send buffer at once instead of keeping an orphan)."""
        if self.dropped is None:
            self.dropped = reason
            if level >= logging.WARNING and self.breaches is not None:
                self.breaches.add(breach_kind(reason), self.who,
                                  f"dropped ({self.peer}): {reason}", time.monotonic())
            else:
                log.log(level, "dropped client %s (%s): %s", self.client_id or "-", self.peer,
                        reason)
            sock = self.transport.get_extra_info("socket")
            with contextlib.suppress(OSError, AttributeError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.transport.abort()


class _GuardedReader(ReaderAdapter):  # type: ignore[misc]  # amqtt is untyped here
    def __init__(self, inner: ReaderAdapter, conn: _Conn) -> None:
        self.inner, self.conn = inner, conn

    async def read(self, n: int = -1) -> bytes:
        conn = self.conn
        if conn.dropped is not None:
            return b""  # amqtt reads b"" as the end of the stream
        data: bytes = await self.inner.read(n)
        conn.last_read = now = time.monotonic()
        framer = conn.framer
        before = framer.publishes
        reason = framer.feed(data)
        if reason is not None:
            conn.drop(reason)
            return b""
        if conn.bucket is not None and framer.publishes != before:
            wait = conn.bucket.take(now, framer.publishes - before)
            if wait > 0.0:  # over max_publish_rate: hold this PUBLISH back; TCP pushes back
                if conn.breaches is not None:
                    conn.breaches.add("rate_limited", conn.who,
                                      f"over broker.max_publish_rate {conn.bucket.rate:g}/s: "
                                      "its publishes are held back", now)
                await asyncio.sleep(wait)
        return data

    def feed_eof(self) -> None:
        self.inner.feed_eof()


class _GuardedWriter(WriterAdapter):  # type: ignore[misc]
    """Writes nothing once the connection is dropped; a lost WebSocket reads as a reset."""

    def __init__(self, inner: WriterAdapter, conn: _Conn) -> None:
        self.inner, self.conn = inner, conn

    def write(self, data: bytes) -> None:
        if self.conn.dropped is None:
            self.inner.write(data)

    async def drain(self) -> None:
        if self.conn.dropped is None:
            try:
                await self.inner.drain()
            except ConnectionClosed as exc:  # amqtt handles resets quietly, not this
                raise ConnectionResetError(str(exc)) from None

    def get_peer_info(self) -> tuple[str, int] | None:
        peer: tuple[str, int] | None = self.inner.get_peer_info()
        return peer

    def get_ssl_info(self) -> Any:
        return self.inner.get_ssl_info()

    async def close(self) -> None:
        if self.conn.dropped is None:
            await self.inner.close()


def report(backend: str, clients: int, breaches: dict[str, int], access: users.Access,
           started: float) -> dict[str, Any]:
    """The ``edge/broker`` document (docs/topics.md)."""
    return {"backend": backend, "version": __version__, "clients": clients,
            "accounts": not access.open, "anonymous": access.open or access.allow_anonymous,
            "breaches": breaches, "uptime": round(time.monotonic() - started, 1),
            "time": round(time.time(), 3)}


class _GuardedBroker(_AmqttBroker):  # type: ignore[misc]
    """amqtt's Broker with every connection under the guard (amqtt 0.12 internals)."""

    def __init__(self, b: config.Broker, plugins: dict[str, dict[str, Any]] | None = None,
                 access: users.Access | None = None) -> None:
        super().__init__(amqtt_config(b, plugins))
        self.edge = b
        self.access = access or users.Access(None)
        self.conns: set[_Conn] = set()
        self.per_address: dict[str, int] = {}
        self.breaches = limits.Breaches(log)
        self.started = time.monotonic()
        self.refused = 0

    @property
    def clients(self) -> int:
        """Clients whose CONNECT was accepted and that are still connected."""
        return sum(1 for c in self.conns if c.accepted and c.dropped is None)

    # connections: wrap, track, refuse past max_connections, always release the socket
    async def stream_connected(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                               listener_name: str) -> None:
        await self._guarded(listener_name, writer.transport,
                            StreamReaderAdapter(reader), StreamWriterAdapter(writer))

    async def ws_connected(self, websocket: Any, listener_name: str) -> None:
        await self._guarded(listener_name, websocket.transport,
                            WebSocketsReader(websocket), WebSocketsWriter(websocket))

    async def _guarded(self, listener_name: str, transport: asyncio.WriteTransport,
                       reader: ReaderAdapter, writer: WriterAdapter) -> None:
        b = self.edge
        conn = _Conn(transport, b.max_message_bytes, self.breaches, b.max_publish_rate,
                     b.publish_burst)
        refusal = None
        if len(self.conns) >= b.max_connections:
            self.refused += 1
            refusal = ("max_connections", f"refused ({conn.peer}): broker.max_connections = "
                       f"{b.max_connections} reached")
        elif (not limits.exempt(conn.host)
              and self.per_address.get(conn.host, 0) >= b.max_connections_per_address):
            refusal = ("per_address", f"refused ({conn.peer}): "
                       f"broker.max_connections_per_address = {b.max_connections_per_address}")
        if refusal is not None:
            transport.abort()
            self.breaches.add(refusal[0], f"- ({conn.host})", refusal[1], time.monotonic())
            return
        self.conns.add(conn)
        self.per_address[conn.host] = self.per_address.get(conn.host, 0) + 1
        try:
            await self._client_connected(listener_name, _GuardedReader(reader, conn),
                                         _GuardedWriter(writer, conn))
        except Exception as exc:  # amqtt lets some protocol errors escape; keep serving
            log.debug("connection %s ended: %r", conn.peer, exc)
        finally:
            self.conns.discard(conn)
            left = self.per_address.pop(conn.host, 1) - 1
            if left > 0:
                self.per_address[conn.host] = left
            if not transport.is_closing():
                transport.close()
            asyncio.get_running_loop().call_later(CLOSE_GRACE, transport.abort)

    async def _refuse(self, writer: WriterAdapter, conn: _Conn | None, code: int, kind: str,
                      detail: str) -> None:
        """CONNACK ``code``, close, and count ``kind`` (MQTT 3.1.1 §3.2.2.3)."""
        who = conn.who if conn is not None else "-"
        self.breaches.add(kind, who, detail, time.monotonic())
        await ConnackPacket.build(0, code).to_stream(writer)
        await writer.close()
        raise MQTTError(detail)

    async def _initialize_client_session(self, reader: ReaderAdapter, writer: WriterAdapter,
                                         remote_address: str, remote_port: int) -> Any:
        """amqtt 0.12's, with the keep-alive, the account and the will checked before any
        session is touched: amqtt's own order lets an unauthenticated CONNECT take over (or,
        with a clean session, delete the subscriptions of) a client with the same id."""
        conn = reader.conn if isinstance(reader, _GuardedReader) else None
        try:
            handler, session = await BrokerProtocolHandler.init_from_connect(
                reader, writer, self.plugins_manager)
        except MQTTError:
            log.debug("invalid CONNECT from %s:%s", remote_address, remote_port)
            await writer.close()
            raise
        b = self.edge
        if conn is not None:
            conn.client_id = session.client_id or ""
        ka = session.keep_alive
        if not 0 < ka <= b.keepalive_max:
            # MQTT 3.1.1 cannot tell a client to ping sooner: refuse it (later Mosquitto
            # releases do the same with max_keepalive) rather than drop it for being silent
            await self._refuse(writer, conn, IDENTIFIER_REJECTED, "keepalive_refused",
                               f"refused: keep-alive {ka} s; broker.keepalive_max allows "
                               f"1..{b.keepalive_max}")
        user, refusal = await self._check_account(session)
        if refusal is not None:
            await self._refuse(writer, conn, refusal[0], refusal[1], refusal[2])
        if self._taken(session.client_id, user):
            await self._refuse(writer, conn, IDENTIFIER_REJECTED, "client_id_taken",
                               f"refused: client id {session.client_id!r} is another "
                               "account's session")
        if conn is not None:
            conn.keep_alive = ka
            conn.user = user
            if user is not None and user.role == "daemon":
                conn.bucket = None  # edge's own daemon republishes every sensor at 60 Hz
        # from here as amqtt 0.12's own _initialize_client_session
        if session.clean_session:
            if session.client_id:
                await self._delete_session(session.client_id)
            else:
                session.client_id = gen_client_id()
            session.parent = 0
        elif session.client_id in self._sessions:
            existing = self._sessions[session.client_id][0]
            for name in ("will_flag", "will_message", "will_topic", "will_qos", "keep_alive",
                         "username", "password"):
                setattr(existing, name, getattr(session, name))
            session = existing
            session.parent = 1
        else:
            session.parent = 0
        session.attributes[USER_KEY] = user
        session.attributes[CONN_KEY] = conn
        if conn is not None:
            conn.client_id = session.client_id or ""
        return handler, session

    def _taken(self, client_id: str | None, user: users.User | None) -> bool:
        """Whether ``client_id`` is held by another account: a session of an account (not an
        anonymous one: a squatter must not lock a sensor out) that is connected or persistent.
        A take-over by the same account, or of an anonymous session, is MQTT's usual one."""
        existing = self._sessions.get(client_id, (None, None))[0] if client_id else None
        if existing is None:
            return False
        owner = existing.attributes.get(USER_KEY)
        live = existing.transitions.is_connected() or not existing.clean_session
        return owner is not None and owner != user and bool(live)

    async def _check_account(self, session: Any
                             ) -> tuple[users.User | None, tuple[int, str, str] | None]:
        """(account, None) or (None, (CONNACK code, breach kind, detail))."""
        access = self.access
        if access.open:
            return None, None
        name = session.username
        # PBKDF2 takes ~10 ms: a thread, so other clients are served meanwhile
        user, why = await asyncio.get_running_loop().run_in_executor(
            None, access.check, name, session.password)
        if why == users.ANONYMOUS_REFUSED:
            return None, (NOT_AUTHORIZED, why, "refused: anonymous clients are not allowed "
                          "(broker.allow_anonymous = false)")
        if why is not None:
            return None, (BAD_USERNAME_PASSWORD, why,
                          f"refused: bad user name or password for {name!r}")
        if session.will_flag and not users.may_publish(user, session.will_topic or ""):
            return None, (NOT_AUTHORIZED, "will_denied",
                          f"refused: {name or 'anonymous'} may not publish its will topic "
                          f"{session.will_topic!r}")
        return user, None

    async def _authenticate(self, _session: Any, _listener: Any) -> bool:
        return True  # refused clients never get here (_initialize_client_session)

    async def _topic_filtering(self, session: Any, topic: str, action: Action) -> bool:
        """SUBSCRIBE: every topic the filter can match must be readable; PUBLISH: writable
        (cached per connection). RECEIVE, per delivered copy, is never checked: a subscription
        was allowed only if all it can deliver may be read."""
        if action is Action.RECEIVE or self.access.open:
            return True
        user = session.attributes.get(USER_KEY)
        conn: _Conn | None = session.attributes.get(CONN_KEY)
        if action is Action.PUBLISH:
            ok = conn.allowed.get(topic) if conn is not None else None
            if ok is None:
                ok = users.may_publish(user, topic)
                if conn is not None and len(conn.allowed) < 256:
                    conn.allowed[topic] = ok
            kind = "publish_denied"
        else:
            ok = users.may_subscribe(user, topic)
            kind = "subscribe_denied"
        if not ok:
            who = conn.who if conn is not None else str(session.client_id)
            self.breaches.add(kind, who, f"{user.name if user else 'anonymous'} may not "
                              f"{'publish on' if action is Action.PUBLISH else 'subscribe to'} "
                              f"{topic[:120]!r}", time.monotonic())
        return ok

    async def _create_server_instance(self, listener_name: str, listener_type: ListenerType,
                                      address: str | None, port: int, ssl_context: Any) -> Any:
        if listener_type != ListenerType.WS:
            return await super()._create_server_instance(listener_name, listener_type, address,
                                                         port, ssl_context)
        # The guard does keep-alive, so no WebSocket pings (paho answers them with unmasked
        # frames and is dropped); no per-message deflate (CPU per copy, for 1–2 KB frames); a
        # message may carry two full packets, the guard refuses bigger packets from their header.
        return await websockets.serve(
            partial(self.ws_connected, listener_name=listener_name), address, port,
            ssl=ssl_context, subprotocols=[websockets.Subprotocol("mqtt")],
            ping_interval=None, compression=None,
            max_size=max(2**20, 2 * self.edge.max_message_bytes))

    # the guard
    async def guard(self) -> None:
        """Check every connection a few times a second; runs until cancelled."""
        b = self.edge
        tick = min(TICK_MAX, b.stall_seconds / 4, b.connect_timeout / 4)
        while True:
            await asyncio.sleep(tick)
            now = time.monotonic()
            for conn in list(self.conns):
                if conn.dropped is not None:
                    continue
                if conn.transport.get_write_buffer_size() > conn.high_water:
                    conn.stalled_since = conn.stalled_since or now
                else:
                    conn.stalled_since = None
                reason = drop_reason(now=now, opened=conn.opened, last_read=conn.last_read,
                                     keep_alive=conn.keep_alive,
                                     stalled_since=conn.stalled_since,
                                     connect_timeout=b.connect_timeout,
                                     stall_seconds=b.stall_seconds)
                if reason is not None:
                    conn.drop(reason)

    async def _publish_retained_messages_for_subscription(self, subscription: tuple[str, int],
                                                          session: Any) -> None:
        """Retained messages for one of ``session``'s own subscriptions only. amqtt 0.12 calls
        this at every CONNECT for every filter *any* client holds, so a new client got the
        retained messages of others' subscriptions: of topics it never asked for, or may not
        read (edge/broker, say)."""
        holders = self._subscriptions.get(subscription[0], ())
        if any(s is session for s, _ in holders):
            await super()._publish_retained_messages_for_subscription(subscription, session)

    # edge/broker and $SYS/broker/clients/connected, retained
    async def _publish(self, topic: str, payload: bytes) -> None:
        await self.retain_message(None, topic, payload, 0)
        await self.internal_message_broadcast(topic, payload)

    async def reporter(self) -> None:
        """Publish the counters when they change (checked every second) and every 10 s."""
        last: tuple[int, dict[str, int]] | None = None
        due = 0.0
        while True:
            now = time.monotonic()
            state = (self.clients, self.breaches.snapshot())
            if state != last or now >= due:
                last, due = state, now + REPORT_EVERY
                doc = report("amqtt", state[0], state[1], self.access, self.started)
                await self._publish(REPORT_TOPIC, json.dumps(doc).encode())
                await self._publish(SYS_CLIENTS, str(state[0]).encode())
            await asyncio.sleep(REPORT_CHECK)

    async def _handle_client_session(self, reader: ReaderAdapter, writer: WriterAdapter,
                                     client_session: Any, handler: Any, server: Any,
                                     listener_name: str) -> None:
        conn: _Conn | None = client_session.attributes.get(CONN_KEY)
        if conn is not None:
            conn.accepted = True  # _authenticate says yes: the CONNACK that follows is 0
        await super()._handle_client_session(reader, writer, client_session, handler, server,
                                             listener_name)

    async def stop(self) -> None:
        """amqtt's shutdown, bounded; clients that would block it are aborted first."""
        for conn in list(self.conns):
            low = conn.transport.get_write_buffer_limits()[0]
            if conn.keep_alive is None or conn.transport.get_write_buffer_size() > low:
                conn.drop("broker stopping", logging.DEBUG)
        try:
            await asyncio.wait_for(self.shutdown(), SHUTDOWN_TIMEOUT)
        except TimeoutError:
            log.warning("amqtt did not shut down within %g s; aborting %d connections",
                        SHUTDOWN_TIMEOUT, len(self.conns))
        except Exception:
            log.exception("amqtt shutdown failed; aborting %d connections", len(self.conns))
        self._abort_all()

    def _abort_all(self) -> None:
        for conn in list(self.conns):
            conn.drop("broker stopped", logging.DEBUG)
        for server in self._servers.values():
            if server.instance is not None:
                server.instance.close()


# ---- lifetimes -------------------------------------------------------------------------------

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

    @property
    def local_host(self) -> str:
        """The address a client on this machine connects to."""
        return {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(self.host, self.host)


def _quiet_amqtt() -> None:
    """amqtt and websockets log every connection at INFO: WARNING, unless a level was chosen."""
    for name in ("amqtt", "transitions", "websockets"):
        logger = logging.getLogger(name)
        if logger.level == logging.NOTSET:
            logger.setLevel(logging.WARNING)
    amqtt_log = logging.getLogger("amqtt.broker")
    if _no_refusal_echo not in amqtt_log.filters:
        amqtt_log.addFilter(_no_refusal_echo)


def _access(b: config.Broker) -> users.Access:
    """The users file, read once at start (``edge users`` changes need a broker restart)."""
    access = users.Access.load(b.users_file, b.allow_anonymous)
    if access.users is None:
        log.warning("no users file %s: the broker is open, anyone may publish anything "
                    "(docs/security.md)", b.users_file)
    else:
        log.info("%d accounts from %s; anonymous clients %s", len(access.users), b.users_file,
                 "may read the corrected stream" if access.allow_anonymous else "refused")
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


@contextlib.asynccontextmanager
async def _amqtt(b: config.Broker) -> AsyncIterator[Running]:
    _quiet_amqtt()
    _check_tls_files(b)
    broker = _GuardedBroker(b, access=_access(b))
    amqtt_log = logging.getLogger("amqtt.broker")
    amqtt_log.addFilter(_no_startup_trace)  # the EdgeError below says it in one line
    try:
        await broker.start()
    except BrokerError as exc:
        broker._abort_all()
        cause = exc.__cause__
        why = getattr(cause, "strerror", None) or cause or exc
        raise EdgeError(f"broker: cannot listen on {b.host} port {b.port}{_ports(b)}: "
                        f"{why}") from None
    finally:
        amqtt_log.removeFilter(_no_startup_trace)
    tasks = [asyncio.create_task(broker.guard(), name="edge-broker-guard"),
             asyncio.create_task(broker.reporter(), name="edge-broker-report")]
    for task in tasks:
        task.add_done_callback(_log_crash)
    try:
        never: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        yield Running("amqtt", b.host, b.port, b.ws_port, never, b.tls_port, broker.breaches)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await broker.stop()


def _no_startup_trace(record: logging.LogRecord) -> bool:
    return record.msg != "Broker startup failed"


_AMQTT_NOISE = ("refused", "Remote info could not be retrieved", "No data to decode")


def _no_refusal_echo(record: logging.LogRecord) -> bool:
    """amqtt repeats each refusal edge.broker already counted and logged, and warns once per
    connection that closed before its CONNECT (hundreds in a scan): not those."""
    msg = str(record.msg)
    return not any(noise in msg for noise in _AMQTT_NOISE)


def _log_crash(task: asyncio.Task[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("%s crashed", task.get_name(), exc_info=task.exception())


def _run_dir() -> tuple[Path, bool]:
    """systemd's RuntimeDirectory= when set, else a private temp dir (True: ours to remove)."""
    runtime = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime and os.path.isdir(runtime):
        return Path(runtime), False
    return Path(tempfile.mkdtemp(prefix="edge-mosquitto-")), True


def _check_free(host: str, port: int) -> None:
    """EdgeError now if ``host:port`` cannot be bound: a listener of someone else's would
    otherwise answer the readiness probe for Mosquitto."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(addr)
    except OSError as exc:
        raise EdgeError(f"broker: cannot listen on {host} port {port}: "
                        f"{exc.strerror or exc}") from None


async def _until_listening(host: str, ports: list[int], exited: asyncio.Future[int],
                           timeout: float) -> None:
    deadline = time.monotonic() + timeout
    pending = list(ports)
    while pending:
        if exited.done():
            raise EdgeError(f"mosquitto exited with code {exited.result()} before listening "
                            "(its log is above)")
        if time.monotonic() > deadline:
            raise EdgeError(f"mosquitto did not listen on {host} port {pending[0]} within "
                            f"{timeout:g} s")
        try:
            _, w = await asyncio.wait_for(asyncio.open_connection(host, pending[0]), 1.0)
        except (OSError, TimeoutError):
            await asyncio.sleep(0.05)
            continue
        w.close()
        pending.pop(0)
    await asyncio.sleep(0.05)  # a listener that failed after the probed ones exits at once
    if exited.done():
        raise EdgeError(f"mosquitto exited with code {exited.result()} after starting "
                        "(its log is above)")


# Mosquitto's log lines that mean a refusal (2.0.11), and the counter each goes to
MOSQUITTO_BREACHES = (
    ("disconnected, not authorised", users.BAD_CREDENTIALS),
    ("due to oversize packet", "oversize"),
    ("has exceeded timeout", "silent"),
    ("due to malformed packet", "malformed"),
    ("due to protocol error", "malformed"),
    ("Protocol error from", "malformed"),
    ("Invalid protocol", "bad_protocol"),
    ("Invalid Will", "bad_protocol"),
    ("Outgoing messages are being dropped", "queue_full"),
)


def mosquitto_breach(line: str) -> str | None:
    """The breach counter one line of Mosquitto's log goes to, or None."""
    for needle, kind in MOSQUITTO_BREACHES:
        if needle in line:
            return kind
    return None


def _mosquitto_owner() -> tuple[int, int] | str | None:
    """Who Mosquitto will read its files as: None when it keeps our user (we are not root),
    (uid, gid) of ``mosquitto`` when it drops to it, "root" when that user does not exist."""
    if os.geteuid() != 0:
        return None
    try:
        pw = pwd.getpwnam("mosquitto")
    except KeyError:
        return "root"
    return pw.pw_uid, pw.pw_gid


def _mosquitto_files(b: config.Broker, access: users.Access, run_dir: Path
                     ) -> tuple[MosquittoFiles, list[Path], tuple[str, str] | None]:
    """Write the password, ACL (and, as root, TLS) files; (files, paths, reporter login)."""
    owner = _mosquitto_owner()
    written: list[Path] = []

    def write(name: str, data: bytes) -> str:
        path = run_dir / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        if isinstance(owner, tuple):
            os.chown(path, *owner)  # Mosquitto reads these after dropping root
        written.append(path)
        return str(path)

    if isinstance(owner, tuple):
        run_dir.chmod(0o711)  # the mosquitto user may go in, not list
    elif owner == "root":
        log.warning("running as root and there is no mosquitto user: Mosquitto is told "
                    "'user root' so it can read its files (run edge broker as another user)")
    files = MosquittoFiles(user="root" if owner == "root" else None)
    login = None
    if access.users is not None:
        if REPORTER in access.users:
            raise ConfigError(f"{b.users_file}: the account name {REPORTER} is edge's own")
        secret = secrets.token_urlsafe(18)
        # a random 144-bit secret needs no slow hash: 1000 rounds keep the start quick
        reporter = users.User(REPORTER, "daemon", "", users.hash_password(secret, 1000))
        passwords = users.mosquitto_passwords(access.users) + f"{REPORTER}:{reporter.hash}\n"
        acl = (users.mosquitto_acl(access.users)
               + f"\nuser {REPORTER}\ntopic write {REPORT_TOPIC}\ntopic read {SYS_CLIENTS}\n")
        files = MosquittoFiles(write("passwd", passwords.encode()), write("acl", acl.encode()),
                               access.allow_anonymous, user=files.user)
        login = (REPORTER, secret)
    if b.tls_port and isinstance(owner, tuple):
        # copies the mosquitto user can read; the site's key keeps its own owner and mode
        files = MosquittoFiles(files.password_file, files.acl_file, files.allow_anonymous,
                               write("tls-cert.pem", Path(b.tls_cert).read_bytes()),
                               write("tls-key.pem", Path(b.tls_key).read_bytes()), files.user)
    return files, written, login


async def _relay_log(stream: asyncio.StreamReader, breaches: limits.Breaches) -> None:
    """Pass Mosquitto's log on to our stderr, counting the refusals in it; until EOF."""
    out = getattr(sys.stderr, "buffer", None)
    while True:
        try:
            line = await stream.readline()
        except ValueError:  # a line over the stream's limit was dropped: go on
            continue
        if not line:
            return
        if out is not None:
            out.write(line)
            out.flush()
        else:
            sys.stderr.write(line.decode(errors="replace"))
        kind = mosquitto_breach(line.decode(errors="replace"))
        if kind is not None:
            breaches.count(kind)


def _mqtt_str(s: str) -> bytes:
    data = s.encode()
    return struct.pack("!H", len(data)) + data


def _packet(kind: int, body: bytes) -> bytes:
    """A control packet: type byte, remaining length (7 bits a byte, §2.2.3), body."""
    n, length = len(body), bytearray()
    while True:
        n, digit = divmod(n, 128)
        length.append(digit | (0x80 if n else 0))
        if not n:
            return bytes([kind]) + bytes(length) + body


def connect_packet(client_id: str, keepalive: int, login: tuple[str, str] | None) -> bytes:
    """CONNECT (MQTT 3.1.1, clean session), with user name and password when given."""
    flags = 0x02 | (0xC0 if login else 0)
    body = _mqtt_str("MQTT") + bytes([4, flags]) + struct.pack("!H", keepalive)
    body += _mqtt_str(client_id)
    if login:
        body += _mqtt_str(login[0]) + _mqtt_str(login[1])
    return _packet(0x10, body)


async def _read_packet(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    kind = (await reader.readexactly(1))[0]
    length, scale = 0, 1
    while True:
        byte = (await reader.readexactly(1))[0]
        length += (byte & 0x7F) * scale
        if not byte & 0x80:
            break
        scale *= 128
        if scale > 128**3:
            raise EdgeError("malformed packet from the broker")
    return kind, await reader.readexactly(length)


async def _listen_sys(reader: asyncio.StreamReader, seen: list[int]) -> None:
    """Read the reporter's packets; keep the newest client count in ``seen``."""
    while True:
        kind, body = await _read_packet(reader)
        if kind >> 4 == 3:  # PUBLISH: topic, [packet id], payload
            n = struct.unpack("!H", body[:2])[0]
            topic = body[2:2 + n].decode(errors="replace")
            payload = body[2 + n + (2 if kind & 0x06 else 0):]
            if topic == SYS_CLIENTS and payload.strip().isdigit():
                seen[:] = [int(payload)]


async def _mosquitto_reporter(host: str, port: int, login: tuple[str, str] | None,
                              access: users.Access, breaches: limits.Breaches) -> None:
    """A client of the Mosquitto child that publishes ``edge/broker`` (retained), with the
    client count from ``$SYS`` (less itself); reconnects until cancelled."""
    started = time.monotonic()
    while True:
        seen: list[int] = []
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), 5.0)
        except (OSError, TimeoutError):
            await asyncio.sleep(1.0)
            continue
        try:
            writer.write(connect_packet(f"edge-broker-{os.getpid()}", 60, login))
            kind, body = await asyncio.wait_for(_read_packet(reader), 5.0)
            if kind != 0x20 or body[1:2] != b"\x00":
                log.error("mosquitto refused edge's reporter (CONNACK %s): no edge/broker",
                          body.hex())
                await asyncio.sleep(REPORT_EVERY)
                continue
            writer.write(_packet(0x82, struct.pack("!H", 1) + _mqtt_str(SYS_CLIENTS) + b"\0"))

            listener = asyncio.create_task(_listen_sys(reader, seen),
                                           name="edge-broker-reporter-read")
            last: tuple[int, dict[str, int]] | None = None
            due = ping = 0.0
            try:
                while not listener.done():
                    now = time.monotonic()
                    state = (max(0, seen[0] - 1) if seen else 0, breaches.snapshot())
                    if state != last or now >= due:
                        last, due = state, now + REPORT_EVERY
                        doc = report("mosquitto", state[0], state[1], access, started)
                        writer.write(_packet(0x31, _mqtt_str(REPORT_TOPIC)
                                             + json.dumps(doc).encode()))
                    if now >= ping:
                        ping = now + 30.0
                        writer.write(b"\xc0\x00")  # PINGREQ: keep-alive is 60 s
                    await writer.drain()
                    await asyncio.wait([listener], timeout=REPORT_CHECK)
            finally:
                listener.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await listener
        except (OSError, TimeoutError, asyncio.IncompleteReadError, EdgeError) as exc:
            log.debug("edge/broker reporter: %r; reconnecting", exc)
        finally:
            writer.close()
        await asyncio.sleep(1.0)


@contextlib.asynccontextmanager
async def _mosquitto(b: config.Broker) -> AsyncIterator[Running]:
    _check_tls_files(b)
    access = _access(b)
    _check_free(b.host, b.port)
    if b.ws_port:
        _check_free("0.0.0.0", b.ws_port)  # Mosquitto 2.0.11 binds it on every interface
    if b.tls_port:
        _check_free(b.host, b.tls_port)
    mosquitto_conf(b)  # refuses a bad host before anything is written
    run_dir, owned = _run_dir()
    path = run_dir / "mosquitto.conf"
    try:
        files, written, login = _mosquitto_files(b, access, run_dir)
    except BaseException:
        _remove([run_dir / n for n in ("passwd", "acl", "tls-cert.pem", "tls-key.pem")],
                run_dir, owned)
        raise
    conf = mosquitto_conf(b, files)
    written.append(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(conf)
    loop = asyncio.get_running_loop()
    breaches = limits.Breaches(log)
    try:
        proc = await asyncio.create_subprocess_exec(b.mosquitto_bin, "-c", str(path),
                                                    stdin=asyncio.subprocess.DEVNULL,
                                                    stderr=asyncio.subprocess.PIPE,
                                                    limit=1 << 20)
    except OSError as exc:
        _remove(written, run_dir, owned)
        raise EdgeError(f"broker.mosquitto_bin = {b.mosquitto_bin!r}: cannot run it "
                        f"({exc.strerror or exc}); install the mosquitto package") from None
    assert proc.stderr is not None
    relay = asyncio.create_task(_relay_log(proc.stderr, breaches), name="edge-mosquitto-log")
    exited: asyncio.Future[int] = loop.create_future()
    stopping = False

    async def watch() -> None:
        code = await proc.wait()
        if not stopping and not exited.done():
            log.error("mosquitto exited with code %d", code)
            exited.set_result(code or 1)

    watcher = asyncio.create_task(watch(), name="edge-mosquitto-watch")
    running = Running("mosquitto", b.host, b.port, b.ws_port, exited, b.tls_port, breaches)
    reporter: asyncio.Task[None] | None = None
    try:
        await _until_listening(running.local_host, [p for p in (b.port, b.ws_port) if p],
                               exited, READY_TIMEOUT)
        reporter = asyncio.create_task(
            _mosquitto_reporter(running.local_host, b.port, login, access, breaches),
            name="edge-broker-report")
        reporter.add_done_callback(_log_crash)
        yield running
    finally:
        stopping = True
        if reporter is not None:
            reporter.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reporter
        if proc.returncode is None:
            proc.terminate()  # Mosquitto exits 0 on SIGTERM
            try:
                await asyncio.wait_for(proc.wait(), STOP_TIMEOUT)
            except TimeoutError:
                log.error("mosquitto did not stop within %g s; killing it", STOP_TIMEOUT)
                proc.kill()
                await proc.wait()
        await watcher
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(relay, 1.0)
        _remove(written, run_dir, owned)


def _remove(paths: Path | list[Path], run_dir: Path, owned: bool) -> None:
    for path in [paths] if isinstance(paths, Path) else paths:
        with contextlib.suppress(OSError):
            path.unlink()
    if owned:
        with contextlib.suppress(OSError):
            run_dir.rmdir()


async def _http(stack: contextlib.AsyncExitStack, cfg: config.Config) -> None:
    """Start the viewer's HTTP listener (edge.http) on this loop, when that module exists."""
    if not cfg.http.enabled:
        return
    if importlib.util.find_spec("edge.http") is None:
        log.info("http: edge.http is not installed; not serving the viewer")
        return
    viewer: Any = importlib.import_module("edge.http")
    server = await viewer.serve(cfg.http, cfg.broker.ws_port)
    if server is not None:
        stack.push_async_callback(_close_server, server)


async def _close_server(server: asyncio.AbstractServer) -> None:
    server.close()
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(server.wait_closed(), CLOSE_GRACE)


_BACKENDS: dict[str, Callable[[config.Broker], contextlib.AbstractAsyncContextManager[Running]]]
_BACKENDS = {"amqtt": _amqtt, "mosquitto": _mosquitto}


@contextlib.asynccontextmanager
async def running(cfg: config.Config, *, http: bool = False) -> AsyncIterator[Running]:
    """The broker of ``cfg.broker.backend``, listening on entry, stopped (bounded) on exit.

    With ``http`` the viewer's HTTP listener runs on the same loop when ``http.enabled``.
    Raises EdgeError when a port cannot be bound or Mosquitto cannot start.
    """
    async with contextlib.AsyncExitStack() as stack:
        b = await stack.enter_async_context(_BACKENDS[cfg.broker.backend](cfg.broker))
        if http:
            await _http(stack, cfg)
        yield b


def _advertise(cfg: config.Config) -> contextlib.AbstractContextManager[Any]:
    """DNS-SD while the broker runs (edge.discovery); not for a loopback-only broker, which
    nobody else could reach (the test suite's, say)."""
    if cfg.broker.host.startswith("127.") or cfg.broker.host in ("::1", "localhost"):
        return contextlib.nullcontext()
    return discovery.advertise(cfg)


async def _serve(cfg: config.Config, on_ready: Callable[[], object] | None) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)  # signals only set the event
    with _advertise(cfg):
        async with running(cfg, http=True) as b:
            log.info("broker %s listening on %s port %d%s%s", b.backend, b.host, b.port,
                     f", WebSockets port {b.ws_port}" if b.ws_port else "",
                     f", TLS port {b.tls_port}" if b.tls_port else "")
            # WATCHDOG=1 from this loop while it turns (and Mosquitto, if that, still runs)
            beat = asyncio.create_task(service.heartbeat(alive=lambda: not b.exited.done()),
                                       name="edge-broker-heartbeat")
            beat.add_done_callback(_log_crash)
            if on_ready is not None:
                on_ready()
            stopped: asyncio.Future[Any] = asyncio.ensure_future(stop.wait())
            await asyncio.wait([stopped, b.exited], return_when=asyncio.FIRST_COMPLETED)
            stopped.cancel()
            code = 0 if stop.is_set() else b.exited.result()
            service.stopping()
            beat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await beat
            log.info("broker stopping")
    return code


def _run(coro: Coroutine[Any, Any, T]) -> T:
    """Run on uvloop when it is installed (5–14 % less amqtt CPU, measured), else asyncio."""
    try:
        uvloop: Any = importlib.import_module("uvloop")
    except ImportError:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


def serve(cfg: config.Config, on_ready: Callable[[], object] | None = None) -> int:
    """``edge broker``: run until SIGTERM/SIGINT; the exit code (0 after a signal).

    ``on_ready()`` is called once every listener accepts connections (systemd's READY=1).
    Raises EdgeError when the broker cannot start.
    """
    return _run(_serve(cfg, on_ready))


__all__ = ["PLUGINS", "REPORT_TOPIC", "SYS_CLIENTS", "Framer", "MosquittoFiles", "Running",
           "amqtt_config", "breach_kind", "check_tls", "connect_packet", "drop_reason",
           "mosquitto_breach", "mosquitto_conf", "report", "running", "serve"]
