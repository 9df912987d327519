"""What accounts and topic rules cost amqtt: edge's checks against amqtt's stock plugins.

T publishers send R Hz of P-byte frames on ``skeleton/corrected/<t>`` to N anonymous subscribers
of ``skeleton/corrected/+`` (edge's real topics and roles). Variants, each broker in its own
process (CPU is that process's user + system time, /proc/PID/stat):

- ``amqtt``: plain amqtt 0.12, minimal plugin set, no accounts (the reference);
- ``amqtt-stock-acl``: the same plus amqtt's stock ``TopicAccessControlListPlugin`` with the
  same rules (subscribe and publish ACLs for the anonymous user), which runs per delivered copy;
- ``edge-open``: edge's guarded broker without accounts (``broker.open = true``);
- ``edge-accounts``: edge's guarded broker with a users file: the publishers log in with the
  daemon's account (PBKDF2 at CONNECT), subscriptions and publishes are checked by edge's hooks.

Also prints how long an authenticated CONNECT takes (PBKDF2-SHA512, 20 000 rounds, in a worker
thread). Bounded: each run lasts ``--seconds`` after a 1 s warm-up. Numbers, never assertions.
"""

from __future__ import annotations

import argparse
import asyncio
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
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_broker as bb

from edge import broker, config, users, wire

HOST = "127.0.0.1"
DAEMON = ("edge", "bench-daemon-password")
VARIANTS = ("amqtt", "amqtt-stock-acl", "edge-open", "edge-accounts")


def _connect(port: int, client_id: str, subscribe: str | None = None,
             login: tuple[str, str] | None = None) -> socket.socket:
    s = socket.create_connection((HOST, port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    s.sendall(wire.connect(client_id.encode(), 60, login))
    ack = s.recv(4)
    assert ack == b"\x20\x02\x00\x00", f"CONNACK {ack.hex()}"
    if subscribe:
        s.sendall(bb._packet(0x82, struct.pack("!H", 1) + bb._str(subscribe) + b"\x00"))
        suback = s.recv(5)
        assert suback[0] == 0x90 and suback[4] != 0x80, f"SUBACK {suback.hex()}"
    s.setblocking(False)
    return s


def _stock_plugins() -> dict[str, Any]:
    read = list(users.RULES[None][0])
    return {
        "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True},
        "amqtt.plugins.topic_checking.TopicAccessControlListPlugin": {
            "acl": {"anonymous": read},  # subscribe ACL (the only accepted key name)
            "publish_acl": {"anonymous": ["skeleton/corrected/#", "edge/info", "edge/status"]},
        },
    }


def serve(variant: str, port: int, users_file: str) -> None:
    """The broker side of one run, until SIGTERM."""
    overrides = {"broker.host": HOST, "broker.port": port, "broker.ws_port": 0,
                 "broker.max_connections": 1000, "broker.users_file": users_file,
                 "broker.open": variant == "edge-open"}
    cfg = config.with_overrides(config.Config(), overrides)

    async def main() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        if variant.startswith("amqtt"):
            plugins = _stock_plugins() if variant == "amqtt-stock-acl" else None
            plain = bb.AmqttBroker(broker.amqtt_config(cfg.broker, plugins))
            await plain.start()
            await stop.wait()
            await asyncio.wait_for(plain.shutdown(), 3)
            return
        async with broker.running(cfg):
            await stop.wait()

    asyncio.run(main())


def _wait(port: int, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"broker exited with {proc.returncode}")
        try:
            _connect(port, "bench-probe").close()
            return
        except (OSError, AssertionError):
            time.sleep(0.05)
    raise SystemExit("broker did not listen")


def measure(pid: int, port: int, *, login: tuple[str, str] | None, topics: int, rate: float,
            payload: int, subscribers: int, seconds: float) -> dict[str, float]:
    t = time.perf_counter()
    pubs = [_connect(port, f"bench-pub-{i}", login=login) for i in range(topics)]
    connect_ms = (time.perf_counter() - t) / topics * 1e3
    subs = [_connect(port, f"bench-sub-{n}", subscribe="skeleton/corrected/+")
            for n in range(subscribers)]
    probe = bb._Probe()
    sel = selectors.DefaultSelector()
    for n, s in enumerate(subs):
        sel.register(s, selectors.EVENT_READ, n)
    pad = b"x" * max(0, payload - 8)
    period = 1.0 / rate
    start = time.monotonic()
    warm_end, end = start + 1.0, start + 1.0 + seconds
    next_tick = start
    cpu0 = received = sent = 0.0
    t0 = start
    while (now := time.monotonic()) < end:
        if now >= next_tick:
            for i, s in enumerate(pubs):
                s.send(bb._packet(0x30, bb._str(f"skeleton/corrected/{i}")
                                  + struct.pack("!q", time.monotonic_ns()) + pad))
            if now >= warm_end:
                sent += topics
            next_tick += period
        if cpu0 == 0.0 and now >= warm_end:
            cpu0, t0 = bb._cpu_seconds(pid), now
            probe.latencies.clear()
        for key, _ in sel.select(max(0.0, next_tick - time.monotonic())):
            data = key.fileobj.recv(1 << 18)  # type: ignore[union-attr]
            if key.data == 0:
                probe.feed(data, time.monotonic_ns())
            elif now >= warm_end:
                received += len(data)
    cpu_s = bb._cpu_seconds(pid) - cpu0
    lat = sorted(probe.latencies) or [math.nan]
    for s in pubs + subs:
        s.close()
    per_copy = len("skeleton/corrected/0") + 2 + payload + 3
    return {"cpu": cpu_s / (time.monotonic() - t0) * 100, "us": cpu_s / max(1.0, sent) * 1e6,
            "p50": lat[len(lat) // 2], "p99": lat[int(len(lat) * 0.99)],
            "delivered": received / max(1.0, sent * (subscribers - 1) * per_copy),
            "connect_ms": connect_ms, "rss": bb._rss_mb(pid)}


def run(variant: str, n: int, args: argparse.Namespace, users_file: str) -> dict[str, float]:
    with socket.socket() as s:
        s.bind((HOST, 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, __file__, "--serve", variant, str(port),
                             users_file if variant == "edge-accounts" else "/nonexistent"],
                            stderr=subprocess.DEVNULL)
    try:
        _wait(port, proc)
        return measure(proc.pid, port, login=DAEMON if variant == "edge-accounts" else None,
                       topics=args.topics, rate=args.rate, payload=args.payload,
                       subscribers=n + 1, seconds=args.seconds)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def micro(n: int = 20_000) -> None:
    """The hooks' own work, per call (µs): a publish check (cached and not) and a subscribe."""
    user = users.User("edge", "daemon", "", "")
    t = time.perf_counter()
    for _ in range(n):
        users.may_publish(user, "skeleton/corrected/k1")
    pub = (time.perf_counter() - t) / n * 1e6
    t = time.perf_counter()
    for _ in range(n):
        users.may_subscribe(None, "skeleton/corrected/+")
    sub = (time.perf_counter() - t) / n * 1e6
    t = time.perf_counter()
    users.verify("x", users.hash_password("y"))
    pbkdf2 = (time.perf_counter() - t) * 1e3
    print(f"edge's checks: may_publish {pub:.1f} µs (once per topic per connection, then a dict "
          f"lookup), may_subscribe {sub:.1f} µs (once per SUBSCRIBE); PBKDF2 verify "
          f"{pbkdf2:.1f} ms (once per CONNECT, off the event loop)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--serve", nargs=3, metavar=("VARIANT", "PORT", "USERS"), help=argparse.SUPPRESS)
    p.add_argument("--subscribers", default="20", help="comma-separated N (default 20)")
    p.add_argument("--topics", type=int, default=6)
    p.add_argument("--rate", type=float, default=60.0, help="Hz per topic")
    p.add_argument("--payload", type=int, default=1500, help="bytes")
    p.add_argument("--seconds", type=float, default=8.0, help="measured window per run")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--repeat", type=int, default=1, help="runs per row, interleaved; median")
    args = p.parse_args()
    if args.serve:
        serve(args.serve[0], int(args.serve[1]), args.serve[2])
        return
    variants = args.variants.split(",")
    print(f"{args.topics} topics × {args.rate:g} Hz × {args.payload} B → N anonymous "
          f"subscribers; {args.seconds:g} s per run, loopback, {os.cpu_count()} cores")
    micro()
    print(f"{'variant':<17}{'N':>4}{'CPU %':>8}{'µs/msg':>8}{'p50 ms':>8}{'p99 ms':>8}"
          f"{'delivered':>10}{'CONNECT ms':>11}{'RSS MB':>8}")
    with tempfile.TemporaryDirectory() as tmp:
        users_file = str(Path(tmp) / "users")
        users.add(users_file, DAEMON[0], "daemon", "", DAEMON[1])
        for n in [int(x) for x in args.subscribers.split(",")]:
            rows: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
            for _ in range(args.repeat):
                for variant in variants:
                    rows[variant].append(run(variant, n, args, users_file))
            for variant, runs in rows.items():
                r = {k: statistics.median(x[k] for x in runs) for k in runs[0]}
                print(f"{variant:<17}{n:>4}{r['cpu']:>8.1f}{r['us']:>8.0f}{r['p50']:>8.2f}"
                      f"{r['p99']:>8.2f}{r['delivered']:>10.1%}{r['connect_ms']:>11.1f}"
                      f"{r['rss']:>8.0f}", flush=True)


if __name__ == "__main__":
    main()
