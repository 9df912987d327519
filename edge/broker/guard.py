"""amqtt's connection guard: the pure drop rules (``drop_reason``, ``Framer``) and the reader and
writer wrappers that stamp every read, follow the MQTT framing and pace each client's PUBLISHes.

amqtt 0.12 as shipped must not face a network (shared/notes/brokers.md): a subscriber that stops
reading leaks memory without bound (amqtt #308), keep-alive is not enforced, a PUBLISH of any
size is buffered, a connection that never sends CONNECT is kept forever. These wrappers, and the
guard task of ``edge.broker.amqtt``, fix that at the connection, where a plugin cannot reach.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import struct
import time
from typing import Any

from amqtt.adapters import ReaderAdapter, WriterAdapter
from websockets.exceptions import ConnectionClosed

from edge import limits, users

log = logging.getLogger("edge.broker")

KEEPALIVE_FACTOR = 1.5  # MQTT 3.1.1 §3.1.2.10: silent for 1.5 × keep-alive means gone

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
