"""Raw MQTT 3.1.1 packets, for the few places that speak the protocol below paho: the
supervisor's readiness probe, the Mosquitto backend's reporter, the abuse and broker benchmarks,
and the tests' misbehaving clients. The one place packets are built; the broker's own reading
side is ``edge.broker.guard.Framer``."""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING

from edge.errors import EdgeError

if TYPE_CHECKING:  # the supervisor imports this module and nothing of asyncio
    import asyncio


def varint(n: int) -> bytes:
    """MQTT's variable-length integer (remaining length): 7 bits a byte, least significant first."""
    out = bytearray()
    while True:
        n, digit = divmod(n, 128)
        out.append(digit | (0x80 if n else 0))
        if not n:
            return bytes(out)


def mstr(b: bytes) -> bytes:
    """An MQTT string: a 16-bit big-endian length, then the bytes."""
    return struct.pack("!H", len(b)) + b


def packet(kind: int, body: bytes) -> bytes:
    """A whole packet: the first byte (type and flags), the remaining length, the body."""
    return bytes([kind]) + varint(len(body)) + body


def connect(client_id: bytes, keepalive: int = 60,
            login: tuple[str, str] | None = None) -> bytes:
    """CONNECT, clean session, MQTT 3.1.1; with user name and password when ``login`` is given."""
    flags = 0x02 | (0xC0 if login else 0)
    body = mstr(b"MQTT") + bytes([4, flags]) + struct.pack("!H", keepalive) + mstr(client_id)
    if login:
        body += mstr(login[0].encode()) + mstr(login[1].encode())
    return packet(0x10, body)


def subscribe(topic: str, packet_id: int = 1, qos: int = 0) -> bytes:
    """SUBSCRIBE to one filter."""
    return packet(0x82, struct.pack("!H", packet_id) + mstr(topic.encode()) + bytes([qos]))


def publish(topic: str, payload: bytes, retain: bool = False) -> bytes:
    """QoS 0 PUBLISH; its size as both brokers count it is 1 + 2 + len(topic) + len(payload)."""
    return packet(0x30 | int(retain), mstr(topic.encode()) + payload)


def parse_publish(kind: int, body: bytes) -> tuple[str, bytes]:
    """(topic, payload) of a PUBLISH's body; ``kind`` is its first byte (QoS > 0: a packet id)."""
    n = struct.unpack("!H", body[:2])[0]
    topic = body[2:2 + n].decode(errors="replace")
    return topic, body[2 + n + (2 if kind & 0x06 else 0):]


async def read_packet(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """The next packet: (first byte, body). EdgeError on a malformed remaining length."""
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


PINGREQ = b"\xc0\x00"
DISCONNECT = b"\xe0\x00"
