"""Broker CPU at edge's load: T topics × R Hz of P-byte frames relayed to N subscribers.

Variants: ``amqtt`` (amqtt 0.12 with the minimal plugin set, no guard), ``guarded`` (edge's
broker: the same plus the guard), ``guarded-uvloop`` (that on uvloop, when installed) and
``mosquitto`` (from ``mosquitto_conf``). Each broker runs in its own process; the load is raw
sockets in this one (publishers paced by the clock, subscribers read and discard; one of them
parses packets for the latency of the timestamp each payload starts with). CPU is the broker
process's user + system time over the measured window (/proc/PID/stat), so other processes on
the machine do not count, though they do compete for the cores. Bounded: every run lasts
``--seconds`` after a 1 s warm-up. µs/msg is the broker's CPU time per received PUBLISH (all its
copies included): unlike CPU %, it does not drop when the machine is too busy to give the broker
the time it needs (then ``delivered`` falls below 100 % as well).
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import importlib.util
import math
import os
import selectors
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from amqtt.broker import Broker as AmqttBroker

from edge import broker, config, wire

HOST = "127.0.0.1"
TICK = os.sysconf("SC_CLK_TCK")


_packet = wire.packet


def _str(s: str) -> bytes:
    return wire.mstr(s.encode())


def _connect(port: int, client_id: str, subscribe: str | None = None) -> socket.socket:
    s = socket.create_connection((HOST, port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    s.sendall(_packet(0x10, _str("MQTT") + bytes([4, 2]) + struct.pack("!H", 60)
                      + _str(client_id)))
    assert s.recv(4) == b"\x20\x02\x00\x00", "no CONNACK"
    if subscribe:
        s.sendall(_packet(0x82, struct.pack("!H", 1) + _str(subscribe) + b"\x00"))
        assert s.recv(5)[0] == 0x90, "no SUBACK"
    s.setblocking(False)
    return s


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _wait_port(port: int, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"broker exited with {proc.returncode}")
        try:
            _connect(port, "bench-probe").close()
            return
        except OSError:
            time.sleep(0.05)
    raise SystemExit("broker did not listen")


class _Probe:
    """Parses one subscriber's stream: latency of each PUBLISH's leading timestamp."""

    def __init__(self) -> None:
        self.buf = bytearray()
        self.latencies: list[float] = []

    def feed(self, data: bytes, now_ns: int) -> None:
        buf = self.buf
        buf += data
        while len(buf) >= 2:
            length, scale, i = 0, 1, 1
            while i < len(buf):
                byte = buf[i]
                length += (byte & 0x7F) * scale
                i += 1
                if not byte & 0x80:
                    break
                scale *= 128
            else:
                return
            if len(buf) < i + length:
                return
            if buf[0] >> 4 == 3:  # PUBLISH, QoS 0: topic, then our payload
                tlen = struct.unpack_from("!H", buf, i)[0]
                sent = struct.unpack_from("!q", buf, i + 2 + tlen)[0]
                self.latencies.append((now_ns - sent) / 1e6)
            del buf[:i + length]


def _held(broker_port: int, client_port: int) -> bool:
    """Whether the broker still has the connection from ``client_port`` established."""
    local, remote = f":{broker_port:04X}", f":{client_port:04X}"
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        f = line.split()
        if f[1].endswith(local) and f[2].endswith(remote):
            return f[3] == "01"
    return False


def _stalled(port: int) -> socket.socket:
    """A subscriber that never reads: a 4 KB receive window, so the broker's buffer fills."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect((HOST, port))
    s.sendall(_packet(0x10, _str("MQTT") + bytes([4, 2]) + struct.pack("!H", 60)
                      + _str("bench-stalled")) + _packet(0x82, struct.pack("!H", 1)
                                                         + _str("bench/+") + b"\x00"))
    return s


def measure(pid: int, port: int, *, topics: int, rate: float, payload: int, subscribers: int,
            seconds: float, stalled: bool = False) -> dict[str, float]:
    pubs = [_connect(port, f"bench-pub-{t}") for t in range(topics)]
    subs = [_connect(port, f"bench-sub-{n}", subscribe="bench/+") for n in range(subscribers)]
    stuck = _stalled(port) if stalled else None
    stuck_port = stuck.getsockname()[1] if stuck else 0
    dropped_at = float("nan")
    rss_max, next_check = 0.0, 0.0
    probe = _Probe()
    sel = selectors.DefaultSelector()
    for n, s in enumerate(subs):
        sel.register(s, selectors.EVENT_READ, n)
    pad = b"x" * max(0, payload - 8)
    period = 1.0 / rate
    start = time.monotonic()
    warm_end, end = start + 1.0, start + 1.0 + seconds
    next_tick = start
    cpu0 = received = sent = 0.0
    while (now := time.monotonic()) < end:
        if now >= next_check:
            next_check = now + 0.5
            rss_max = max(rss_max, _rss_mb(pid))
            if stuck and math.isnan(dropped_at) and not _held(port, stuck_port):
                dropped_at = now - start
        if now >= next_tick:
            for t, s in enumerate(pubs):
                s.send(_packet(0x30, _str(f"bench/{t}") + struct.pack("!q", time.monotonic_ns())
                               + pad))
            if now >= warm_end:
                sent += topics
            next_tick += period
        if cpu0 == 0.0 and now >= warm_end:
            cpu0, t0 = _cpu_seconds(pid), now
            probe.latencies.clear()
        for key, _ in sel.select(max(0.0, next_tick - time.monotonic())):
            data = key.fileobj.recv(1 << 18)  # type: ignore[union-attr]
            if key.data == 0:
                probe.feed(data, time.monotonic_ns())
            elif now >= warm_end:
                received += len(data)
    cpu_s = _cpu_seconds(pid) - cpu0
    cpu = cpu_s / (time.monotonic() - t0) * 100
    lat = sorted(probe.latencies) or [float("nan")]
    for s in pubs + subs + ([stuck] if stuck else []):
        s.close()
    per_copy = len("bench/0") + 2 + payload + 3
    return {"cpu": cpu, "us": cpu_s / max(1.0, sent) * 1e6,
            "p50": lat[len(lat) // 2], "p99": lat[int(len(lat) * 0.99)],
            "delivered": received / max(1.0, sent * (subscribers - 1) * per_copy),
            "rss": _rss_mb(pid), "rss_max": rss_max, "dropped_at": dropped_at}


class _Replay:
    """A reader that hands out the pieces of one packet over and over, as amqtt reads them."""

    def __init__(self, pieces: list[bytes]) -> None:
        self.pieces, self.i = pieces, 0

    async def read(self, _n: int = -1) -> bytes:
        piece = self.pieces[self.i]
        self.i = (self.i + 1) % len(self.pieces)
        return piece

    def feed_eof(self) -> None:
        pass


class _Transport(asyncio.WriteTransport):
    def get_extra_info(self, name: str, default: object = None) -> object:
        return ("127.0.0.1", 1) if name == "peername" else default

    def get_write_buffer_limits(self) -> tuple[int, int]:
        return 16384, 65536


def micro(payload: int, n: int = 100_000) -> None:
    """The guard's work per received PUBLISH: a wrapped reader against the bare one (µs)."""
    topic = "skeleton/raw/kinect"
    packet = _packet(0x30, _str(topic) + b"x" * payload)
    cuts = [1, 1, 1] if len(packet) - 3 >= 128 else [1, 1]  # type, remaining length
    cuts += [2, len(topic), payload]  # topic length, topic, payload
    pieces, pos = [], 0
    for c in cuts:
        pieces.append(packet[pos:pos + c])
        pos += c

    async def per_packet(reader: object) -> float:
        t = time.perf_counter()
        for _ in range(n):
            for _ in cuts:
                await reader.read(1)  # type: ignore[attr-defined]
        return (time.perf_counter() - t) / n * 1e6

    async def both() -> tuple[float, float]:
        conn = broker.guard._Conn(_Transport(), 1 << 20)
        bare = min([await per_packet(_Replay(pieces)) for _ in range(3)])
        guarded = min([await per_packet(broker.guard._GuardedReader(_Replay(pieces), conn))
                       for _ in range(3)])
        return bare, guarded

    bare, guarded = asyncio.run(both())
    print(f"guard, per received PUBLISH of {payload} B ({len(cuts)} reads): "
          f"{guarded - bare:.1f} µs over the bare reads' {bare:.1f} µs "
          "(amqtt spends ~400–550 µs on one, shared/notes/brokers.md)")


def start(variant: str, port: int, tmp: Path) -> subprocess.Popen[bytes]:
    if variant == "mosquitto":
        b = config.Broker(host=HOST, port=port, ws_port=0, max_connections=1000)
        conf = tmp / f"mosquitto-{port}.conf"
        conf.write_text(broker.mosquitto_conf(b).replace("log_type information\n", ""))
        return subprocess.Popen(["mosquitto", "-c", str(conf)], stderr=subprocess.DEVNULL)
    return subprocess.Popen([sys.executable, __file__, "--serve", variant, str(port)],
                            stderr=subprocess.DEVNULL)


def serve(variant: str, port: int) -> None:
    """The broker side of one run, in its own process, until SIGTERM."""
    cfg = config.with_overrides(config.Config(), {"broker.host": HOST, "broker.port": port,
                                                  "broker.ws_port": 0,
                                                  "broker.max_connections": 1000})

    async def main() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        if variant == "amqtt":
            plain = AmqttBroker(broker.amqtt_config(cfg.broker))
            await plain.start()
            await stop.wait()
            await asyncio.wait_for(plain.shutdown(), 3)
            return
        async with broker.running(cfg):
            await stop.wait()

    if variant.endswith("uvloop"):
        importlib.import_module("uvloop").run(main())
    else:
        asyncio.run(main())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--serve", nargs=2, metavar=("VARIANT", "PORT"), help=argparse.SUPPRESS)
    p.add_argument("--subscribers", default="1,10,20", help="comma-separated N (default 1,10,20)")
    p.add_argument("--topics", type=int, default=6)
    p.add_argument("--rate", type=float, default=60.0, help="Hz per topic")
    p.add_argument("--payload", type=int, default=1500, help="bytes")
    p.add_argument("--seconds", type=float, default=8.0, help="measured window per run")
    p.add_argument("--variants", default="amqtt,guarded,guarded-uvloop,mosquitto")
    p.add_argument("--stalled", action="store_true",
                   help="add a subscriber that never reads; show when it is dropped and RSS")
    p.add_argument("--repeat", type=int, default=1,
                   help="runs per row, interleaved; the median is shown")
    args = p.parse_args()
    if args.serve:
        serve(args.serve[0], int(args.serve[1]))
        return
    variants = args.variants.split(",")
    if importlib.util.find_spec("uvloop") is None:
        variants = [v for v in variants if not v.endswith("uvloop")]
    print(f"{args.topics} topics × {args.rate:g} Hz × {args.payload} B → N subscribers "
          f"(each gets every topic); {args.seconds:g} s per run, loopback, {os.cpu_count()} cores")
    micro(args.payload)
    print(f"{'variant':<16}{'N':>4}{'CPU %':>8}{'µs/msg':>8}{'p50 ms':>8}{'p99 ms':>8}"
          f"{'delivered':>10}{'RSS MB':>8}" + (f"{'max RSS':>8}{'stalled dropped':>16}"
                                               if args.stalled else ""))
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(x) for x in args.subscribers.split(",")]:
            rows: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
            for _ in range(args.repeat):
                for variant in variants:
                    rows[variant].append(run(variant, n, args, Path(tmp)))
            for variant, runs in rows.items():
                r = {k: statistics.median(x[k] for x in runs) for k in runs[0]}
                extra = (f"{r['rss_max']:>8.0f}{r['dropped_at']:>14.1f} s" if args.stalled
                         else "")
                print(f"{variant:<16}{n:>4}{r['cpu']:>8.1f}{r['us']:>8.0f}{r['p50']:>8.2f}"
                      f"{r['p99']:>8.2f}{r['delivered']:>10.1%}{r['rss']:>8.0f}" + extra,
                      flush=True)


def run(variant: str, n: int, args: argparse.Namespace, tmp: Path) -> dict[str, float]:
    with socket.socket() as s:
        s.bind((HOST, 0))
        port = s.getsockname()[1]
    proc = start(variant, port, tmp)
    try:
        _wait_port(port, proc)
        return measure(proc.pid, port, topics=args.topics, rate=args.rate, payload=args.payload,
                       subscribers=n + 1, seconds=args.seconds, stalled=args.stalled)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()

if __name__ == "__main__":
    main()
