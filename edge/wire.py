"""Raw MQTT 3.1.1 packets, for the few places that speak the protocol below paho: the
supervisor's readiness probe, the abuse and broker benchmarks, and the tests' misbehaving
clients. The broker's own reading side is ``edge.broker.Framer``."""

from __future__ import annotations

import struct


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


def connect(client_id: bytes, keepalive: int = 60) -> bytes:
    """CONNECT, clean session, MQTT 3.1.1."""
    return packet(0x10, mstr(b"MQTT") + bytes([4, 0x02]) + struct.pack("!H", keepalive)
                  + mstr(client_id))


DISCONNECT = b"\xe0\x00"
