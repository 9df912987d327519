"""The pure sensor maths and helpers: MediaPipe landmarks → a Kinect v2 body placed in camera
space (edge/core/landmarks.py) on synthetic cameras; the publisher's thinning; a camera's
newest-frame reader."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from edge.core import frame, landmarks, topology
from edge.sensors import publish

# ---- the landmark maths -----------------------------------------------------------------------

def test_mapping_covers_every_kinect_joint_and_is_not_a_topology() -> None:
    m = landmarks.mapping("mediapipe_pose")
    topo = topology.get("kinect_v2")
    assert len(m.landmarks) == 33 and m.weights.shape == (topo.n_joints, 33)
    np.testing.assert_allclose(m.weights.sum(axis=1), 1.0)
    assert "mediapipe_pose" not in topology.names()
    assert {"kinect_v1", "kinect_v2"} <= set(topology.names())
    derived = [topo.joints[j] for j in range(topo.n_joints) if (m.weights[j] != 0).sum() > 1]
    assert {"SpineBase", "SpineMid", "Neck", "SpineShoulder", "Head"} <= set(derived)
    assert m.cap[topo.index["HandTipLeft"]] == frame.I
    assert m.cap[topo.index["ElbowLeft"]] == frame.T


def _person(rng: np.random.Generator) -> np.ndarray:
    """33 world landmarks (camera axes, m, hip-centred) of a roughly human shape."""
    m = landmarks.mapping()
    pos = {n: np.zeros(3) for n in m.landmarks}
    for side, sx in (("left", 1.0), ("right", -1.0)):
        pos[f"{side}_shoulder"] = np.array([0.18 * sx, -0.5, 0.0])
        pos[f"{side}_elbow"] = np.array([0.22 * sx, -0.22, 0.05])
        pos[f"{side}_wrist"] = np.array([0.2 * sx, 0.02, -0.1])
        pos[f"{side}_hip"] = np.array([0.1 * sx, 0.0, 0.0])
        pos[f"{side}_knee"] = np.array([0.11 * sx, 0.45, 0.02])
        pos[f"{side}_ankle"] = np.array([0.11 * sx, 0.88, 0.05])
        pos[f"{side}_ear"] = np.array([0.07 * sx, -0.68, 0.02])
    out = np.array([pos[n] for n in m.landmarks])
    return out + rng.normal(0, 0.01, out.shape)


def _project(world: np.ndarray, T: np.ndarray, f: float, w: int, h: int) -> np.ndarray:
    cam = world + T
    return np.stack([f * cam[:, 0] / cam[:, 2] + w / 2, f * cam[:, 1] / cam[:, 2] + h / 2], 1)


@pytest.mark.parametrize("T", [(0.0, 0.0, 2.5), (0.4, -0.2, 1.5), (-0.8, 0.3, 4.0)])
def test_place_recovers_where_the_person_stands(T: tuple[float, float, float]) -> None:
    rng = np.random.default_rng(4)
    world = _person(rng)
    w, h = 640, 480
    f = landmarks.focal_px(w, 65.0)
    uv = _project(world, np.array(T), f, w, h)
    got = landmarks.place(world, uv, np.ones(len(world)), f, w / 2, h / 2)
    assert got is not None
    np.testing.assert_allclose(got, T, atol=1e-9)
    # 2 px of detection noise: still within a few cm at these distances
    noisy = uv + rng.normal(0, 2.0, uv.shape)
    got = landmarks.place(world, noisy, np.ones(len(world)), f, w / 2, h / 2)
    assert got is not None and np.abs(got - T).max() < 0.05 * T[2]


def test_place_needs_three_landmarks_and_a_sane_depth() -> None:
    world = _person(np.random.default_rng(1))
    f = landmarks.focal_px(640, 65.0)
    uv = _project(world, np.array([0, 0, 2.0]), f, 640, 480)
    weight = np.zeros(len(world))
    weight[:2] = 1.0
    assert landmarks.place(world, uv, weight, f, 320, 240) is None
    tiny = world * 0.01  # a 2 cm "person" at 2 m would have to be 2 cm away: refused
    assert landmarks.place(tiny, uv, np.ones(len(world)), f, 320, 240) is None


def test_focal_length_from_the_field_of_view() -> None:
    assert landmarks.focal_px(640, 90.0) == pytest.approx(320.0)
    assert landmarks.focal_px(1280, 65.0) == pytest.approx(640 / np.tan(np.radians(32.5)))


def test_to_kinect_axes_states_and_placement() -> None:
    m = landmarks.mapping()
    world = _person(np.random.default_rng(2))
    w, h, fov = 640, 480, 65.0
    T = np.array([0.3, 0.1, 2.2])
    uv = _project(world, T, landmarks.focal_px(w, fov), w, h) / np.array([w, h])
    vis = np.full(33, 0.9)
    li = {n: i for i, n in enumerate(m.landmarks)}
    vis[li["left_elbow"]] = 0.3  # occluded but in the image: inferred
    vis[li["right_wrist"]] = 0.02  # not seen: not tracked
    uv[li["left_ankle"]] = (0.5, 1.05)  # just below the image: at most inferred
    uv[li["right_ankle"]] = (0.5, 1.3)  # far outside: not tracked
    got = landmarks.to_kinect(m, world, uv, vis, w, h, fov)
    assert got is not None
    xyz, state = got
    k = topology.get("kinect_v2").index
    # Kinect camera space: +x to the sensor's left, so the person's left is at smaller x
    assert xyz[k["ShoulderLeft"], 0] < xyz[k["ShoulderRight"], 0]
    assert xyz[k["Head"], 1] > xyz[k["SpineBase"], 1] > xyz[k["AnkleLeft"], 1]  # +y up
    np.testing.assert_allclose(xyz[k["SpineBase"]], [-0.3, -0.1, 2.2], atol=0.03)
    assert state[k["ShoulderLeft"]] == frame.T and state[k["Head"]] == frame.T
    assert state[k["ElbowLeft"]] == frame.I
    assert state[k["WristRight"]] == frame.N and state[k["HandRight"]] == frame.N
    assert state[k["AnkleLeft"]] == frame.I and state[k["AnkleRight"]] == frame.N
    assert state[k["HandTipLeft"]] == frame.I  # extrapolated: never tracked
    # a midpoint is as good as its worse end
    assert state[k["SpineShoulder"]] == frame.T
    # bone lengths come from the metric landmarks, whatever the distance
    arm = np.linalg.norm(xyz[k["ShoulderLeft"]] - xyz[k["ElbowLeft"]])
    assert arm == pytest.approx(np.linalg.norm(world[li["left_shoulder"]]
                                               - world[li["left_elbow"]]))


# ---- thinning ---------------------------------------------------------------------------------

def test_thinner_keeps_every_frame_or_the_rate() -> None:
    t = np.arange(300) / 30.0 + np.random.default_rng(0).normal(0, 0.002, 300)
    assert all(publish.Thinner(None).accept(x) for x in t)
    th = publish.Thinner(15.0)
    kept = [x for x in t if th.accept(x)]
    assert len(kept) == pytest.approx(150, abs=2)
    th = publish.Thinner(10.0)
    kept = [x for x in t if th.accept(x)]
    assert len(kept) == pytest.approx(100, abs=2)
    assert np.diff(kept).min() > 0.08
    th = publish.Thinner(10.0)  # after a gap the schedule restarts instead of catching up
    assert th.accept(0.0) and th.accept(5.0) and not th.accept(5.03) and th.accept(5.1)


def test_a_camera_gives_its_newest_frame_never_a_queued_one() -> None:
    """``webcam._newest`` with a camera delivering 200 frames a second and a consumer taking
    one every 20 ms: each frame it takes is the newest, none twice, none old."""
    pytest.importorskip("cv2")
    from edge.sensors import webcam

    class Camera:  # the two calls _newest makes on a cv2.VideoCapture
        def __init__(self) -> None:
            self.n = 0

        def set(self, _prop: int, _value: float) -> bool:
            return True

        def read(self) -> tuple[bool, np.ndarray]:
            time.sleep(0.005)
            self.n += 1
            return self.n <= 250, np.full((2, 2, 3), self.n, dtype=np.uint8)

    cam, stop = Camera(), threading.Event()
    got: list[tuple[float, int, int]] = []

    def consume() -> None:
        for item in webcam._newest(cam, 0, stop):
            got.append((item.t, int(item.bgr[0, 0, 0]), cam.n))
            time.sleep(0.02)

    with pytest.raises(Exception, match="stopped delivering"):
        consume()
    ids = [g[1] for g in got]
    assert len(set(ids)) == len(ids) and np.all(np.diff([g[0] for g in got]) > 0)
    assert 5 < len(got) < 125  # skipped most: far fewer than 250
    assert all(n - i <= 2 for _, i, n in got)  # the newest when taken
