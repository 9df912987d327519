"""``edge sensor webcam`` on a real video of a person, through MediaPipe Pose for real.

The video is made in the test from scikit-image's ``astronaut`` picture, scaled and shifted
frame by frame (tests/sensor_video.py). Its frames go through the estimator into SKEL/1, which
``edge clean`` corrects; the command itself plays the video to ``edge run`` (broker and daemon)
with a sensor account, which corrects it at 60 Hz; and it survives a broker restart. The
astronaut holds a helmet in front of her left forearm and the picture ends above her waist, so
her left elbow is partly hidden (inferred) and her legs are MediaPipe's guesses.

Skipped where mediapipe 0.10.14 cannot be installed (no wheel for the platform or Python); in
CI here it is installed (the test extra) and these run.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import BrokerProcess, PahoClient, free_port, mqtt_handshake
from test_sensors import Spy, secured_broker

pytest.importorskip("mediapipe", reason="mediapipe 0.10.14 has no wheel here")
pytest.importorskip("cv2")
pytest.importorskip("skimage")

import sensor_video

from edge.cli import cli
from edge.core import frame, recording, topology
from edge.sensors import webcam

K = topology.get("kinect_v2").index
UPPER = ("Head", "ShoulderLeft", "ShoulderRight", "ElbowLeft", "ElbowRight")
PASSWORD = "pw-bench"


@pytest.fixture(scope="module")
def video(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return sensor_video.write(tmp_path_factory.mktemp("video") / "astronaut.avi", seconds=3.0)


@pytest.fixture(scope="module")
def estimated(video: Path) -> list[tuple[float, tuple[frame.Body, ...]]]:
    """Every frame of the video through MediaPipe: (capture time, bodies)."""
    est = webcam.Estimator()
    try:
        images = webcam.capture(video=str(video), realtime=False)
        return [(img.t, bodies) for img, bodies in webcam.frames(images, est)]
    finally:
        est.close()


def _bone(xyz: np.ndarray, a: str, b: str) -> float:
    return float(np.linalg.norm(xyz[K[a]] - xyz[K[b]]))


def test_the_person_is_found_in_every_frame_standing_in_the_room(
        estimated: list[tuple[float, tuple[frame.Body, ...]]]) -> None:
    assert len(estimated) == 90
    assert all(len(b) == 1 for _, b in estimated), "one person, found in every frame"
    assert len({b[0].id for _, b in estimated}) == 1  # never lost: one id
    ts = np.array([t for t, _ in estimated])
    np.testing.assert_allclose(np.diff(ts), 1 / 30, atol=1e-6)  # the video's own clock
    xyz = np.stack([b[0].xyz for _, b in estimated if b[0].xyz is not None])
    state = np.stack([b[0].state for _, b in estimated if b[0].state is not None])
    # placed in the room from her size in the image: ~1–2 m in front of the camera
    z = xyz[:, K["SpineShoulder"], 2]
    assert 0.7 < np.median(z) < 2.5
    assert (xyz[:, K["Head"], 1] > xyz[:, K["SpineShoulder"], 1]).all()  # +y up
    assert (xyz[:, K["ShoulderLeft"], 0] < xyz[:, K["ShoulderRight"], 0]).all()  # +x her right
    # she sways ±40 px sideways at ~1.3 m: ~±0.1 m in x
    assert 0.1 < np.ptp(xyz[:, K["SpineShoulder"], 0]) < 0.4
    # upper body tracked
    for name in ("Head", "ShoulderLeft", "ShoulderRight", "SpineShoulder", "Neck"):
        assert (state[:, K[name]] == frame.T).mean() > 0.9, name
    assert (state[:, K["ElbowRight"]] == frame.T).mean() > 0.5
    assert (state[:, K["ElbowLeft"]] >= frame.I).mean() > 0.9  # behind the helmet: inferred
    # plausible bone lengths. MediaPipe's shoulder landmark sits higher and further out than a
    # Kinect's ShoulderLeft/Right, so its upper arm measures ~0.2 m where a Kinect's is ~0.27
    for a, b, lo, hi in (("ShoulderLeft", "ShoulderRight", 0.25, 0.5),
                         ("ShoulderLeft", "ElbowLeft", 0.15, 0.4),
                         ("ShoulderRight", "ElbowRight", 0.15, 0.4),
                         ("ElbowRight", "WristRight", 0.15, 0.35),
                         ("Neck", "Head", 0.05, 0.25),
                         ("SpineShoulder", "SpineBase", 0.3, 0.65)):
        lengths = [_bone(x, a, b) for x in xyz]
        assert lo < np.median(lengths) < hi, (a, b, np.median(lengths))


def test_edge_clean_accepts_the_webcam_frames(
        estimated: list[tuple[float, tuple[frame.Body, ...]]], tmp_path: Path) -> None:
    raw = tmp_path / "raw.jsonl"
    with recording.atomic_writer(raw) as w:
        for seq, (t, bodies) in enumerate(estimated, start=1):
            payload = frame.serialize(frame.Frame(seq, t, bodies)).decode()
            w.write(recording.Record(t - estimated[0][0] + 0.04, "skeleton/raw/cam", payload))
    out = tmp_path / "clean.jsonl"
    result = CliRunner().invoke(cli, ["--config", "/dev/null", "clean", str(raw), str(out)])
    assert result.exit_code == 0, result.output
    assert "dropped: none" in result.output
    frames = [frame.parse(r.payload) for r in recording.read(out)]
    tracked = [f for f in frames if f.bodies and not f.bodies[0].lost]
    assert 170 < len(tracked) < 220  # 3 s at 60 Hz, then predicted until pipeline.timeout
    for name in UPPER:
        kept = np.mean([f.bodies[0].state[K[name]] != frame.E for f in tracked
                        if f.bodies[0].state is not None])
        assert kept > 0.9, name
    arm = [_bone(f.bodies[0].xyz, "ShoulderRight", "ElbowRight") for f in tracked
           if f.bodies[0].xyz is not None]
    seen = [_bone(bodies[0].xyz, "ShoulderRight", "ElbowRight") for _, bodies in estimated
            if bodies and bodies[0].xyz is not None]
    assert 0.15 < np.median(arm) < 0.4
    # the estimator keeps a sensor's proportions on tracked joints (bone_fit = 0, docs/quality.md):
    # the arm stays about as steady as the camera saw it (60 Hz prediction between its frames)
    assert np.std(arm[30:]) <= 1.25 * np.std(seen[10:]), (np.std(arm[30:]), np.std(seen[10:]))


def test_no_model_is_fetched_at_run_time(monkeypatch: pytest.MonkeyPatch, video: Path) -> None:
    """The pose model ships in the wheel: the downloader is never called."""
    from mediapipe.python.solutions import download_utils

    calls: list[str] = []

    def refuse(path: str, *_a: object, **_k: object) -> None:
        calls.append(path)
        raise AssertionError(f"mediapipe tried to download {path}")

    monkeypatch.setattr(download_utils, "download_oss_model", refuse)
    est = webcam.Estimator()
    try:
        img = next(webcam.capture(video=str(video), realtime=False))
        assert est.body(img.bgr) is not None
    finally:
        est.close()
    assert calls == []


def _command(b: BrokerProcess, video: Path, *args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "edge", "--config", "/dev/null", "sensor", "webcam", "--video",
         str(video), "--sensor", "bench", "--host", b.host, "--port", str(b.port), "--user",
         "bench", "--password", PASSWORD, *args],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _while_running(sub: PahoClient | Spy, proc: subprocess.Popen[bytes], topic: str,
                   timeout: float = 60.0, stop_after: int | None = None
                   ) -> Iterator[tuple[float, bytes]]:
    """(arrival, payload) on ``topic`` until ``proc`` has ended 1 s ago, ``stop_after``
    messages, or ``timeout``."""
    end = time.monotonic() + timeout
    ended: float | None = None
    n = 0
    while time.monotonic() < end and (ended is None or time.monotonic() < ended + 1.0):
        if ended is None and proc.poll() is not None:
            ended = time.monotonic()
        try:
            msg = sub.expect(0.1)
        except queue.Empty:
            continue
        if msg.topic == topic:
            yield time.monotonic(), bytes(msg.payload)
            n += 1
            if stop_after is not None and n >= stop_after:
                return


@dataclass
class _Run:
    host: str
    port: int


def test_webcam_command_to_edge_run_at_60_hz(tmp_path: Path, video: Path,
                                             mqtt_client: Callable[..., PahoClient]) -> None:
    """The check of issue 18: ``edge run`` with a sensor account ``bench``; the corrected stream
    of sensor ``bench`` at 60 Hz, one body, shoulders, elbows and head tracked."""
    from edge import users

    users.add(tmp_path / "users", "bench", "sensor", "bench", PASSWORD)
    users.add(tmp_path / "users", "edge", "daemon", "", "pw-daemon")
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[http]\nenabled = false\n[broker]\nusers_file = "{tmp_path / "users"}"\n'
                   '[mqtt]\nusername = "edge"\npassword = "pw-daemon"\n'
                   "[daemon]\nstatus_interval = 0.5\n")
    port = free_port()
    log = tmp_path / "run.log"
    with open(log, "wb") as fh:
        appliance = subprocess.Popen(
            [sys.executable, "-m", "edge", "--config", str(cfg), "run", "--host", "127.0.0.1",
             "--port", str(port), "--ws-port", "0"],
            stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
            start_new_session=True)
    proc = None
    try:
        deadline = time.monotonic() + 20
        while not mqtt_handshake("127.0.0.1", port) and time.monotonic() < deadline:
            time.sleep(0.1)
        sub = mqtt_client(_Run("127.0.0.1", port), user=None)  # anonymous reads
        sub.subscribe("skeleton/corrected/bench")
        proc = _command(_Run("127.0.0.1", port), video)
        got = list(_while_running(sub, proc, "skeleton/corrected/bench"))
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
        appliance.send_signal(signal.SIGTERM)
        try:
            appliance.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(appliance.pid, signal.SIGKILL)
            appliance.wait()
    text = out.decode()
    assert proc.returncode == 0, text
    assert "fps" in text and "capture → publish" in text
    frames = [(a, frame.parse(p)) for a, p in got]
    live = [(a, f) for a, f in frames if f.bodies and not f.bodies[0].lost]
    assert len(live) > 100, log.read_text(errors="replace")
    arrivals = np.array([a for a, _ in live])
    middle = arrivals[(arrivals > arrivals[0] + 0.5) & (arrivals < arrivals[-1] - 0.5)]
    rate = (len(middle) - 1) / (middle[-1] - middle[0])
    assert 54 < rate < 66, rate
    assert all(len(f.bodies) == 1 for _, f in live)
    for name in UPPER:
        kept = np.mean([f.bodies[0].state[K[name]] in (frame.T, frame.I, frame.F)
                        for _, f in live if f.bodies[0].state is not None])
        assert kept > 0.9, (name, kept)


def test_webcam_command_survives_a_broker_restart(
        broker_factory: Callable[..., BrokerProcess], tmp_path: Path, video: Path) -> None:
    s = secured_broker(broker_factory, "amqtt", tmp_path, sensor="bench", user="bench",
                       password=PASSWORD)
    proc = _command(s.broker, video, "--loop", "--duration", "40")
    spy = Spy(s.broker)
    try:
        before = list(_while_running(spy, proc, "skeleton/raw/bench", 30.0, stop_after=20))
        assert len(before) == 20, proc.poll()
        spy.close()
        s.broker.stop()
        time.sleep(1.0)
        s.broker.start()
        spy = Spy(s.broker)
        after = list(_while_running(spy, proc, "skeleton/raw/bench", 15.0, stop_after=20))
        assert len(after) == 20, "nothing after the broker came back"
        assert frame.parse(after[0][1]).seq > frame.parse(before[-1][1]).seq
    finally:
        spy.close()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, out.decode()
    assert "connects 2" in out.decode()


def test_nobody_in_view_gives_empty_frames_and_a_new_id_after_a_loss(tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "empty.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    for _ in range(10):
        w.write(np.full((240, 320, 3), 128, dtype=np.uint8))
    w.release()
    est = webcam.Estimator()
    try:
        got = [b for _, b in webcam.frames(webcam.capture(video=str(path), realtime=False), est)]
    finally:
        est.close()
    assert len(got) == 10 and all(b == () for b in got)
    tr = webcam.Tracker()
    body = (np.zeros((25, 3)), np.full(25, frame.T, dtype=np.int8))
    ids = [tuple(b.id for b in tr.bodies(x)) for x in (body, body, None, None, body)]
    assert ids == [("1",), ("1",), (), (), ("2",)]
