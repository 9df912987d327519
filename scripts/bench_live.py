"""The live path end to end: ``edge run`` as a whole process tree, on real brokers (loopback).

For each backend and load (sensors × 6 bodies at 30 Hz, N subscribers): ``edge run`` (its
supervisor, broker and daemon, and Mosquitto when that is the backend) with accounts on —
each sensor publishes with its own account, the subscribers are anonymous — measured after a
warm-up for ``--duration`` s:

- CPU of the whole process tree in % of one core (from /proc/<pid>/stat utime + stime over
  the run, each process's share too) and its RSS (the sum over the tree, the highest sample);
- latency from a raw publish to the first corrected frame whose ``src`` includes it, p50/p99,
  and the output's steadiness (interval p99, max, intervals over 25 ms) at one subscriber;
- corrected frames lost (``seq`` gaps) and delivered (the share of 60 Hz × sensors × subscribers).

One subscriber is a paho client that stamps what it receives; the others are raw sockets read by
one thread (they count packets and drop them), so 100 subscribers cost the benchmark little.

``--base REF`` also runs the headline load with the code at REF (its tree from ``git archive``,
accounts made the way that code needs), side by side in the same run. From the sweeps it
prints the marginal cost per raw body-frame and per delivered subscriber-message.
Bounded: every scenario runs ``--duration`` seconds after a bounded start.
"""

from __future__ import annotations

import argparse
import os
import re
import selectors
import shutil
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as paho

from edge import config, mqtt, supervise, wire
from edge.core import frame
from edge.sensors import standin as sensor

ROOT = Path(__file__).resolve().parents[1]
HZ = os.sysconf("SC_CLK_TCK")
SEQ = re.compile(rb"seq=(\d+)")
SRC = re.compile(rb"src=(\d+)")
PASSWORD = "bench-password-1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / HZ  # utime + stime


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def tree(pid: int) -> list[int]:
    """``pid`` and all its descendants."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def role(pid: int) -> str:
    """What a process of the tree is: supervisor, broker, mosquitto or daemon."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    if any(a.endswith(b"mosquitto") for a in argv[:1]):
        return "mosquitto"
    if b"edge.supervise" in argv:  # edge run --separate, after it replaced itself
        return "run"
    for name, word in (("broker", b"broker"), ("daemon", b"correct"), ("run", b"run")):
        if word in argv:
            return name
    return argv[0].rsplit(b"/", 1)[-1].decode(errors="replace")


class Counter:
    """Raw-socket subscribers, all read by one thread: they count PUBLISH packets."""

    def __init__(self, port: int, n: int, topic: str) -> None:
        self.sel = selectors.DefaultSelector()
        self.counts = [0] * n
        self.socks = []
        for i in range(n):
            s = socket.create_connection(("127.0.0.1", port), timeout=10)
            s.sendall(wire.connect(f"bench-sub-{os.getpid()}-{i}".encode(), keepalive=60))
            s.sendall(wire.subscribe(topic))
            s.setblocking(False)
            self.socks.append(s)
            self.sel.register(s, selectors.EVENT_READ, (i, bytearray()))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.loop, daemon=True, name="counter")
        self.thread.start()

    def loop(self) -> None:
        while not self.stop.is_set():
            for key, _ in self.sel.select(0.1):
                i, buf = key.data
                try:
                    data = key.fileobj.recv(1 << 16)  # type: ignore[union-attr]
                except BlockingIOError:
                    continue
                except OSError:
                    data = b""
                if not data:
                    self.sel.unregister(key.fileobj)
                    continue
                buf += data
                pos = 0
                while len(buf) - pos >= 2:  # walk whole packets: first byte, length, body
                    length, scale, k = 0, 1, pos + 1
                    while k < len(buf):
                        length += (buf[k] & 0x7F) * scale
                        scale *= 128
                        k += 1
                        if not buf[k - 1] & 0x80:
                            break
                    else:
                        break
                    if len(buf) < k + length:
                        break
                    if buf[pos] >> 4 == 3:
                        self.counts[i] += 1
                    pos = k + length
                del buf[:pos]

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for s in self.socks:
            s.close()


@dataclass
class Stamper:
    """A paho subscriber that stamps the corrected frames of one sensor."""

    port: int
    topic: str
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
        self.arrivals.append((time.monotonic(), bytes(msg.payload[:80])))

    def close(self) -> None:
        self.c.loop_stop()
        self.c.disconnect()


@dataclass(frozen=True)
class Code:
    """The code an ``edge run`` comes from: this checkout, or a git ref's tree."""

    label: str
    path: Path  # what goes on PYTHONPATH
    accounts_by_default: bool  # does ``edge run`` make the daemon's account itself?
    separate: bool = False  # ``edge run --separate`` (the code at 2464c1e always is)


def checkout(ref: str, into: Path) -> Code:
    """The tree of ``ref`` from ``git archive`` (only ``edge/``)."""
    tar = subprocess.run(["git", "archive", ref, "edge"], cwd=ROOT, capture_output=True,
                         check=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(into, filter="data")
    has = (into / "edge" / "accounts.py").exists()
    return Code(ref, into, has)


def prepare(code: Code, work: Path, sensors: int) -> tuple[Path, dict[str, str]]:
    """The config file, the users file (sensor accounts; a daemon account for older code)
    and the environment for ``edge run`` of ``code`` in ``work``."""
    work.mkdir(parents=True, exist_ok=True)
    cfgfile = work / "edge.toml"
    text = f'[broker]\nusers_file = "{work / "users"}"\n[http]\nenabled = false\n'
    if not code.accounts_by_default:
        text += "[daemon]\nmirror_raw = false\n"
    cfgfile.write_text(text)
    env = {**os.environ, "PYTHONPATH": str(code.path), "STATE_DIRECTORY": str(work / "state"),
           "EDGE_CONFIG": str(cfgfile)}
    env.pop("NOTIFY_SOCKET", None)
    accounts = [(f"bench{i}", "sensor", f"s{i}") for i in range(sensors)]
    if not code.accounts_by_default:
        accounts.append(("benchd", "daemon", ""))
        env.update(EDGE_USER="benchd", EDGE_PASSWORD=PASSWORD)
    for name, kind, sensor_name in accounts:
        argv = [sys.executable, "-m", "edge", "--config", str(cfgfile), "users", "add", name,
                "--role", kind, "--password", PASSWORD]
        if sensor_name:
            argv += ["--sensor", sensor_name]
        subprocess.run(argv, env=env, check=True, capture_output=True, cwd=work)
    return cfgfile, env


def scenario(code: Code, backend: str, sensors: int, bodies: int, clients: int,
             duration: float, separate: bool = False) -> dict[str, Any]:
    port = free_port()
    work = Path(tempfile.mkdtemp(prefix="edge-bench-live-"))
    cfgfile, env = prepare(code, work, sensors)
    log = open(work / "log", "wb")  # noqa: SIM115 - closed below
    run = subprocess.Popen([sys.executable, "-m", "edge", "--config", str(cfgfile), "run",
                            "--backend", backend, "--host", "127.0.0.1", "--port", str(port),
                            "--ws-port", "0", *(["--separate"] if separate else [])],
                           stdout=log, stderr=log, env=env, cwd=work)
    things: list[Any] = []
    try:
        if not supervise.wait_port("127.0.0.1", port, 30):
            raise RuntimeError(f"{backend} did not start: {(work / 'log').read_text()}")
        stamp = Stamper(port, "skeleton/corrected/s0")
        things.append(stamp)
        if clients > 1:
            things.append(counter := Counter(port, clients - 1, "skeleton/corrected/+"))
        pubs = []
        for i in range(sensors):
            c = mqtt.client(config.Mqtt(host="127.0.0.1", port=port, username=f"bench{i}",
                                        password=PASSWORD), f"bench-pub{i}")
            c.connect("127.0.0.1", port)
            c.loop_start()
            pubs.append(c)
        stamp.ready.wait(10)
        stand_in = sensor.StandIn(bodies)
        sent: dict[int, float] = {}
        start = time.monotonic()
        deadline = start + 15.0
        k = 0

        def publish(now: float) -> None:
            fr = stand_in.frame_at(now - start)
            payload = frame.serialize(fr)
            sent[fr.seq] = time.monotonic()
            for i, c in enumerate(pubs):
                c.publish(f"skeleton/raw/s{i}", payload, qos=0)

        while stamp.count < 30 and time.monotonic() < deadline:  # the daemon is up
            publish(time.monotonic())
            k += 1
            time.sleep(max(0.0, start + k / 30.0 - time.monotonic()))
        if stamp.count < 30:
            raise RuntimeError(f"no corrected frames: {(work / 'log').read_text()[-2000:]}")
        warm = time.monotonic() + 2.0
        pids: list[int] = []
        t_cpu: dict[int, float] = {}
        rss_top = 0.0
        rss_parts: dict[int, float] = {}
        n0: list[int] = []
        t0 = warm
        end = warm + duration
        while (now := time.monotonic()) < end:
            if not t_cpu and now >= warm:
                pids = tree(run.pid)
                t_cpu = {p: cpu_seconds(p) for p in pids}
                t0 = now
                n0 = [stamp.count, *(counter.counts if clients > 1 else [])]
            publish(now)
            k += 1
            if t_cpu and k % 15 == 0:
                sample = {p: rss_mb(p) for p in pids}
                if sum(sample.values()) > rss_top:
                    rss_top, rss_parts = sum(sample.values()), sample
            time.sleep(max(0.0, start + k / 30.0 - time.monotonic()))
        t_end = time.monotonic()
        cpu = {p: (cpu_seconds(p) - t_cpu[p]) / (t_end - t0) * 100 for p in pids}
        n1 = [stamp.count, *(counter.counts if clients > 1 else [])]
        time.sleep(0.3)
        by_role: dict[str, float] = {}
        rss_role: dict[str, float] = {}
        for p, c in cpu.items():
            by_role[role(p)] = by_role.get(role(p), 0.0) + c
            rss_role[role(p)] = rss_role.get(role(p), 0.0) + rss_parts.get(p, 0.0)
        # latency: each raw seq → the first corrected arrival whose src includes it
        first: dict[int, float] = {}
        seqs = []
        got = [(t, h) for t, h in stamp.arrivals if t >= warm]
        for t, head in got:
            m, ms = SRC.search(head), SEQ.search(head)
            if m and ms:
                first.setdefault(int(m.group(1)), t)
                seqs.append(int(ms.group(1)))
        src_sorted = sorted(first)
        lat = []
        for s, t_sent in sent.items():
            if t0 <= t_sent <= t_end - 0.1:
                i = int(np.searchsorted(src_sorted, s))
                if i < len(src_sorted):
                    lat.append(first[src_sorted[i]] - t_sent)
        times = np.array([t for t, _ in got if t <= t_end])
        gaps = np.diff(times) if len(times) > 1 else np.array([0.0])
        seq_arr = np.array(seqs)
        lost = int((np.diff(seq_arr) - 1).clip(0).sum()) if len(seq_arr) > 1 else 0
        span = t_end - t0
        got_msgs = (n1[0] - n0[0]) + sum(b - a for a, b in zip(n0[1:], n1[1:], strict=True))
        expected = span * 60.0 * (1 + (clients - 1) * sensors)
        return {
            "lat_p50": float(np.percentile(lat, 50)) * 1e3,
            "lat_p99": float(np.percentile(lat, 99)) * 1e3,
            "gap_p99": float(np.percentile(gaps, 99)) * 1e3, "gap_max": float(gaps.max()) * 1e3,
            "gaps_25": int((gaps > 0.025).sum()), "lost": lost,
            "delivered": got_msgs / expected, "deliveries_per_s": got_msgs / span,
            "cpu": sum(cpu.values()), "by_role": by_role, "rss": rss_top,
            "rss_role": rss_role,
            "body_frames_per_s": 30.0 * sensors * bodies,
        }
    finally:
        for t in things:
            t.close()
        run.terminate()
        try:
            run.wait(15)
        except subprocess.TimeoutExpired:
            run.kill()
        log.close()
        shutil.rmtree(work, ignore_errors=True)


HEAD = (f"{'code':<8}{'backend':<10}{'sens':>4}{'subs':>5} | {'e2e p50':>7}{'p99':>6} | "
        f"{'gap p99':>7}{'max':>6}{'>25':>4}{'lost':>5}{'deliv':>7} | {'CPU tree':>8} "
        f"{'(run + broker + daemon [+ mosquitto])':<30} | {'RSS tree':>8} (the same)")


def row(label: str, backend: str, sensors: int, clients: int, r: dict[str, Any]) -> str:
    parts = " + ".join(f"{r['by_role'].get(k, 0.0):.1f}" for k in ("run", "broker", "daemon",
                                                                    "mosquitto")
                       if k in r["by_role"])
    mem = " + ".join(f"{r['rss_role'].get(k, 0.0):.0f}" for k in ("run", "broker", "daemon",
                                                                   "mosquitto")
                     if k in r["rss_role"])
    return (f"{label:<8}{backend:<10}{sensors:>4}{clients:>5} | {r['lat_p50']:>7.1f}"
            f"{r['lat_p99']:>6.1f} | {r['gap_p99']:>7.1f}{r['gap_max']:>6.1f}{r['gaps_25']:>4}"
            f"{r['lost']:>5}{r['delivered']:>7.1%} | {r['cpu']:>7.1f}% {parts:<30} | "
            f"{r['rss']:>6.0f}MB {mem}")


def slope(xs: list[float], ys: list[float]) -> float:
    return float(np.polyfit(xs, ys, 1)[0]) if len(xs) > 1 else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=10.0, help="seconds per scenario")
    ap.add_argument("--backend", action="append", choices=["amqtt", "mosquitto"])
    ap.add_argument("--base", default="2464c1e",
                    help="also run the headline load with the code at this git ref ('' to skip)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of the headline load")
    ap.add_argument("--quick", action="store_true", help="only the headline load")
    args = ap.parse_args()
    backends = args.backend or ["amqtt", "mosquitto"]
    now = Code("now", ROOT, True)
    now_separate = Code("now-sep", ROOT, True, separate=True)
    tmp = Path(tempfile.mkdtemp(prefix="edge-bench-code-"))
    base = checkout(args.base, tmp) if args.base else None
    headline = (1, 20)
    loads = [headline] if args.quick else [(1, 1), headline, (1, 100), (2, 20), (4, 20)]
    print(HEAD)
    print("-" * len(HEAD))
    results: dict[tuple[str, int, int], list[dict[str, Any]]] = {}
    try:
        for backend in backends:
            for sensors, clients in loads:
                runs = args.repeat if (sensors, clients) == headline else 1
                for _ in range(runs):
                    if (sensors, clients) == headline:
                        for other in ([base] if base is not None else []) + [now_separate]:
                            r = scenario(other, backend, sensors, 6, clients, args.duration,
                                         other.separate)
                            print(row(other.label, backend, sensors, clients, r), flush=True)
                    r = scenario(now, backend, sensors, 6, clients, args.duration)
                    results.setdefault((backend, sensors, clients), []).append(r)
                    print(row(now.label, backend, sensors, clients, r), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print("\nlatency in ms from the raw publish to the first corrected frame whose src includes "
          "it, at one\nsubscriber; CPU in % of one core over the whole `edge run` tree (each "
          "process's share in\nbrackets); RSS summed over the tree. 6 bodies per sensor, 30 Hz "
          "in, 60 Hz out per sensor.")
    if args.quick:
        return
    print("\nmarginal cost (least-squares slope over the sweep), µs of CPU:")
    for backend in backends:
        sens = [results[(backend, s, 20)][0] for s in (1, 2, 4)]
        subs = [results[(backend, 1, c)][0] for c in (1, 20, 100)]
        per_bf = slope([r["body_frames_per_s"] for r in sens], [r["cpu"] * 1e4 for r in sens])
        per_msg = slope([r["deliveries_per_s"] for r in subs], [r["cpu"] * 1e4 for r in subs])
        print(f"  {backend:<10} per raw body-frame (with its 2 corrected frames' share to 20 "
              f"subscribers) {per_bf:6.0f};  per subscriber-message {per_msg:5.1f}")


if __name__ == "__main__":
    main()
