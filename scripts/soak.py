"""Soak: the whole appliance under load on loopback for a bounded time, and what it delivered.

A broker (``--backend``) and the daemon run as subprocesses, with accounts (a users file: the
daemon's account, one sensor account per sensor) unless ``--open``. ``--sensors`` stand-ins
publish ``--bodies`` bodies each at 30 Hz; ``--clients`` subscribers of ``skeleton/corrected/+``
run in worker processes (up to 10 each) and count every frame by its ``seq``. Reported:

- delivered / expected: frames the clients received against ``pipeline.rate`` × the measured
  window × sensors × clients, and against the frames the daemon sent (its ``seq`` range seen by
  each client, so a frame lost between daemon and client shows, apart from the daemon's pace);
- latency, raw publish → the first corrected frame carrying it (``src=``), one probe client;
- CPU % and RSS MB of the broker (with a Mosquitto child) and of the daemon, every
  ``--sample`` seconds, and RSS growth over the run (MB per 10 minutes, least squares).

    scripts/soak --backend amqtt --sensors 1 --bodies 6 --clients 20 --duration 600

Bounded: ``--duration`` after a ``--warmup``; every wait has a timeout. Numbers, no verdict,
except the exit code: 1 when a process died or nothing was delivered.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as paho
from paho.mqtt.enums import CallbackAPIVersion

from edge import sensor, users
from edge.core import frame

HOST = "127.0.0.1"
HZ = os.sysconf("SC_CLK_TCK")
SEQ = re.compile(rb"seq=(\d+)")
SRC = re.compile(rb"src=(\d+)")
PER_WORKER = 10
DAEMON = ("edge", "soak-daemon-password")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


def pids_of(pid: int) -> list[int]:
    """``pid`` and its children (Mosquitto under edge's broker process)."""
    out = [pid]
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            out += [int(p) for p in (task / "children").read_text().split()]
    return out


def cpu_seconds(pid: int) -> float:
    total = 0.0
    for p in pids_of(pid):
        with contextlib.suppress(OSError):
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / HZ
    return total


def rss_mb(pid: int) -> float:
    total = 0.0
    for p in pids_of(pid):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
    return total


def client(cid: str, login: tuple[str, str] | None = None) -> paho.Client:
    c = paho.Client(CallbackAPIVersion.VERSION2, client_id=cid, protocol=paho.MQTTv311)
    if login:
        c.username_pw_set(*login)
    c.on_socket_open = lambda _c, _u, s: s.setsockopt(socket.IPPROTO_TCP,
                                                      socket.TCP_NODELAY, 1)
    c.reconnect_delay_set(1, 4)
    return c


# ---- the subscriber worker (a process of its own) ------------------------------------------

def worker(port: int, n: int, first: int, start_at: float, end_at: float, out: str) -> None:
    """``n`` subscribers; counts frames by (client, sensor) between the two monotonic times."""
    counts: list[dict[str, list[int]]] = [{} for _ in range(n)]  # sensor → [n, lo, hi]
    malformed = [0]
    lock = threading.Lock()

    def on_message(k: int) -> Any:
        def handle(_c: Any, _u: Any, msg: paho.MQTTMessage) -> None:
            now = time.monotonic()
            if not start_at <= now < end_at or msg.topic.endswith("/raw"):
                return
            try:
                seq = frame.parse(msg.payload).seq if k == 0 else int(
                    SEQ.search(msg.payload).group(1))  # type: ignore[union-attr]
            except Exception:
                with lock:
                    malformed[0] += 1
                return
            c = counts[k].setdefault(msg.topic, [0, seq, seq])
            c[0] += 1
            c[1], c[2] = min(c[1], seq), max(c[2], seq)
        return handle

    clients = []
    for k in range(n):
        c = client(f"soak-sub-{first + k}")
        c.on_message = on_message(k)
        c.on_connect = lambda cl, *_: cl.subscribe("skeleton/corrected/+", 0)
        c.connect(HOST, port, 30)
        c.loop_start()
        clients.append(c)
    time.sleep(max(0.0, end_at - time.monotonic()) + 0.5)
    for c in clients:
        c.loop_stop()
        with contextlib.suppress(Exception):
            c.disconnect()
    Path(out).write_text(json.dumps({"counts": counts, "malformed": malformed[0]}))


# ---- the run -------------------------------------------------------------------------------

class Sensor(threading.Thread):
    """A stand-in at 30 Hz; remembers when each raw seq was published (for latency)."""

    def __init__(self, port: int, name: str, bodies: int, login: tuple[str, str] | None,
                 until: float) -> None:
        super().__init__(daemon=True)
        self.topic = f"skeleton/raw/{name}"
        self.c = client(f"soak-sensor-{name}", login)
        self.c.connect(HOST, port, 30)
        self.c.loop_start()
        self.stand_in = sensor.StandIn(bodies)
        self.sent: dict[int, float] = {}
        self.until = until
        self.stop = threading.Event()

    def run(self) -> None:
        start = time.monotonic()
        k = 0
        while not self.stop.is_set() and time.monotonic() < self.until:
            f = self.stand_in.frame_at(time.monotonic() - start)
            self.sent[f.seq] = time.monotonic()
            self.c.publish(self.topic, frame.serialize(f), qos=0)
            k += 1
            self.stop.wait(max(0.0, start + k / 30.0 - time.monotonic()))


def _wait_port(port: int, proc: subprocess.Popen[bytes], timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"broker exited with {proc.returncode}")
        with contextlib.suppress(OSError), socket.create_connection((HOST, port), 1.0):
            return
        time.sleep(0.1)
    raise SystemExit("broker did not listen")


def soak(args: argparse.Namespace) -> int:
    work = Path(tempfile.mkdtemp(prefix="edge-soak-"))
    port = free_port()
    users_file = work / ("users" if not args.open else "none")
    sensors = [f"s{i + 1}" for i in range(args.sensors)]
    if not args.open:
        users.add(users_file, DAEMON[0], "daemon", "", DAEMON[1])
        for name in sensors:
            users.add(users_file, f"cam-{name}", "sensor", name, f"pw-{name}")
    conf = work / "edge.toml"
    conf.write_text(f'[http]\nenabled = false\n\n[broker]\nusers_file = "{users_file}"\n'
                    f'open = {"true" if args.open else "false"}\n'
                    f'max_connections = {args.clients + 50}\n\n[daemon]\nstatus_interval = 1.0\n'
                    + (f'\n[mqtt]\nusername = "{DAEMON[0]}"\npassword = "{DAEMON[1]}"\n'
                       if not args.open else ""))
    log = open(work / "processes.log", "ab")  # noqa: SIM115 - closed at the end
    edge = [sys.executable, "-m", "edge", "--config", str(conf)]
    b = subprocess.Popen([*edge, "broker", "--backend", args.backend, "--host", HOST, "--port",
                          str(port), "--ws-port", "0"], stdout=log, stderr=subprocess.STDOUT)
    procs: list[subprocess.Popen[bytes]] = [b]
    try:
        _wait_port(port, b)
        d = subprocess.Popen([*edge, "correct", "--host", HOST, "--port", str(port)],
                             stdout=log, stderr=subprocess.STDOUT)
        procs.append(d)
        if args.priority is not None:  # as a unit's Nice= would (root only for < 0)
            for proc in procs:
                for pid in pids_of(proc.pid):
                    os.setpriority(os.PRIO_PROCESS, pid, args.priority)
        t0 = time.monotonic()
        start_at = t0 + args.warmup
        end_at = start_at + args.duration
        workers = []
        for w in range(0, args.clients, PER_WORKER):
            n = min(PER_WORKER, args.clients - w)
            out = work / f"worker-{w}.json"
            workers.append((subprocess.Popen([sys.executable, __file__, "--worker", str(port),
                                              str(n), str(w), repr(start_at), repr(end_at),
                                              str(out)]), out))
        cams = [Sensor(port, name, args.bodies, None if args.open else
                       (f"cam-{name}", f"pw-{name}"), end_at + 1.0) for name in sensors]
        latencies: list[float] = []
        probe = client("soak-probe")

        def on_probe(_c: Any, _u: Any, msg: paho.MQTTMessage) -> None:
            now = time.monotonic()
            if not start_at <= now < end_at or msg.topic.endswith("/raw"):
                return
            m = SRC.search(msg.payload)
            cam = cams[sensors.index(msg.topic.rsplit("/", 1)[1])]
            if m is not None:
                sent = cam.sent.pop(int(m.group(1)), None)
                if sent is not None:
                    latencies.append((now - sent) * 1e3)

        probe.on_message = on_probe
        probe.on_connect = lambda cl, *_: cl.subscribe("skeleton/corrected/+", 0)
        probe.connect(HOST, port, 30)
        probe.loop_start()
        for cam in cams:
            cam.start()
        print(f"soak: {args.backend}{' (open)' if args.open else ' (accounts)'}"
              f"{f', nice {args.priority}' if args.priority is not None else ''}, "
              f"{args.sensors} sensor(s) × {args.bodies} bodies at 30 Hz → {args.clients} "
              f"clients, {args.duration:g} s after {args.warmup:g} s warm-up; "
              f"{os.cpu_count()} cores, loopback", flush=True)
        print(f"{'t s':>6}{'broker CPU %':>14}{'RSS MB':>8}{'daemon CPU %':>14}{'RSS MB':>8}",
              flush=True)
        samples: list[tuple[float, float, float, float, float]] = []
        last = (time.monotonic(), cpu_seconds(b.pid), cpu_seconds(d.pid))
        while (now := time.monotonic()) < end_at:
            time.sleep(min(args.sample, max(0.05, end_at - now)))
            for p in procs:
                if p.poll() is not None:
                    print(f"process {p.args} exited with {p.returncode}", flush=True)
                    return 1
            now = time.monotonic()
            cb, cd = cpu_seconds(b.pid), cpu_seconds(d.pid)
            dt = now - last[0]
            row = (now - t0, (cb - last[1]) / dt * 100, rss_mb(b.pid), (cd - last[2]) / dt * 100,
                   rss_mb(d.pid))
            last = (now, cb, cd)
            if now >= start_at:
                samples.append(row)
            print(f"{row[0]:>6.0f}{row[1]:>14.1f}{row[2]:>8.1f}{row[3]:>14.1f}{row[4]:>8.1f}",
                  flush=True)
        for cam in cams:
            cam.stop.set()
        results = []
        for p, out in workers:
            p.wait(30)
            results.append(json.loads(out.read_text()))
        probe.loop_stop()
        return report(args, results, latencies, samples, sensors)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
        log.close()
        print(f"logs: {work / 'processes.log'}")


def report(args: argparse.Namespace, results: list[dict[str, Any]], latencies: list[float],
           samples: list[tuple[float, float, float, float, float]], sensors: list[str]) -> int:
    received = sent_seen = 0
    for r in results:
        for per_client in r["counts"]:
            for n, lo, hi in per_client.values():
                received += n
                sent_seen += hi - lo + 1
    malformed = sum(r["malformed"] for r in results)
    expected = 60.0 * args.duration * len(sensors) * args.clients
    lat = np.array(latencies) if latencies else np.array([np.nan])
    a = np.array(samples) if samples else np.zeros((1, 5))
    minutes = (a[:, 0] - a[0, 0]) / 60.0

    def growth(col: int) -> float:  # MB per 10 minutes, least squares
        return float(np.polyfit(minutes, a[:, col], 1)[0] * 10) if len(a) > 2 else 0.0

    print(f"delivered {received} of {expected:.0f} expected at 60 Hz: "
          f"{received / expected:.4%}; of the frames the daemon sent: "
          f"{received / max(1, sent_seen):.4%}; malformed {malformed}")
    print(f"latency raw → corrected, ms: p50 {np.percentile(lat, 50):.1f}  p90 "
          f"{np.percentile(lat, 90):.1f}  p99 {np.percentile(lat, 99):.1f}  max {lat.max():.1f}"
          f"  ({len(latencies)} frames)")
    print(f"broker: CPU median {np.median(a[:, 1]):.1f} %, RSS {a[0, 2]:.1f} → {a[-1, 2]:.1f} MB "
          f"(max {a[:, 2].max():.1f}, {growth(2):+.1f} MB/10 min)")
    print(f"daemon: CPU median {np.median(a[:, 3]):.1f} %, RSS {a[0, 4]:.1f} → {a[-1, 4]:.1f} MB "
          f"(max {a[:, 4].max():.1f}, {growth(4):+.1f} MB/10 min)")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "backend": args.backend, "sensors": args.sensors, "bodies": args.bodies,
            "clients": args.clients, "duration": args.duration, "received": received,
            "expected": expected, "sent_seen": sent_seen, "malformed": malformed,
            "latency_ms": {q: float(np.percentile(lat, q)) for q in (50, 90, 99)},
            "samples": samples}, indent=1))
    return 0 if received else 1


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worker", nargs=6, help=argparse.SUPPRESS)
    p.add_argument("--backend", choices=["amqtt", "mosquitto"], default="amqtt")
    p.add_argument("--sensors", type=int, default=1)
    p.add_argument("--bodies", type=int, default=6)
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0, help="measured seconds")
    p.add_argument("--warmup", type=float, default=5.0)
    p.add_argument("--sample", type=float, default=10.0, help="seconds between CPU/RSS rows")
    p.add_argument("--open", action="store_true", help="broker.open = true: no accounts")
    p.add_argument("--json", default=None, help="also write the results to this file")
    p.add_argument("--priority", type=int, default=None,
                   help="nice value for the broker and the daemon (e.g. -5; root for < 0)")
    args = p.parse_args()
    if args.worker:
        port, n, first, start_at, end_at, out = args.worker
        worker(int(port), int(n), int(first), float(start_at), float(end_at), out)
        return
    sys.exit(soak(args))


if __name__ == "__main__":
    main()
