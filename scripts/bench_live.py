"""End-to-end: raw publish → first corrected frame reflecting it, on real brokers (loopback).

For each backend and load (sensors × bodies × clients): a broker and the daemon as subprocesses,
the sensor stand-in publishing raw frames at 30 Hz, N corrected subscribers and one raw
subscriber (the pass-through baseline: what a client would see without edge). Prints latency
p50/p99, output-interval steadiness, frames lost, and CPU and RSS of the broker and the daemon,
side by side in one run. Bounded: every scenario runs ``--duration`` seconds.
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as paho

from edge import config, mqtt, supervise
from edge.core import frame
from edge.sensors import standin as sensor

HZ = os.sysconf("SC_CLK_TCK")
SEQ = re.compile(rb"seq=(\d+)")
SRC = re.compile(rb"src=(\d+)")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / HZ  # utime + stime


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


@dataclass
class Client:
    """A subscriber that stamps what it receives."""

    port: int
    topic: str
    keep: bool
    arrivals: list[tuple[float, bytes]] = field(default_factory=list)
    count: int = 0

    def __post_init__(self) -> None:
        self.c = mqtt.client(config.Mqtt(host="127.0.0.1", port=self.port), "bench")
        self.c.on_message = self.on_message
        self.ready = threading.Event()
        self.c.on_subscribe = lambda *_: self.ready.set()
        self.c.connect("127.0.0.1", self.port)
        self.c.subscribe(self.topic)
        self.c.loop_start()

    def on_message(self, _c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        self.count += 1
        if self.keep:
            self.arrivals.append((time.monotonic(), bytes(msg.payload[:80])))

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


def scenario(backend: str, bodies: int, clients: int, duration: float) -> dict[str, float]:
    port = free_port()
    work = Path(tempfile.mkdtemp(prefix="edge-bench-"))
    cfgfile = work / "edge.toml"
    # the cost of the stream, not of accounts (scripts/bench-auth measures those): open
    cfgfile.write_text("[http]\nenabled = false\n[broker]\nopen = true\n")
    log = open(work / "log", "wb")  # noqa: SIM115 - closed below
    base = [sys.executable, "-m", "edge", "--config", str(cfgfile)]
    broker = subprocess.Popen([*base, "broker", "--backend", backend, "--host", "127.0.0.1",
                               "--port", str(port), "--ws-port", "0"], stdout=log, stderr=log)
    procs = [broker]
    try:
        if not supervise.wait_port("127.0.0.1", port, 15):
            raise RuntimeError(f"{backend} did not start: {(work / 'log').read_text()}")
        daemon = subprocess.Popen([*base, "correct", "--host", "127.0.0.1", "--port", str(port)],
                                  stdout=log, stderr=log)
        procs.append(daemon)
        broker_pid = broker.pid
        if backend == "mosquitto":  # edge broker runs mosquitto as its child
            time.sleep(0.5)
            kids = Path(f"/proc/{broker.pid}/task/{broker.pid}/children").read_text().split()
            broker_pid = int(kids[0]) if kids else broker.pid
        subs = [Client(port, "skeleton/corrected/bench", keep=(i == 0)) for i in range(clients)]
        raw = Client(port, "skeleton/raw/bench", keep=True)
        for s in [*subs, raw]:
            s.ready.wait(5)
        pub = mqtt.client(config.Mqtt(host="127.0.0.1", port=port), "bench-pub")
        pub.connect("127.0.0.1", port)
        pub.loop_start()
        sent: dict[int, float] = {}
        stand_in = sensor.StandIn(bodies)
        time.sleep(1.0)
        start = time.monotonic()
        warm = start + 2.0
        t_cpu: dict[int, float] = {}
        k = 0
        rss: dict[int, float] = {broker_pid: 0.0, daemon.pid: 0.0}
        while (now := time.monotonic()) < start + duration:
            if not t_cpu and now >= warm:
                t_cpu = {p: cpu_seconds(p) for p in rss}
                t_cpu0 = now
                n0 = [s.count for s in subs]
            fr = stand_in.frame_at(now - start)
            sent[fr.seq] = time.monotonic()
            pub.publish("skeleton/raw/bench", frame.serialize(fr))
            k += 1
            if k % 30 == 0:
                for p, top in rss.items():
                    rss[p] = max(top, rss_mb(p))
            time.sleep(max(0.0, start + k / 30.0 - time.monotonic()))
        t_end = time.monotonic()
        cpu = {p: (cpu_seconds(p) - t_cpu[p]) / (t_end - t_cpu0) * 100 for p in rss}
        n1 = [s.count for s in subs]
        time.sleep(0.3)
        pub.loop_stop()
        for s in [*subs, raw]:
            s.close()
        # latency: each raw seq → the first corrected arrival whose src includes it
        first: dict[int, float] = {}
        got = subs[0].arrivals
        seqs = []
        for t, head in got:
            m = SRC.search(head)
            ms = SEQ.search(head)
            if m and ms:
                first.setdefault(int(m.group(1)), t)
                seqs.append(int(ms.group(1)))
        src_sorted = sorted(first)
        lat = []
        for s, t_sent in sent.items():
            if t_sent < warm:
                continue
            i = np.searchsorted(src_sorted, s)
            if i < len(src_sorted):
                lat.append(first[src_sorted[i]] - t_sent)
        raw_lat = [t - sent[int(m.group(1))] for t, h in raw.arrivals
                   if (m := SEQ.search(h)) and int(m.group(1)) in sent
                   and sent[int(m.group(1))] >= warm]
        times = np.array([t for t, _ in got if t >= warm])
        gaps = np.diff(times) if len(times) > 1 else np.array([0.0])
        seq_arr = np.array(seqs)
        lost = int((np.diff(seq_arr) - 1).clip(0).sum()) if len(seq_arr) > 1 else 0
        expected = (t_end - t_cpu0) * 60.0
        delivered = float(np.mean([b - a for a, b in zip(n0, n1, strict=True)]) / expected)
        return {
            "lat_p50": float(np.percentile(lat, 50)) * 1e3,
            "lat_p99": float(np.percentile(lat, 99)) * 1e3,
            "raw_p50": float(np.percentile(raw_lat, 50)) * 1e3,
            "raw_p99": float(np.percentile(raw_lat, 99)) * 1e3,
            "gap_p99": float(np.percentile(gaps, 99)) * 1e3, "gap_max": float(gaps.max()) * 1e3,
            "gaps_25": int((gaps > 0.025).sum()), "lost": lost, "delivered": delivered,
            "cpu_broker": cpu[broker_pid], "cpu_daemon": cpu[daemon.pid],
            "rss_broker": rss[broker_pid], "rss_daemon": rss[daemon.pid],
        }
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=12.0, help="seconds per scenario")
    ap.add_argument("--backend", action="append", choices=["amqtt", "mosquitto"])
    args = ap.parse_args()
    backends = args.backend or ["amqtt", "mosquitto"]
    loads = [(1, 1), (6, 20)]
    head = (f"{'backend':<10}{'bodies':>6}{'clients':>8} | {'e2e p50':>8}{'p99':>7} | "
            f"{'raw p50':>8}{'p99':>7} | {'gap p99':>8}{'max':>7}{'>25ms':>6}{'lost':>5}"
            f"{'deliv':>7} | {'CPU brk':>8}{'dmn':>6}{'sum':>6} | {'RSS brk':>8}{'dmn':>6}")
    print(head)
    print("-" * len(head))
    for backend in backends:
        for bodies, clients in loads:
            r = scenario(backend, bodies, clients, args.duration)
            print(f"{backend:<10}{bodies:>6}{clients:>8} | {r['lat_p50']:>8.1f}{r['lat_p99']:>7.1f}"
                  f" | {r['raw_p50']:>8.1f}{r['raw_p99']:>7.1f} | {r['gap_p99']:>8.1f}"
                  f"{r['gap_max']:>7.1f}{r['gaps_25']:>6}{r['lost']:>5}{r['delivered']:>7.1%} | "
                  f"{r['cpu_broker']:>7.1f}%{r['cpu_daemon']:>5.1f}%"
                  f"{r['cpu_broker'] + r['cpu_daemon']:>5.1f}% | {r['rss_broker']:>6.0f}MB"
                  f"{r['rss_daemon']:>4.0f}MB", flush=True)
    print("\nlatency in ms from the raw publish to the first corrected frame whose src includes "
          "it, at one\nclient; raw = the same frame on the raw topic (pass-through baseline); "
          "CPU in % of one core.")


if __name__ == "__main__":
    main()
