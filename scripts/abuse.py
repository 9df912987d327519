"""Abuse a broker over raw sockets, then check it still serves: edge's hostile-client suite.

Each attack opens its own connections on loopback and misbehaves in one way: garbage bytes,
oversized and truncated packets, malformed lengths, wrong protocol names and levels, protocol
violations after CONNECT, bad topics and filters, invalid QoS, an enormous client id, many
subscriptions, connections that never send CONNECT, hundreds of abrupt disconnects, and SKEL/1
payloads that are not frames on the raw topic (for the daemon to drop). After every attack a
well-behaved client must still get its CONNACK (``serves``); the broker's RSS is sampled when
``--pid`` is given. Bounded: ``--rounds`` repeats the whole suite, every socket has a timeout.

    scripts/abuse --port 1883 [--host 127.0.0.1] [--rounds 3] [--pid PID] [--quick]

Exit 0 when the broker served after every attack, 1 when it stopped.
"""

from __future__ import annotations

import argparse
import contextlib
import random
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge import wire

TIMEOUT = 2.0  # s: every socket operation here


varint, mstr, packet = wire.varint, wire.mstr, wire.packet


def connect(client_id: bytes = b"abuse", *, name: bytes = b"MQTT", level: int = 4,
            flags: int = 0x02, keepalive: int = 30) -> bytes:
    return packet(0x10, mstr(name) + bytes([level, flags]) + struct.pack("!H", keepalive)
                  + mstr(client_id))


def publish(topic: bytes, payload: bytes, flags: int = 0) -> bytes:
    body = mstr(topic) + (b"\x00\x01" if flags & 0x06 else b"") + payload
    return packet(0x30 | flags, body)


def subscribe(*filters: bytes, qos: int = 0, packet_id: int = 1) -> bytes:
    return packet(0x82, struct.pack("!H", packet_id)
                  + b"".join(mstr(f) + bytes([qos]) for f in filters))


CONNACK_OK = b"\x20\x02\x00\x00"


@dataclass
class Target:
    host: str
    port: int
    pid: int | None = None
    rss: list[tuple[str, float]] = field(default_factory=list)
    sensor: tuple[str, str] | None = None  # a sensor account (name = its sensor), for bad frames

    @contextlib.contextmanager
    def sock(self, linger_reset: bool = False) -> Iterator[socket.socket]:
        s = socket.create_connection((self.host, self.port), TIMEOUT)
        s.settimeout(TIMEOUT)
        try:
            yield s
        finally:
            if linger_reset:  # close with a RST: an abrupt disconnect
                with contextlib.suppress(OSError):
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            s.close()

    def session(self, client_id: bytes, login: tuple[str, str] | None = None) -> socket.socket:
        """A connection with its CONNECT accepted (as ``login`` when given)."""
        s = socket.create_connection((self.host, self.port), TIMEOUT)
        s.settimeout(TIMEOUT)
        s.sendall(wire.connect(client_id, 30, login) if login else connect(client_id))
        if recv_exactly(s, 4) != CONNACK_OK:
            s.close()
            raise ConnectionError("CONNECT refused")
        return s

    def serves(self) -> bool:
        """A well-behaved client still gets its CONNACK and a PINGRESP."""
        for _ in range(3):
            try:
                with self.sock() as s:
                    s.sendall(connect(b"abuse-probe"))
                    if recv_exactly(s, 4) == CONNACK_OK:
                        s.sendall(b"\xc0\x00")
                        ok = recv_exactly(s, 2) == b"\xd0\x00"
                        s.sendall(b"\xe0\x00")
                        return ok
            except OSError:
                time.sleep(0.2)
        return False

    def sample(self, label: str) -> None:
        if self.pid is not None:
            self.rss.append((label, rss_mb(self.pid)))


def recv_exactly(s: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = s.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def drain(s: socket.socket, seconds: float = 0.2) -> None:
    """Read what the broker answers (or its close) for a moment."""
    s.settimeout(seconds)
    with contextlib.suppress(OSError):
        while s.recv(65536):
            pass


def rss_mb(pid: int) -> float:
    """RSS of ``pid`` and its children (Mosquitto under edge's broker process), MB."""
    pids = [pid]
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            pids += [int(p) for p in (task / "children").read_text().split()]
    total = 0.0
    for p in pids:
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
    return total


# ---- the attacks: each (target, rng, scale) → how many connections it used ---------------

def garbage(t: Target, rng: random.Random, n: int) -> int:
    for _ in range(n):
        with t.sock(linger_reset=rng.random() < 0.5) as s, contextlib.suppress(OSError):
            s.sendall(rng.randbytes(rng.randrange(1, 2048)))
            drain(s, 0.02)
    return n


def oversized(t: Target, rng: random.Random, n: int) -> int:
    for i in range(n):
        with t.sock() as s, contextlib.suppress(OSError):
            s.sendall(connect(b"big-%d" % i))
            if i % 2:  # a header that claims 200 MB, then some of it
                s.sendall(b"\x30" + varint(200 << 20) + b"\x00\x01t" + b"x" * 65536)
            else:  # a real 1 MB PUBLISH
                s.sendall(publish(b"skeleton/raw/abuse", rng.randbytes(1 << 20)))
            drain(s, 0.05)
    return n


def truncated(t: Target, rng: random.Random, n: int) -> int:
    whole = [connect(b"trunc"), publish(b"skeleton/raw/abuse", b"SKEL/1 seq=1 t=0\n" * 20),
             subscribe(b"skeleton/corrected/#")]
    for i in range(n):
        p = whole[i % len(whole)]
        with t.sock(linger_reset=True) as s, contextlib.suppress(OSError):
            if i % len(whole):
                s.sendall(connect(b"trunc-%d" % i))
            s.sendall(p[:rng.randrange(1, len(p))])
    return n


def bad_lengths(t: Target, _rng: random.Random, n: int) -> int:
    for i in range(n):
        with t.sock() as s, contextlib.suppress(OSError):
            s.sendall(bytes([0x10 if i % 2 else 0x30]) + b"\xff\xff\xff\xff\xff\x01")
            drain(s, 0.05)
    return n


def protocols(t: Target, _rng: random.Random, n: int) -> int:
    cases: list[dict[str, Any]] = [
        {"level": 5}, {"level": 3}, {"level": 0}, {"level": 255},
        {"name": b"MQIsdp", "level": 3}, {"name": b"HTTP"}, {"flags": 0x01},  # reserved flag
        {"flags": 0x40}, {"flags": 0x02 | 0x18}]  # password without user; will QoS 3
    used = 0
    for _ in range(max(1, n // len(cases))):
        for kw in cases:
            with t.sock() as s, contextlib.suppress(OSError):
                s.sendall(connect(b"proto", **kw))
                drain(s, 0.05)
            used += 1
    return used


def violations(t: Target, _rng: random.Random, n: int) -> int:
    """Valid CONNECT, then what MQTT 3.1.1 forbids."""
    bad = [connect(b"again"),  # a second CONNECT
           publish(b"skeleton/+/x", b"wildcard"), publish(b"", b"empty topic"),
           publish(b"$SYS/broker/fake", b"sys"), publish(b"a\x00b", b"nul"),
           packet(0x36, mstr(b"t") + b"\x00\x01qos3"),  # QoS 3
           subscribe(b"a/#/b"), subscribe(b"+x"), subscribe(b""), subscribe(b"t", qos=3),
           packet(0x80, b"\x00\x01" + mstr(b"t") + b"\x00"),  # SUBSCRIBE with flags 0
           packet(0xF0, b"reserved type"), packet(0x20, b"\x00\x00"),  # CONNACK from a client
           b"\xc0\x05junk!"]  # PINGREQ with a body
    used = 0
    for i in range(max(1, n // len(bad))):
        for j, p in enumerate(bad):
            with contextlib.suppress(OSError):
                s = t.session(b"viol-%d-%d" % (i, j))
                with s:
                    s.sendall(p)
                    drain(s, 0.05)
            used += 1
    return used


def big_id_and_many_subscriptions(t: Target, _rng: random.Random, n: int) -> int:
    with t.sock() as s, contextlib.suppress(OSError):
        s.sendall(connect(b"i" * 60000))
        drain(s, 0.1)
    with contextlib.suppress(OSError):
        s = t.session(b"many-subs")
        with s:
            for k in range(0, 20 * n, 50):
                s.sendall(subscribe(*(b"skeleton/corrected/x%d" % (k + m) for m in range(50)),
                                    packet_id=1 + k % 60000))
            drain(s, 0.2)
    return 2


def silent(t: Target, _rng: random.Random, n: int) -> int:
    socks = [socket.create_connection((t.host, t.port), TIMEOUT) for _ in range(n)]
    time.sleep(0.2)
    for s in socks:
        s.close()
    return n


def abrupt(t: Target, rng: random.Random, n: int) -> int:
    used = 0
    for i in range(n):
        with t.sock(linger_reset=True) as s, contextlib.suppress(OSError):
            s.sendall(connect(b"abrupt-%d" % i, flags=0x02))
            if rng.random() < 0.5:
                s.sendall(subscribe(b"skeleton/corrected/#"))
            if rng.random() < 0.3:
                recv_exactly(s, 4)
        used += 1
    return used


def bad_frames(t: Target, rng: random.Random, n: int) -> int:
    """Raw-topic payloads that are not SKEL/1 frames: the daemon must drop every one. Sent as
    the sensor account when one is given (a broken camera app), else anonymously (which the
    broker refuses: anonymous clients may not publish)."""
    junk = [b"", b"\x00\xff" * 50, b"SKEL/1\n", b"SKEL/1 seq=x t=0\n", b"SKEL/2 seq=1 t=0\n",
            b"SKEL/1 seq=1 t=nan\n", b"SKEL/1 seq=1 t=0\nbody 1\nHead 1 2\n",
            b"SKEL/1 seq=1 t=0\nbody 1\nHead inf 0 0 T\n", b"SKEL/1 seq=1 t=0\nbody 1\nbody 1\n",
            b"SKEL/1 seq=1 t=0 topo=nope\n", b"SKEL/1 seq=1 t=0\nHead 0 0 0 T\n",
            b"SKEL/1 seq=1 t=0\n" + b"body x\n" * 100, "SKEL/1 seq=1 t=0 é\n".encode(),
            b"SKEL/1 seq=1 t=1e999\n", b"SKEL/1 seq=99999999999999999999999 t=0\n"]
    with contextlib.suppress(OSError):
        s = t.session(b"bad-frames", t.sensor)
        topic = f"skeleton/raw/{t.sensor[0] if t.sensor else 'abuse'}".encode()
        with s:
            for k in range(n):
                payload = junk[k % len(junk)] if k < len(junk) else rng.choice(junk)
                s.sendall(publish(topic, payload))
            drain(s, 0.1)
    return 1


ATTACKS: list[tuple[str, Callable[[Target, random.Random, int], int], int]] = [
    ("garbage bytes", garbage, 60),
    ("oversized packets", oversized, 6),
    ("truncated packets", truncated, 60),
    ("malformed lengths", bad_lengths, 20),
    ("wrong protocol names and levels", protocols, 27),
    ("violations after CONNECT", violations, 28),
    ("60 kB client id, many subscriptions", big_id_and_many_subscriptions, 50),
    ("connections without CONNECT", silent, 50),
    ("abrupt disconnects", abrupt, 300),
    ("bad SKEL/1 frames", bad_frames, 150),
]


def run(t: Target, rounds: int = 1, scale: float = 1.0, seed: int = 7,
        out: Callable[[str], object] = print) -> bool:
    """Every attack ``rounds`` times (``scale`` × its count); False once the broker stopped
    serving. Prints one line per attack."""
    rng = random.Random(seed)
    t.sample("start")
    for r in range(rounds):
        for name, attack, count in ATTACKS:
            start = time.monotonic()
            used = attack(t, rng, max(1, int(count * scale)))
            ok = t.serves()
            out(f"round {r + 1} {name:<38} {used:>4} connections {time.monotonic() - start:5.2f} s"
                f"  {'serves' if ok else 'NOT SERVING'}")
            if not ok:
                return False
        t.sample(f"round {r + 1}")
    if t.rss:
        out("RSS MB: " + ", ".join(f"{label} {mb:.0f}" for label, mb in t.rss))
    return True


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=1883)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--pid", type=int, default=None, help="the broker's pid, for its RSS")
    p.add_argument("--quick", action="store_true", help="a tenth of each attack")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--sensor", default=None, metavar="NAME:PASSWORD",
                   help="a sensor account whose own raw topic gets the bad frames")
    args = p.parse_args()
    login = tuple(args.sensor.split(":", 1)) if args.sensor else None
    target = Target(args.host, args.port, args.pid,
                    sensor=(login[0], login[1]) if login and len(login) == 2 else None)
    if not target.serves():
        sys.exit(f"no broker serving on {args.host}:{args.port}")
    ok = run(target, args.rounds, 0.1 if args.quick else 1.0, args.seed)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
