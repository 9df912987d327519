"""``edge sensor kinect`` and the publishers' MQTT side.

The Kinect reader against ``kinect.Replay``, a stand-in for pykinect2's ``PyKinectRuntime`` that
replays the recorded Kinect v2 frames of tests/data (the SDK itself needs Windows and a sensor);
and the Kinect publisher through real brokers with a sensor account: the SKEL/1 contract, a
broker restart, and a paused broker (no burst of stale frames afterwards).
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import BrokerProcess

from edge import config, importers, mqtt, users
from edge.cli import cli
from edge.core import frame
from edge.sensors import kinect, publish

DATA = Path(__file__).parent / "data"
CSV = DATA / "Ges01_wavehand.csv"
PASSWORD = "pw-sensor-k1"


# ---- the Kinect reader against its stand-in ---------------------------------------------------

def test_replay_looks_like_pykinect2_and_converts_to_skel1() -> None:
    rt = kinect.Replay([str(CSV)], speed=20.0)
    try:
        deadline = time.monotonic() + 5
        while not rt.has_new_body_frame() and time.monotonic() < deadline:
            time.sleep(0.01)
        data = rt.get_last_body_frame()
        assert data is not None and len(data.bodies) == kinect.MAX_BODIES
        assert sum(b.is_tracked for b in data.bodies) == 1
        t, bodies, extra = kinect.convert(data)
    finally:
        rt.close()
    first = next(importers.laban(CSV, delay=0.0))
    rec = frame.parse(first.payload).bodies[0]
    ticks0 = int(CSV.read_text().split(",", 1)[0])
    assert t is not None and t >= ticks0 * 1e-7  # the sensor clock: RelativeTime in s
    assert len(bodies) == 1 and bodies[0].id == "72057594037931101"
    assert bodies[0].xyz is not None and bodies[0].state is not None
    assert bodies[0].xyz.shape == (25, 3) and set(bodies[0].state.tolist()) <= {0, 1, 2}
    assert np.abs(bodies[0].xyz).max() < 5 and rec.xyz is not None
    assert extra["floor"] == "0.0000,0.9952,0.0980,1.1301"
    # the header key survives the wire
    f = frame.parse(frame.serialize(frame.Frame(1, t, bodies, extra)))
    assert f.extra["floor"] == extra["floor"] and f.bodies[0].id == bodies[0].id


def test_convert_reads_two_bodies_and_drops_non_finite_joints() -> None:
    rt = kinect.Replay([str(CSV), str(DATA / "Ges01_wavehand.csv")], speed=20.0)
    try:
        deadline = time.monotonic() + 5
        while rt.get_last_body_frame() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        data = rt.get_last_body_frame()
    finally:
        rt.close()
    assert data is not None
    data.bodies[1].joints[3].Position.x = float("nan")
    _, bodies, _ = kinect.convert(data)
    assert [b.id for b in bodies] == ["72057594037931101", "72057594037931102"]
    assert bodies[1].state is not None and bodies[1].xyz is not None
    assert bodies[1].state[3] == frame.N and bodies[1].xyz[3].tolist() == [0.0, 0.0, 0.0]


# Lines of pykinect2 0.1.0 (MIT, Microsoft) that fail on today's Python, NumPy and comtypes,
# as they stand in its PyKinectV2.py and PyKinectRuntime.py
V2_010 = """assert sizeof(tagSTATSTG) == 72, sizeof(tagSTATSTG)
from comtypes import _check_version; _check_version('')
"""
RUNTIME_010 = """import ctypes, time, numpy
class PyKinectRuntime(object):
    def __init__(self, frame_source_types):
        self._PyObject_AsWriteBuffer = ctypes.pythonapi.PyObject_AsWriteBuffer
        start_clock = time.clock()
    def get_last_body_frame(self):
        if self._body_frame_bodies is not None:
                _last_body_frame_access = time.clock()
                return self._body_frame_bodies.copy()
class KinectBodyFrameData(object):
    def __init__(self, bodyFrame, body_frame_data, max_body_count):
        if bodyFrame is not None:
            self.floor_clip_plane = bodyFrame.FloorClipPlane

            self.bodies = numpy.ndarray((max_body_count), dtype=numpy.object)
    def copy(self):
        res = KinectBodyFrameData(None, None, 0)
        res.floor_clip_plane = self.floor_clip_plane
        res.bodies = numpy.copy(self.bodies)
        return res
"""


def test_pykinect2_010_is_patched_for_current_python() -> None:
    v2, applied = kinect.patch_source("pykinect2.PyKinectV2", V2_010)
    assert len(applied) == 2 and "in (72, 80)" in v2 and "_check_version" not in v2
    rt, applied = kinect.patch_source("pykinect2.PyKinectRuntime", RUNTIME_010)
    assert len(applied) == len(kinect.PATCHES["pykinect2.PyKinectRuntime"])
    compile(rt, "PyKinectRuntime.py", "exec")
    for gone in ("time.clock()", "numpy.object", "pythonapi.PyObject_AsWriteBuffer"):
        assert gone not in rt
    assert "self._last_body_frame_access = time.perf_counter()" in rt
    assert "self.relative_time = bodyFrame.RelativeTime" in rt
    assert "res.relative_time = getattr(self, 'relative_time', None)" in rt
    # the module runs: a runtime object without the SDK behind it
    ns: dict[str, object] = {}
    exec(compile(rt, "PyKinectRuntime.py", "exec"), ns)
    data = ns["KinectBodyFrameData"](type("F", (), {"FloorClipPlane": 1, "RelativeTime": 7})(),
                                     None, 0)
    assert data.relative_time == 7 and data.copy().relative_time == 7
    # code that already has a fix is left alone: patching twice changes nothing more
    again, applied = kinect.patch_source("pykinect2.PyKinectRuntime",
                                         rt.split("\n", 3)[3])
    assert again.count("relative_time =") == 2 and len(applied) == 0


def test_kinect_without_windows_says_so() -> None:
    if sys.platform == "win32":
        pytest.skip("this machine may have the SDK")
    result = CliRunner().invoke(cli, ["sensor", "kinect", "--host", "127.0.0.1", "--port", "1"])
    assert result.exit_code != 0
    assert "Windows" in result.output and "--replay" in result.output


# ---- through real brokers, with a sensor account ----------------------------------------------

@dataclass
class Secured:
    broker: BrokerProcess
    users_file: Path

    def mqtt(self, user: str = "cam", password: str = PASSWORD) -> config.Mqtt:
        return config.Mqtt(host=self.broker.host, port=self.broker.port, username=user,
                           password=password)


def secured_broker(make: Callable[..., BrokerProcess], backend: str, work: Path,
                   sensor: str = "k1", user: str = "cam", password: str = PASSWORD,
                   **settings: object) -> Secured:
    """A broker with a users file: sensor account ``user`` for ``sensor``, the daemon ``edge``."""
    path = work / "users"
    users.add(path, user, "sensor", sensor, password)
    users.add(path, "edge", "daemon", "", "pw-daemon")
    return Secured(make(backend, users_file=str(path), **settings), path)


@pytest.fixture(params=["amqtt", pytest.param("mosquitto", marks=pytest.mark.mosquitto)])
def secure(request: pytest.FixtureRequest, broker_factory: Callable[..., BrokerProcess],
           tmp_path: Path) -> Secured:
    return secured_broker(broker_factory, request.param, tmp_path)


class Spy:
    """A subscriber logged in as the daemon's account (it may read raw frames)."""

    def __init__(self, b: BrokerProcess, keepalive: int = 15) -> None:
        self.messages: queue.Queue[Any] = queue.Queue()
        self.client = mqtt.client(config.Mqtt(host=b.host, port=b.port, username="edge",
                                              password="pw-daemon"), "spy")
        ready = threading.Event()
        self.client.on_connect = lambda *_a: ready.set()
        self.client.on_subscribe = lambda *_a: ready.set()
        self.client.on_message = lambda _c, _u, m: self.messages.put(m)
        self.client.connect(b.host, b.port, keepalive)
        self.client.loop_start()
        assert ready.wait(10), "spy not connected"
        ready.clear()
        self.client.subscribe("skeleton/raw/+")
        assert ready.wait(10), "no SUBACK"

    def expect(self, timeout: float) -> Any:
        return self.messages.get(timeout=timeout)

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


@pytest.fixture
def spy() -> Iterator[Callable[..., Spy]]:
    made: list[Spy] = []

    def make(b: BrokerProcess, **kw: Any) -> Spy:
        made.append(Spy(b, **kw))
        return made[-1]

    yield make
    for x in made:
        x.close()


def drain(sub: Spy, seconds: float, topic: str, stop_after: int | None = None
          ) -> Iterator[tuple[float, bytes]]:
    """(arrival, payload) on ``topic`` for ``seconds``, or until ``stop_after`` messages."""
    end = time.monotonic() + seconds
    n = 0
    while (left := end - time.monotonic()) > 0:
        try:
            msg = sub.expect(left)
        except queue.Empty:
            return
        if msg.topic == topic:
            yield time.monotonic(), bytes(msg.payload)
            n += 1
            if stop_after is not None and n >= stop_after:
                return


def test_kinect_publisher_keeps_the_skel1_contract(secure: Secured,
                                                   spy: Callable[..., Spy]
                                                   ) -> None:
    """The recorded frames arrive once each, in order, as SKEL/1 with the SDK's data."""
    sub = spy(secure.broker)
    rt = kinect.Replay([str(CSV)], speed=2.0)
    try:
        stats = kinect.run(secure.mqtt(), "skeleton/raw/k1", rt, duration=10.0,
                           wait=10.0, stop=rt.done)
    finally:
        rt.close()
    got = [frame.parse(p) for _, p in drain(sub, 2.0, "skeleton/raw/k1")]
    recorded = [frame.parse(r.payload) for r in importers.laban(CSV, delay=0.0)]
    assert stats.sent == len(got) and stats.unacked == 0, stats
    # a 2× replay (60 frames a second) on a busy machine may lose a few to polling: the newest
    # is taken, never one twice
    assert len(got) >= 0.75 * len(recorded), (len(got), len(recorded), stats)
    assert [f.seq for f in got] == list(range(1, len(got) + 1))
    ticks0 = int(CSV.read_text().split(",", 1)[0]) * 1e-7
    by_t = {round(f.t, 4): f for f in recorded}
    for f in got:
        assert f.extra["floor"] == "0.0000,0.9952,0.0980,1.1301" and f.topology == "kinect_v2"
        assert len(f.bodies) == 1 and f.bodies[0].id == "72057594037931101"
        ref = by_t[round(f.t - ticks0, 4)]  # the frame's own RelativeTime
        assert ref.bodies[0].xyz is not None and f.bodies[0].xyz is not None
        np.testing.assert_allclose(f.bodies[0].xyz, ref.bodies[0].xyz, atol=1e-4)  # float32
        assert np.array_equal(f.bodies[0].state, ref.bodies[0].state)
    assert np.all(np.diff([f.t for f in got]) > 0)


def test_kinect_publisher_thins_to_rate(secure: Secured,
                                        spy: Callable[..., Spy]) -> None:
    sub = spy(secure.broker)
    rt = kinect.Replay([str(CSV)], speed=2.0)  # 60 frames a second on the sensor clock: 2×30
    try:
        stats = kinect.run(secure.mqtt(), "skeleton/raw/k1", rt, rate=10.0, duration=2.0,
                           wait=10.0)
    finally:
        rt.close()
    ts = [frame.parse(p).t for _, p in drain(sub, 1.0, "skeleton/raw/k1")]
    assert stats.thinned > 0 and len(ts) == stats.sent
    # an absolute schedule: 10 a second on the sensor clock, a late frame (polling can miss
    # one) does not shift the ones after it. The replay runs on the wall clock, so on a loaded
    # machine a poll may come a frame or more late (0.106 s median seen in one CI run; in
    # another 0.167 s, then the next frame on schedule 0.033 s after it): the bounds still tell
    # 10 Hz from no thinning (0.033 every time), every other frame (0.067) or a schedule that
    # slips a frame at every step (0.133)
    d = np.diff(ts)
    short = np.flatnonzero(d < 0.05)  # each only where the frame before it came late
    assert len(short) <= max(2, len(d) // 10), d
    assert all(k > 0 and d[k - 1] + d[k] == pytest.approx(0.2, abs=0.015) for k in short), d
    assert np.median(d) == pytest.approx(0.1, abs=0.015)
    assert (ts[-1] - ts[0]) / (len(ts) - 1) == pytest.approx(0.1, rel=0.1)


def test_wrong_password_is_an_error_not_a_retry_loop(
        tmp_path: Path, broker_factory: Callable[..., BrokerProcess]) -> None:
    s = secured_broker(broker_factory, "amqtt", tmp_path)
    rt = kinect.Replay([str(CSV)])
    try:
        with pytest.raises(Exception, match="refused"):
            kinect.run(s.mqtt(password="wrong"), "skeleton/raw/k1", rt, duration=10.0, wait=10.0)
    finally:
        rt.close()


def _cli_kinect(s: Secured, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "edge", "--config", os.devnull, "sensor", "kinect", "--replay",
         str(CSV), "--sensor", "k1", "--host", s.broker.host, "--port", str(s.broker.port),
         "--user", "cam", "--password", PASSWORD, *args],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def test_kinect_command_survives_a_broker_restart(broker_factory: Callable[..., BrokerProcess],
                                                  tmp_path: Path,
                                                  spy: Callable[..., Spy]) -> None:
    s = secured_broker(broker_factory, "amqtt", tmp_path)
    proc = _cli_kinect(s, "--loop", "--duration", "30")
    try:
        sub = spy(s.broker)
        before = [frame.parse(p) for _, p in drain(sub, 10.0, "skeleton/raw/k1", 40)]
        assert len(before) > 30, proc.stdout and proc.stdout.read1().decode()
        sub.close()
        s.broker.stop()
        time.sleep(1.0)
        s.broker.start()
        sub2 = spy(s.broker)
        after = [frame.parse(p) for _, p in drain(sub2, 15.0, "skeleton/raw/k1", 40)]
        assert len(after) > 30, "no frames after the broker came back"
        assert after[0].seq > before[-1].seq and after[0].t > before[-1].t
        # it came back as the sensor account: the daemon's rules still apply (its own topic)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out.decode()
    assert "connects 2" in out.decode()


def test_no_burst_of_stale_frames_after_a_stall(broker_factory: Callable[..., BrokerProcess],
                                                tmp_path: Path,
                                                spy: Callable[..., Spy]) -> None:
    """The broker process is paused 1.5 s (SIGSTOP: a fault injected): ~45 frames come from
    the sensor meanwhile. Afterwards the stream goes on with the newest frames at the sensor's
    pace: at most the one frame in flight is old, none of the others are sent."""
    s = secured_broker(broker_factory, "amqtt", tmp_path)
    sub = spy(s.broker, keepalive=30)
    rt = kinect.Replay([str(CSV)], loop=True)
    stop = threading.Event()
    result: list[publish.Stats] = []
    th = threading.Thread(target=lambda: result.append(kinect.run(
        s.mqtt(), "skeleton/raw/k1", rt, stop=stop, wait=10.0)), daemon=True)
    th.start()
    try:
        warm = list(drain(sub, 2.0, "skeleton/raw/k1"))
        assert len(warm) > 30
        os.kill(s.broker.pid, signal.SIGSTOP)
        time.sleep(1.5)
        os.kill(s.broker.pid, signal.SIGCONT)
        after = list(drain(sub, 2.0, "skeleton/raw/k1"))
    finally:
        if s.broker.proc is not None and s.broker.proc.poll() is None:
            os.kill(s.broker.pid, signal.SIGCONT)
        stop.set()
        th.join(10)
        rt.close()
    assert after, "nothing after the stall"
    t_first = after[0][0]
    burst = [a for a, _ in after if a - t_first < 0.02]  # back to back: 30 Hz is 33 ms apart
    # the frame in flight, the newest one, and on a loaded machine perhaps a fresh third offered
    # while the second's PUBACK was on its way (one CI run): never the ~45 of the stall
    assert len(burst) <= 3, f"{len(burst)} frames within 20 ms after the stall"
    frames = [frame.parse(p) for _, p in after]
    # the sensor-clock gap across the stall: the frames captured during it were never sent
    gaps = np.diff([frame.parse(warm[-1][1]).t] + [f.t for f in frames])
    assert gaps.max() > 1.0, "frames captured during the stall were sent late"
    assert result and result[0].replaced > 20


def test_a_sensor_stall_sends_the_newest_frame_not_the_backlog(
        broker_factory: Callable[..., BrokerProcess], tmp_path: Path,
        spy: Callable[..., Spy]) -> None:
    """The runtime holds its frames for 1 s (a USB stall) and then delivers the ~30 due ones
    at once: the reader publishes the newest of them, not all of them."""
    s = secured_broker(broker_factory, "amqtt", tmp_path)
    sub = spy(s.broker)
    rt = kinect.Replay([str(CSV)], loop=True)
    stop = threading.Event()
    th = threading.Thread(target=kinect.run, args=(s.mqtt(), "skeleton/raw/k1", rt),
                          kwargs={"stop": stop, "wait": 10.0}, daemon=True)
    th.start()
    try:
        warm = list(drain(sub, 1.5, "skeleton/raw/k1"))
        rt.pause(1.0)
        after = list(drain(sub, 2.5, "skeleton/raw/k1"))
    finally:
        stop.set()
        th.join(10)
        rt.close()
    assert len(warm) > 20 and after
    ts = [frame.parse(p).t for _, p in warm + after]
    gaps = np.diff(ts)
    assert gaps.max() > 0.9  # the frames held during the stall were skipped
    assert len(after) < 2.5 * 30 - 20  # not the backlog on top of the 2.5 s of frames


def test_default_sensor_name_is_the_host_name_as_a_valid_account_sensor(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from edge.cli import sensor as sensor_cli

    monkeypatch.setattr("socket.gethostname", lambda: "Lab PC#2.example.org")
    assert sensor_cli._default_sensor() == "Lab-PC-2"
    users.check("cam", "sensor", sensor_cli._default_sensor())  # an account may name it
    result = CliRunner().invoke(cli, ["sensor", "webcam", "--help"])
    assert result.exit_code == 0 and "skeleton/raw/<sensor>" in result.output
    result = CliRunner().invoke(cli, ["sensor", "webcam", "--device", "0", "--video", str(CSV)])
    assert result.exit_code == 2 and "not both" in result.output
