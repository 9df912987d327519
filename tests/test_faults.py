"""Faults the appliance survives, with real processes (issue 7).

A ``Watch`` subscriber records every corrected frame (arrival, seq, bodies); a frame it cannot
parse is counted as malformed, and there must be none. "Only the frames of the outage are lost"
is checked on the frames' ``seq``: every two frames received back to back (less than
``GAP`` s apart) are consecutive, so a missing frame shows as a jump anywhere but across the
outage itself. Writers are killed with SIGKILL mid-write (power loss as far as the file system
is concerned) and the file must hold the old or the new content, never a mix; a full disk is a
64 KiB tmpfs (root) or, failing that, ENOSPC injected into the write.
"""

from __future__ import annotations

import contextlib
import errno
import itertools
import json
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as mqtt
import pytest
from click.testing import CliRunner
from conftest import BACKENDS, HOST, PASSWORD, BrokerProcess
from paho.mqtt.enums import CallbackAPIVersion
from test_daemon import start_daemon

from edge import atomic, config, sensor
from edge.cli import cli
from edge.core import frame, recording
from edge.errors import FrameError, RecordingError

GAP = 0.25  # s: frames closer than this are back to back (60 Hz: 0.017 s)
ROOT = Path(__file__).resolve().parent.parent


# ---- real clients --------------------------------------------------------------------------

def paho_client(port: int, client_id: str = "", user: str | None = None) -> mqtt.Client:
    """A paho client, anonymous or one of the fixture's accounts (conftest.PASSWORD)."""
    c = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id, protocol=mqtt.MQTTv311)
    if user is not None:
        c.username_pw_set(user, PASSWORD)
    c.reconnect_delay_set(1, 2)  # paho reconnects by itself (loop_start); quickly, here
    c.on_socket_open = lambda _c, _u, s: s.setsockopt(socket.IPPROTO_TCP,
                                                      socket.TCP_NODELAY, 1)
    return c


@dataclass
class Seen:
    t: float
    seq: int
    bodies: tuple[str, ...]
    lost: tuple[str, ...]


@dataclass
class Watch:
    """Subscribes (again after every reconnect) and records corrected frames as ``Seen``."""

    port: int
    topics: tuple[str, ...] = ("skeleton/corrected/k1",)
    frames: list[Seen] = field(default_factory=list)
    malformed: list[str] = field(default_factory=list)
    other: queue.Queue[mqtt.MQTTMessage] = field(default_factory=queue.Queue)

    def __post_init__(self) -> None:
        self.lock = threading.Lock()
        self.c = paho_client(self.port)
        self.c.on_connect = lambda c, *_: c.subscribe([(t, 0) for t in self.topics])
        self.c.on_message = self._on_message
        self.c.connect(HOST, self.port, 5)
        self.c.loop_start()

    def _on_message(self, _c: Any, _u: Any, msg: mqtt.MQTTMessage) -> None:
        if not msg.topic.startswith("skeleton/corrected/") or msg.topic.endswith("/raw"):
            self.other.put(msg)
            return
        now = time.monotonic()
        try:
            f = frame.parse(msg.payload)
            for b in f.bodies:
                if b.xyz is not None and not np.isfinite(b.xyz).all():
                    raise FrameError("not finite")
        except FrameError as exc:
            self.malformed.append(f"{exc}: {bytes(msg.payload[:80])!r}")
            return
        with self.lock:
            self.frames.append(Seen(now, f.seq, tuple(b.id for b in f.bodies if not b.lost),
                                    tuple(b.id for b in f.bodies if b.lost)))

    def since(self, t: float) -> list[Seen]:
        with self.lock:
            return [s for s in self.frames if s.t >= t]

    def wait(self, n: int, after: float = 0.0, timeout: float = 20.0,
             what: Callable[[Seen], bool] = lambda s: bool(s.bodies)) -> float:
        """Until ``n`` frames matching ``what`` arrived after ``after``; the first one's time."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = [s for s in self.since(after) if what(s)]
            if len(got) >= n:
                return got[0].t
            time.sleep(0.05)
        raise AssertionError(f"{n} frames after {after:.1f} not seen in {timeout:g} s "
                             f"({len(self.since(after))} arrived)")

    def lost_frames(self, outages: list[tuple[float, float]] = ()) -> list[tuple[int, int]]:
        """(seq, next seq) of back-to-back frames that are not consecutive, outside outages."""
        with self.lock:
            frames = list(self.frames)
        bad = []
        for a, b in itertools.pairwise(frames):
            if (b.t - a.t < GAP and b.seq != a.seq + 1
                    and not any(lo - GAP <= a.t <= hi + GAP for lo, hi in outages)):
                bad.append((a.seq, b.seq))
        return bad

    def other_message(self, topic: str, timeout: float,
                      match: Callable[[bytes], bool] = lambda _p: True) -> bytes:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                msg = self.other.get(timeout=left)
                if msg.topic == topic and match(bytes(msg.payload)):
                    return bytes(msg.payload)
        raise AssertionError(f"nothing on {topic} within {timeout:g} s")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.c.disconnect()
        self.c.loop_stop()


class Sensor:
    """The stand-in at 30 Hz from a thread, on a client that reconnects by itself; ``pause()``
    disconnects it (the camera app is gone), ``resume()`` connects again."""

    def __init__(self, port: int, name: str = "k1", bodies: int = 2) -> None:
        self.topic = f"skeleton/raw/{name}"
        self.c = paho_client(port, f"sensor-{name}-{os.getpid()}", user=name)
        self.c.connect(HOST, port, 5)
        self.c.loop_start()
        self.stop = threading.Event()
        self.paused = threading.Event()
        self.stand_in = sensor.StandIn(bodies)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        sent = 0
        while not self.stop.is_set() and time.monotonic() - start < 60.0:  # bounded
            if not self.paused.is_set():
                tau = time.monotonic() - start
                self.c.publish(self.topic, frame.serialize(self.stand_in.frame_at(tau)))
            sent += 1
            self.stop.wait(max(0.0, start + sent / 30.0 - time.monotonic()))

    def pause(self) -> None:
        self.paused.set()
        self.c.disconnect()
        self.c.loop_stop()

    def resume(self) -> None:
        self.c.reconnect()
        self.c.loop_start()
        self.paused.clear()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        with contextlib.suppress(Exception):
            self.c.disconnect()
        self.c.loop_stop()


@pytest.fixture
def closing() -> Iterator[list[Any]]:
    """Things with a ``close()`` or ``stop()``, ended after the test, last first."""
    things: list[Any] = []
    yield things
    for thing in reversed(things):
        with contextlib.suppress(Exception):
            if callable(thing):
                thing()
            else:
                (thing.close if hasattr(thing, "close") else thing.stop)()


@pytest.fixture
def appliance(broker_factory: Callable[..., BrokerProcess], tmp_path: Path,
              closing: list[Any]) -> BrokerProcess:
    """An amqtt broker of the test's own (no other daemon on it)."""
    return broker_factory("amqtt")


# ---- restarts and reconnects ---------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_broker_restart_loses_only_the_outage(backend: str, tmp_path: Path,
                                              broker_factory: Callable[..., BrokerProcess],
                                              closing: list[Any]) -> None:
    b = broker_factory(backend)
    d = start_daemon(b, tmp_path)
    closing.append(d)
    closing.append(watch := Watch(b.port))
    closing.append(Sensor(b.port))
    watch.wait(30)
    down = time.monotonic()
    assert b.stop() == 0
    time.sleep(0.5)
    b.start()
    up = time.monotonic()
    back = watch.wait(60, after=up)  # resumed by itself: same daemon, same sensor client
    assert d.proc.poll() is None, d.log()
    assert not watch.malformed, watch.malformed[:3]
    assert watch.lost_frames([(down, back)]) == []
    assert all(s.bodies == ("1", "2") for s in watch.since(back + 0.5))


def test_daemon_killed_and_sensor_gone_and_back(appliance: BrokerProcess, tmp_path: Path,
                                                closing: list[Any]) -> None:
    b = appliance
    d = start_daemon(b, tmp_path)  # a second daemon of its own: this one is killed
    closing.append(d)
    closing.append(watch := Watch(b.port, ("skeleton/corrected/k2", "edge/status")))
    closing.append(cam := Sensor(b.port, "k2"))
    watch.wait(30)
    # the sensor goes away: its bodies are sent once as lost, then nothing; then they return
    gone = time.monotonic()
    cam.pause()
    lost_at = watch.wait(1, after=gone, what=lambda s: set(s.lost) == {"1", "2"})
    time.sleep(0.6)
    assert not [s for s in watch.since(lost_at + 0.1) if s.bodies], "bodies after lost"
    cam.resume()
    back = watch.wait(30, after=lost_at + 0.1)
    # the daemon dies (SIGKILL: no goodbye): its will says offline; a new one takes over
    killed = time.monotonic()
    d.proc.kill()
    d.proc.wait()
    watch.other_message("edge/status", 30.0, lambda p: json.loads(p).get("online") is False)
    d2 = start_daemon(b, tmp_path)
    closing.append(d2)
    again = watch.wait(30, after=killed + 0.1)
    assert watch.other_message("edge/status", 15.0,
                               lambda p: json.loads(p).get("online") is True)
    assert not watch.malformed, watch.malformed[:3]
    assert watch.since(again)[0].seq < 10  # a fresh daemon numbers its frames from 1 again
    assert watch.lost_frames([(gone, back), (killed, again)]) == []


def test_sensor_clock_jumps_reordering_and_duplicates(appliance: BrokerProcess, tmp_path: Path,
                                                      closing: list[Any]) -> None:
    b = appliance
    closing.append(start_daemon(b, tmp_path))
    closing.append(watch := Watch(b.port, ("skeleton/corrected/k3", "edge/status")))
    pub = paho_client(b.port, "jumpy-sensor", user="k3")
    pub.connect(HOST, b.port, 5)
    pub.loop_start()
    closing.append(pub.loop_stop)
    stand_in = sensor.StandIn(2)
    sent: list[frame.Frame] = []
    offset = 0.0  # the sensor's clock: steps +100 s at frame 40 and -300 s at frame 80
    start = time.monotonic()
    for i in range(120):
        if i == 40:
            offset += 100.0
        if i == 80:
            offset -= 300.0
        tau = i / 30.0
        f = stand_in.frame_at(tau)
        f = frame.Frame(f.seq, tau + offset, f.bodies)
        pub.publish("skeleton/raw/k3", frame.serialize(f))
        if i % 5 == 4:
            pub.publish("skeleton/raw/k3", frame.serialize(f))  # duplicate
        if i % 7 == 6 and len(sent) > 2:
            pub.publish("skeleton/raw/k3", frame.serialize(sent[-2]))  # out of order
        sent.append(f)
        time.sleep(max(0.0, start + (i + 1) / 30.0 - time.monotonic()))
    watch.wait(1, after=start + 82 / 30.0 + 0.3)  # bodies still coming after both jumps
    assert not watch.malformed, watch.malformed[:3]
    for s in watch.since(start + 1.0):
        assert s.bodies in (("1", "2"), ()) or s.lost, s

    def counted(p: bytes) -> bool:
        dropped = json.loads(p).get("dropped", {})
        return dropped.get("duplicate", 0) >= 20 and dropped.get("stale", 0) >= 10

    watch.other_message("edge/status", 5.0, counted)  # 24 duplicates, 17 out of order
    assert watch.lost_frames() == []


@pytest.mark.parametrize("backend", BACKENDS)
def test_slow_subscriber_never_holds_the_stream(backend: str, tmp_path: Path,
                                                broker_factory: Callable[..., BrokerProcess],
                                                closing: list[Any]) -> None:
    """A subscriber that stops reading: the healthy one misses nothing; amqtt drops it,
    Mosquitto queues at most 100 messages for it; the broker's memory stays bounded."""
    b = broker_factory(backend, stall_seconds=1.0)
    d = start_daemon(b, tmp_path)
    closing.append(d)
    closing.append(watch := Watch(b.port))
    closing.append(Sensor(b.port))
    watch.wait(10)
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect((HOST, b.port))
    closing.append(stalled)
    from conftest import connect_packet, publish_packet, subscribe_packet

    stalled.sendall(connect_packet("stalled", 60) + subscribe_packet("skeleton/corrected/#")
                    + subscribe_packet("skeleton/raw/+", packet_id=2))  # anonymous reads both
    flood = socket.create_connection((HOST, b.port))
    closing.append(flood)
    flood.sendall(connect_packet("flood", 60, ("k2", PASSWORD)))  # a sensor's account
    rss = [_rss_mb(b)]
    for i in range(40):  # 2 MB for the stalled one's buffers, over 1.6 s
        flood.sendall(publish_packet("skeleton/raw/k2", b"z" * 50_000))
        time.sleep(0.04)
        if i % 10 == 0:
            rss.append(_rss_mb(b))
    time.sleep(1.0)
    rss.append(_rss_mb(b))
    assert not watch.malformed
    assert watch.lost_frames() == []
    if backend == "amqtt":
        from conftest import server_side_state

        deadline = time.monotonic() + 10
        while server_side_state(b.port, stalled.getsockname()[1]) == "01":
            assert time.monotonic() < deadline, "the stalled subscriber was kept"
            time.sleep(0.1)
    assert max(rss) - rss[0] < 60, rss  # MB: bounded, not the 3 MB × copies it was sent


def _rss_mb(b: BrokerProcess) -> float:
    """The broker's RSS (with a Mosquitto child's), MB."""
    pids = [b.pid]
    with contextlib.suppress(OSError):
        for task in os.listdir(f"/proc/{b.pid}/task"):
            pids += [int(p) for p in
                     Path(f"/proc/{b.pid}/task/{task}/children").read_text().split()]
    total = 0.0
    for pid in pids:
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
    return total


# ---- power loss while writing --------------------------------------------------------------

WRITER = textwrap.dedent("""
    import sys
    from pathlib import Path
    from edge import atomic, config
    from edge.core import recording
    kind, path = sys.argv[1], Path(sys.argv[2])
    i = 0
    while True:  # until killed
        i += 1
        if kind == "config":
            config.save_overrides(path, {"pipeline.process_noise": str(1 + i % 2),
                                         "daemon.status_interval": str(1 + i % 2)})
        elif kind == "recording":
            with recording.atomic_writer(path) as w:
                w.write_all(recording.Record(n / 30, "skeleton/raw/k1", "x" * 2000 + str(i % 2))
                            for n in range(300))
        else:
            with recording.appender(path) as w:
                for n in range(50):
                    w.write(recording.Record(n / 30, "skeleton/raw/k1", "y" * 3000))
        if i == 1:
            print("wrote", flush=True)
""")


@pytest.mark.parametrize("kind", ["config", "recording", "appender"])
def test_sigkill_mid_write_leaves_old_or_new(kind: str, tmp_path: Path) -> None:
    path = tmp_path / ("edge.toml" if kind == "config" else "rec.jsonl")
    rng = random.Random(7)
    for _ in range(6):
        p = subprocess.Popen([sys.executable, "-c", WRITER, kind, str(path)],
                             stdout=subprocess.PIPE, cwd=ROOT)
        try:
            assert p.stdout is not None and p.stdout.readline() == b"wrote\n"
            time.sleep(rng.uniform(0.0, 0.3))  # somewhere inside a later write
        finally:
            p.send_signal(signal.SIGKILL)
            p.wait()
        if kind == "config":
            cfg = config.load(path)  # parses: the whole old file or the whole new one
            assert cfg.pipeline.process_noise in (1.0, 2.0)
            assert cfg.daemon.status_interval == cfg.pipeline.process_noise
        elif kind == "recording":
            records = list(recording.read(path))
            assert len(records) == 300
            assert len({r.payload[-1] for r in records}) == 1  # one version, never a mix
        else:
            assert all(len(r.payload) == 3000 for r in recording.read(path))  # whole lines
        # a kill between mkstemp and rename leaves a hidden ".name.xxxx" beside the file, as a
        # power cut would: garbage, never read (docs/reliability.md)


def test_atomic_write_failing_keeps_the_old_file(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """ENOSPC injected at fsync (where a full disk shows with delayed allocation)."""
    path = tmp_path / "edge.toml"
    config.save_overrides(path, {"pipeline.process_noise": "3"})
    before = path.read_bytes()

    def full(_fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        config.save_overrides(path, {"pipeline.process_noise": "4"})
    with pytest.raises(OSError, match="No space left"), recording.atomic_writer(
            tmp_path / "rec.jsonl") as w:
        w.write(recording.Record(0.0, "t", "p"))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["edge.toml"]  # no temp file left


# ---- a full disk ---------------------------------------------------------------------------

@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[Path]:
    """A 64 KiB tmpfs, nearly full (root only; skipped where it cannot be mounted)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs",
                                            str(mnt)], capture_output=True,
                                           check=False).returncode != 0:
        pytest.skip("cannot mount a tmpfs here (the ENOSPC injection test covers the writers)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _fill(mnt: Path) -> None:
    with contextlib.suppress(OSError), open(mnt / "filler", "wb") as fh:
        while True:
            fh.write(b"\0" * 1024)
            fh.flush()


def test_full_disk_tune_and_record_say_so_and_keep_the_old_files(
        full_disk: Path, appliance: BrokerProcess, closing: list[Any]) -> None:
    b = appliance
    cfg_path = full_disk / "daemon.toml"
    cfg_path.write_text("[daemon]\nstatus_interval = 0.5\n")
    rec_path = full_disk / "old.jsonl"
    rec_path.write_text(recording.Record(0.0, "skeleton/raw/k4", "old").to_json() + "\n")
    d = start_daemon(b, full_disk)
    closing.append(d)
    closing.append(watch := Watch(b.port, ("skeleton/corrected/k4", "edge/status")))
    closing.append(Sensor(b.port, "k4"))
    watch.wait(10)
    _fill(full_disk)
    config_before, rec_before = cfg_path.read_bytes(), rec_path.read_bytes()
    conn = ["--host", b.host, "--port", str(b.port), "--user", "admin", "--password", PASSWORD]
    r = CliRunner().invoke(cli, ["tune", *conn, "process_noise=2.5"])
    assert r.exit_code != 0 and "No space left on device" in r.output, r.output
    assert cfg_path.read_bytes() == config_before
    r = CliRunner().invoke(cli, ["tune", *conn, "--show"])  # not applied either: all or nothing
    assert "process_noise = 2.5" not in r.output, r.output
    r = CliRunner().invoke(cli, ["record", *conn, str(rec_path), "--topic",
                                 "skeleton/raw/k4", "--duration", "3"])
    assert r.exit_code != 0 and "No space left on device" in r.output, r.output
    assert rec_path.read_bytes().startswith(rec_before)
    assert list(recording.read(rec_path))  # whole lines only, the old one first
    watch.wait(30, after=time.monotonic())  # the stream never stopped
    assert d.proc.poll() is None


def test_full_disk_recording_error_names_the_file(full_disk: Path) -> None:
    _fill(full_disk)
    path = full_disk / "new.jsonl"
    def record_until_full() -> None:
        with recording.appender(path) as w:
            for n in range(100):
                w.write(recording.Record(n, "t", "p" * 1000))

    with pytest.raises(RecordingError, match=r"new\.jsonl: No space left"):
        record_until_full()
    assert list(recording.read(path)) == []
    with pytest.raises(OSError, match="No space left"):
        atomic.write_text(full_disk / "x.toml", "x" * 10_000)
    assert not (full_disk / "x.toml").exists()
