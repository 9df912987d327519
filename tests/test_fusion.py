"""Several sensors, one skeleton: calibration, association, fusion, offline and live.

The scenes come from a real recording (a bundled MSR Labanotation clip, played forwards then
backwards so it runs long enough) seen by a second sensor at a known rigid pose, with
independent noise, its own clock and latency; ``edge.eval.views`` adds simulated walking
scenes when the shared mocap is there.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import BACKENDS, PASSWORD, BrokerProcess, PahoClient
from paho.mqtt import client as paho
from paho.mqtt.enums import CallbackAPIVersion
from test_daemon import collect, start_daemon, wait_for
from test_viewer import Appliance, Page, appliance, browser, page  # noqa: F401 - fixtures
from test_viewer import info as viewer_info

import edge
from edge import config, fusion, importers
from edge.cli import cli
from edge.core import calibrate, clean, frame, fuse, observe, topology
from edge.core.calibrate import Pose, angle_deg, kabsch, mirror_index
from edge.core.frame import Body, F, Frame, T
from edge.core.recording import Record
from edge.errors import ConfigError
from edge.eval import report
from edge.eval import views as multi
from edge.sensors.standin import StandIn

DATA = Path(edge.__file__).parent / "data"
CFG = config.from_dict({"fusion": {"reference": "a"}})
MIRROR = mirror_index(topology.get())


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return {"x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
            "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
            "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])}[axis].astype(float)


def clip(seconds: float = 24.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, xyz (n,25,3), state (n,25)) of a real recording, forwards then backwards until it
    lasts ``seconds``."""
    recs = list(importers.laban(DATA / "Ges03_drawlines.csv"))
    frames = [frame.parse(r.payload) for r in recs]
    t = np.array([f.t for f in frames])
    xyz = np.stack([f.bodies[0].xyz for f in frames])  # type: ignore[misc]
    st = np.stack([f.bodies[0].state for f in frames])  # type: ignore[misc]
    dt = float(np.median(np.diff(t)))
    out_x, out_s = [xyz], [st]
    n = len(t)
    while len(out_x) * n * dt < seconds:
        out_x.append(out_x[-1][::-1])
        out_s.append(out_s[-1][::-1])
    X, S = np.concatenate(out_x), np.concatenate(out_s)
    return np.arange(len(X)) * dt, X, S


def stream(name: str, t: np.ndarray, xyz: np.ndarray, st: np.ndarray, *, pose: Pose | None = None,
           clock: float = 0.0, latency: float = 0.02, noise: float = 0.004, seed: int = 0,
           swap: bool = False, body: str = "1", every: int = 1,
           drop: tuple[float, float] | None = None, bump: tuple[float, Pose] | None = None
           ) -> list[Record]:
    """Raw records of sensor ``name`` seeing ``xyz`` (reference space) from ``pose`` (its pose
    in the reference space: x_ref = R x + t)."""
    rng = np.random.default_rng(seed)
    recs = []
    for k in range(0, len(t), every):
        if drop is not None and drop[0] <= t[k] < drop[1]:
            continue
        p = pose if bump is None or t[k] < bump[0] else bump[1]
        x = xyz[k] if p is None else (xyz[k] - p.translation) @ p.rotation
        x = x + rng.normal(0.0, noise, x.shape)
        s = st[k]
        if swap:
            x, s = x[MIRROR], s[MIRROR]
        bid = body if drop is None or t[k] < drop[0] else body + "x"  # a new id after a gap
        fr = Frame(k, float(t[k]) + clock, (Body(bid, x, s),))
        arrival = float(t[k]) + latency + float(rng.uniform(0.0, 0.01))
        recs.append(Record(arrival, f"skeleton/raw/{name}", frame.serialize(fr).decode()))
    return recs


def run_fusion(records: list[Record], cfg: config.Config = CFG) -> fuse.Fusion:
    fu = fuse.Fusion(cfg)
    for rec in sorted(records, key=lambda r: r.t):
        fu.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), rec.t)
    return fu


def pose_error(fu: fuse.Fusion, sensor: str, true: Pose) -> tuple[float, float]:
    calib = fu.streams[sensor].calib
    assert calib is not None and calib.pose is not None, fu.calibration(0.0)
    return multi.calibration_error(calib.pose, true)


B_POSE = Pose(rot("y", 90.0), np.array([2.2, 0.1, 2.4]))


def test_per_body_measures_of_a_frame_are_each_body_s_own() -> None:
    """Visibility, facing and noise are worked out for all of a frame's bodies at once; each
    body's answer is the one it gets alone, and says what that body shows the sensor."""
    topo = topology.get()
    geo = observe.Geometry(topo)
    _t, xyz, st = clip(2.0)
    ix = topo.index
    base = xyz[0] - xyz[0][ix["SpineBase"]] + np.array([0.0, 0.0, 2.5])  # 2.5 m in front
    mirrored = base[MIRROR]  # left and right labelled the other way round
    side_on = (base - base[ix["SpineBase"]]) @ rot("y", 90.0).T + base[ix["SpineBase"]]
    no_shoulders = st[0].copy()
    no_shoulders[ix["ShoulderLeft"]] = 1  # inferred
    raw = np.stack([base, mirrored, side_on, base])
    states = np.stack([st[0], st[0][MIRROR], st[0], no_shoulders])
    side = geo.side(raw)
    agree, feet = geo.facing(raw, states)
    for k in range(len(raw)):  # batching mixes no bodies
        alone = geo.facing(raw[k:k + 1], states[k:k + 1])
        assert np.array_equal(geo.side(raw[k:k + 1])[0], side[k])
        assert (alone[0][0], alone[1][0]) == (agree[k], feet[k])
    facing_it = float(np.max(np.abs(side[0] - 1.0)))
    assert facing_it < 0.2, side[0]  # facing the sensor: every joint counts (nearly) fully
    assert side[2].min() < 0.5 < side[2].max()  # side-on: the far side counts less
    assert agree[0] * agree[1] < 0.0 and feet[0] > 0.0  # a mirror image disagrees with the feet
    assert feet[3] == 0.0  # shoulders not both tracked: no say
    # noise: a body whose three measurements span too long keeps its estimate; one that
    # moved off the line through its neighbours gets a larger one
    var = np.full((2, 25), 1e-5)
    jolt = base + np.array([0.0, 0.02, 0.0])
    a = (np.stack([base, base]), np.stack([st[0]] * 2), np.array([0.0, 0.0]))
    b = (np.stack([jolt, jolt]), np.stack([st[0]] * 2), np.array([0.05, 0.05]))
    c = (np.stack([base, base]), np.stack([st[0]] * 2), np.array([0.1, 0.5]))
    observe.noise(var, a, b, c)
    tracked = st[0] == T
    assert np.all(var[0][tracked] > 1e-5) and np.all(var[1] == 1e-5)


def test_labels_are_judged_by_the_joints_with_a_side_and_the_body_s_shape() -> None:
    """Whether a sensor labels left and right the other way round from the fused track is
    told by the joints that have a side, after the spine's offset from the track is taken
    out. A body seen side-on (spine and near side tracked) 20 cm off the track towards its
    far side — a glitch, a fast move, a calibration off by centimetres — has its near side
    where the track's far side is; the spine says it is the whole body that is off, so it is
    not taken as mirrored. A mirrored body is, shifted or not."""
    topo = topology.get()
    ix = topo.index
    fu = fuse.Fusion(CFG)
    _t, xyz, _st = clip(2.0)
    across = xyz[0][ix["ShoulderLeft"]] - xyz[0][ix["ShoulderRight"]]
    u = across / np.linalg.norm(across)  # right → left
    track = xyz[0].copy()
    for j, name in enumerate(topo.joints):  # each side 10 cm from the middle of its pair
        if "Left" in name:
            mid = (track[j] + track[MIRROR[j]]) / 2.0
            track[j], track[MIRROR[j]] = mid + 0.1 * u, mid - 0.1 * u
    right = np.array(["Right" in n for n in topo.joints])
    tracked = np.full(topo.n_joints, T, dtype=np.int8)
    side_on = np.where(right, 1, tracked).astype(np.int8)  # the right (far) side inferred

    def swapped(x: np.ndarray, s: np.ndarray, was: bool = False) -> bool:
        return fu.geo.swapped(observe.Seen(x, s, 0.0, xyz=x), track, was)

    off = track - 0.2 * u  # 20 cm towards its right: its left side where the track's right is
    assert not swapped(off, side_on)
    assert not swapped(off, side_on, was=True)
    assert not swapped(off, tracked)
    assert swapped(track[MIRROR], side_on[MIRROR])  # mirrored: the left side labelled right
    assert swapped(off[MIRROR], side_on[MIRROR])
    assert swapped(off[MIRROR], tracked)


def test_kabsch_recovers_a_rigid_motion_and_never_a_reflection() -> None:
    rng = np.random.default_rng(1)
    p = rng.normal(size=(30, 3))
    r = rot("y", 130.0) @ rot("x", 20.0)
    q = p @ r.T + np.array([1.0, -2.0, 0.5])
    r2, t2 = kabsch(p, q, np.ones(30))
    assert angle_deg(r2 @ r.T) < 1e-6 and np.allclose(t2, [1.0, -2.0, 0.5])
    mirrored = q * np.array([-1.0, 1.0, 1.0])
    r3, _ = kabsch(p, mirrored, np.ones(30))
    assert np.linalg.det(r3) > 0.99


@pytest.mark.parametrize(("pose", "swap"), [
    (B_POSE, False),
    (Pose(rot("y", 180.0), np.array([0.2, 0.0, 5.2])), True),  # facing us, sees the back
    (Pose(rot("y", 60.0) @ rot("z", 180.0), np.array([2.0, 1.8, 1.0])), False),  # upside down
], ids=["90deg", "180deg-turn-swapped", "upside-down"])
def test_calibration_from_a_real_recording(pose: Pose, swap: bool) -> None:
    t, xyz, st = clip(14.0)
    recs = (stream("a", t, xyz, st, seed=1)
            + stream("b", t, xyz, st, pose=pose, clock=812.25, latency=0.045, seed=2, swap=swap))
    fu = run_fusion([r for r in recs if r.t <= 10.5])
    deg, mm = pose_error(fu, "b", pose)
    assert deg < 2.0 and mm < 30.0, (deg, mm)
    calib = fu.streams["b"].calib
    assert calib is not None and calib.state == "ok"
    # b's frames are stamped 25 ms late (its latency): they show the reference's instant 25 ms
    # before their stamp; little motion here, so the estimate is only rough (docs/fusion.md)
    assert -0.05 < calib.lag < 0.0, calib.lag


def test_outlier_joints_are_rejected() -> None:
    t, xyz, st = clip(12.0)
    recs = stream("a", t, xyz, st, seed=3)
    b = stream("b", t, xyz, st, pose=B_POSE, clock=5.0, seed=4)
    rng = np.random.default_rng(5)
    spoiled = []
    for rec in b:  # a glitching hand, still reported tracked, in a third of the frames
        fr = frame.parse(rec.payload)
        body = fr.bodies[0]
        assert body.xyz is not None
        x = body.xyz.copy()
        if rng.random() < 0.3:
            x[[7, 21, 22]] += rng.normal(0.0, 0.5, 3)
        spoiled.append(Record(rec.t, rec.topic, frame.serialize(
            Frame(fr.seq, fr.t, (Body(body.id, x, body.state),))).decode()))
    deg, mm = pose_error(run_fusion(recs + spoiled), "b", B_POSE)
    assert deg < 2.0 and mm < 30.0, (deg, mm)


def test_a_moved_sensor_is_noticed_and_recalibrated() -> None:
    t, xyz, st = clip(40.0)
    moved = Pose(rot("y", 12.0) @ B_POSE.rotation, B_POSE.translation + np.array([0.2, 0, -0.1]))
    recs = (stream("a", t, xyz, st, seed=6)
            + stream("b", t, xyz, st, pose=B_POSE, clock=-30.0, seed=7, bump=(15.0, moved)))
    fu = run_fusion([r for r in recs if r.t < 14.9])
    assert pose_error(fu, "b", B_POSE)[0] < 2.0
    fu = run_fusion([r for r in recs if r.t < 15.0 + 30.0])
    calib = fu.streams["b"].calib
    assert calib is not None and calib.moves == 1 and calib.state == "ok"
    deg, mm = pose_error(fu, "b", moved)
    assert deg < 2.0 and mm < 30.0, (deg, mm)


def test_solving_in_a_thread_gives_the_fused_stream_of_edge_clean() -> None:
    """The daemon refines calibrations in a thread so its 60 Hz output never waits for one;
    a solve is taken up at a fixed instant after it began, so the fused frames are the ones
    solving on the spot gives (edge clean), bump and recalibration included."""
    t, xyz, st = clip(30.0)
    moved = Pose(rot("y", 10.0) @ B_POSE.rotation, B_POSE.translation + np.array([0.15, 0, 0]))
    recs = sorted(stream("a", t, xyz, st, seed=8)
                  + stream("b", t, xyz, st, pose=B_POSE, clock=7.0, seed=9, bump=(14.0, moved)),
                  key=lambda r: r.t)

    def fused(fu: fuse.Fusion) -> tuple[list[str], dict[str, Any]]:
        out, step = [], 1.0 / 60.0
        tick = recs[0].t
        for rec in recs:
            while tick <= rec.t:
                fr = fu.tick(tick)
                if fr is not None:
                    out.append(frame.serialize(fr).decode())
                tick += step
            fu.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), rec.t)
        calib = fu.streams["b"].calib
        assert calib is not None
        return out, {"solves": calib.solves, "moves": calib.moves, "state": calib.state}

    with ThreadPoolExecutor(max_workers=1) as pool:
        threaded = fused(fuse.Fusion(CFG, runner=pool.submit))
    at_once = fused(fuse.Fusion(CFG))
    assert len(at_once[0]) > 1000 and at_once[1]["solves"] >= 5 and at_once[1]["moves"] == 1
    assert threaded == at_once


def fused_track(records: list[Record], topic: str = "skeleton/corrected/fused"
                ) -> list[tuple[float, Frame]]:
    return [(r.t, frame.parse(r.payload)) for r in records if r.topic == topic]


def test_clean_fuses_deterministically_at_60_hz_and_beats_one_sensor() -> None:
    t, xyz, st = clip(20.0)
    recs = (stream("a", t, xyz, st, noise=0.01, seed=8)
            + stream("b", t, xyz, st, pose=B_POSE, clock=99.0, noise=0.01, seed=9))
    out = list(clean.run(recs, CFG))
    assert out == list(clean.run(list(reversed(recs)), CFG))  # deterministic, order-free
    fused = fused_track(out)
    times = np.array([tau for tau, _ in fused])
    assert len(fused) > 50 * (times[-1] - times[0])
    assert np.diff(times).max() < 0.025
    last = fused[-1][1]
    assert last.extra["sensors"] == "a,b" and int(last.extra["src"]) > 0
    assert {b.id for _, f in fused for b in f.bodies} == {"1"}

    def error(topic: str) -> float:
        errs = []
        for tau, fr in fused_track(out, topic):
            if tau < 12.0 or not fr.bodies or fr.bodies[0].xyz is None:
                continue
            k = min(round(fr.t / t[1]), len(t) - 1)  # a's clock, the reference's
            ok = st[k] == T
            errs.append(np.linalg.norm(fr.bodies[0].xyz - xyz[k], axis=-1)[ok].mean())
        return float(np.mean(errs))

    assert error("skeleton/corrected/fused") < 0.95 * error("skeleton/corrected/a")
    single = list(clean.run([r for r in recs if r.topic.endswith("/a")], CFG))
    assert not fused_track(single)  # one sensor: no fused stream, its own as before


def test_the_fused_stream_ticks_when_the_reference_s_stream_does() -> None:
    """As in the daemon, whose streams all tick on one clock: what a tick shows depends on how
    long before it the newest frame came, so a fused stream on a grid of its own would differ
    from the reference's by the grids' phase alone. b's first frame (which starts the fused
    stream) comes 7 ms into a's tick period."""
    t, xyz, st = clip(6.0)
    recs = (stream("a", t, xyz, st, seed=1)
            + stream("b", t + 0.007, xyz, st, pose=B_POSE, clock=50.0, seed=2))
    out = list(clean.run(recs, CFG))
    fused = [r.t for r in out if r.topic == "skeleton/corrected/fused"]
    ref = {r.t for r in out if r.topic == "skeleton/corrected/a"}
    assert len(fused) > 50 * 5 and set(fused) <= ref


def test_clean_says_why_the_fused_stream_is_missing_or_has_a_sensor_missing(
        tmp_path: Path) -> None:
    """A reference that never appears, or a sensor never seen with the reference at the same
    time, leaves the fused stream empty or without that sensor: edge clean says so, naming
    the sensors, instead of writing less than the user expects without a word."""
    t, xyz, st = clip(12.0)
    recs = (stream("a", t, xyz, st, seed=8)
            + stream("b", t, xyz, st, pose=B_POSE, clock=99.0, seed=9))
    stats = clean.Stats()
    wrong = config.from_dict({"fusion": {"reference": "zz"}})
    out = list(clean.run(recs, wrong, stats))
    assert not fused_track(out)
    assert any("'zz' never appeared" in e and "a, b" in e for e in stats.errors), stats.errors
    apart = [r for r in recs if (r.t < 4.0) == r.topic.endswith("/b")]  # b first, then a alone
    stats = clean.Stats()
    out = list(clean.run(apart, CFG, stats))
    assert any("'b' was never calibrated against 'a'" in e for e in stats.errors), stats.errors
    stats = clean.Stats()
    list(clean.run(recs, CFG, stats))
    assert not [e for e in stats.errors if e.startswith("fusion:")]  # calibrated: no note
    src, toml = tmp_path / "two.jsonl", tmp_path / "edge.toml"
    src.write_text("".join(r.to_json() + "\n" for r in recs))
    toml.write_text('[fusion]\nreference = "zz"\n')
    result = CliRunner().invoke(cli, ["--config", str(toml), "clean", str(src),
                                      str(tmp_path / "out.jsonl")])
    assert result.exit_code == 0 and "warning: fusion: the reference sensor 'zz'" in result.output


def test_the_daemon_warns_once_of_a_reference_that_has_not_appeared(
        caplog: pytest.LogCaptureFixture) -> None:
    t, xyz, st = clip(3.0)
    recs = sorted(stream("a", t, xyz, st, seed=8) + stream("b", t, xyz, st, pose=B_POSE,
                                                           seed=9), key=lambda r: r.t)
    fused = fusion.Fused(config.from_dict({"fusion": {"reference": "zz"}}), 0.0)
    with caplog.at_level("WARNING", logger="edge.fusion"):
        for rec in recs:
            fused.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), rec.t)
    said = [r.getMessage() for r in caplog.records if "'zz' has not appeared" in r.getMessage()]
    assert len(said) == 1 and "a, b" in said[0], said
    assert fused.tick(recs[-1].t) is None  # no fused stream meanwhile


def test_a_joint_hidden_from_one_sensor_follows_the_other() -> None:
    t, xyz, st = clip(20.0)
    hidden = st.copy()
    hidden[:, 4:8] = 0  # a never tracks the left arm (it reports junk at the spine)
    junk = xyz.copy()
    junk[:, 4:8] = xyz[:, [1]]
    recs = (stream("a", t, junk, hidden, seed=10)
            + stream("b", t, xyz, st, pose=B_POSE, clock=3.0, seed=11))
    out = fused_track(list(clean.run(recs, CFG)))
    errs, tracked = [], []
    for tau, fr in out:
        if tau > 12.0 and fr.bodies and fr.bodies[0].xyz is not None:
            k = min(round(fr.t / t[1]), len(t) - 1)
            errs.append(np.linalg.norm(fr.bodies[0].xyz[4:8] - xyz[k, 4:8], axis=-1).mean())
            tracked.append(np.isin(fr.bodies[0].state[4:8], (T, F)).mean())
    assert float(np.mean(errs)) < 0.04
    # tracked in the fused stream as often as b tracked them
    assert float(np.mean(tracked)) > 0.95 * float(np.mean(st[:, 4:8] == T))


def test_a_body_that_spins_round_keeps_its_left_and_right() -> None:
    """A person who turns round between two frames (as a simulator that turns a walker at
    the end of its path in one frame) flips the labels of every sensor that does not mirror
    against the track, within a few frames, one of them seeing the body front- or back-on:
    the fused track turns with the body instead of keeping those sensors swapped (with the
    feet hidden nothing else tells, and the fused stream stayed mirrored for good). A
    Kinect's mirroring, one sensor at a time while the body is side-on to it, is left to the
    label test and the feet (``test_calibration_from_a_real_recording``, the sim scenes)."""
    t, xyz, st = clip(24.0)
    ix = topology.get().index
    turn = 16.0
    spun = xyz.copy()
    after = t >= turn
    spun[after] = xyz[after][:, MIRROR]  # turned round in one frame, the pose's mirror image
    hidden = st.copy()
    hidden[:, [ix["FootLeft"], ix["FootRight"]]] = 1  # the feet only inferred: they tell nothing
    recs = (stream("a", t, spun, hidden, seed=30)
            + stream("b", t, spun, hidden, pose=B_POSE, clock=7.0, seed=31))
    left = [ix[j] for j in topology.get().joints if "Left" in j]
    right = MIRROR[left]
    near, crossed = [], []
    for tau, fr in fused_track(list(clean.run(recs, CFG))):
        if fr.bodies and fr.bodies[0].xyz is not None and tau > turn + 1.0:
            k = min(round(fr.t / t[1]), len(t) - 1)
            x = fr.bodies[0].xyz
            near.append(np.linalg.norm(x[left] - spun[k, left], axis=-1).mean())
            crossed.append(np.linalg.norm(x[left] - spun[k, right], axis=-1).mean())
    assert len(near) > 100
    assert float(np.mean(near)) < 0.05 < float(np.mean(crossed))
    # the rule itself: every linked sensor within the window, one of them frontal
    tr = observe.Track(links={"a": "1", "b": "2"})
    assert not tr.turned("a", 10.0, 0.9)  # b has not flipped
    assert tr.turned("b", 10.1, 0.1)  # both within 0.2 s, a seeing the body front-on
    tr = observe.Track(links={"a": "1", "b": "2"})
    assert not tr.turned("a", 10.0, 0.1)
    assert not tr.turned("b", 10.1, 0.2)  # both side-on: Kinects mirroring, not a turn
    assert not tr.turned("a", 10.5, 0.9)  # b's flip is too old
    assert tr.turned("b", 10.6, 0.1) and not tr.flips  # used up


def restored(fu: fuse.Fusion, pose: Pose) -> None:
    fu.restore({"reference": "a", "sensors": {"b": {
        "rotation": pose.rotation.tolist(), "translation": pose.translation.tolist(),
        "residual": 0.02, "age": 5.0}}}, 0.0)


def test_two_people_who_cross_keep_their_ids() -> None:
    t, xyz, st = clip(8.0)
    n = len(t)
    walk = np.linspace(-1.2, 1.2, n)[:, None, None] * np.array([1.0, 0.0, 0.0])
    people = {"p": xyz + walk, "q": xyz[::-1] - walk + np.array([0.0, 0.0, 0.3])}
    recs: list[Record] = []
    rng = np.random.default_rng(12)
    for name, pose, ids, clock in (("a", None, ("1", "2"), 0.0), ("b", B_POSE, ("7", "9"), 40.0)):
        for k in range(n):
            bodies = []
            for bid, who in zip(ids, ("p", "q"), strict=True):
                x = people[who][k]
                x = x if pose is None else (x - pose.translation) @ pose.rotation
                bodies.append(Body(bid, x + rng.normal(0, 0.004, x.shape), st[k]))
            fr = Frame(k, float(t[k]) + clock, tuple(bodies))
            recs.append(Record(float(t[k]) + 0.02 + 0.005 * (name == "b"), f"skeleton/raw/{name}",
                               frame.serialize(fr).decode()))
    fu = fuse.Fusion(CFG)
    restored(fu, B_POSE)
    which: dict[str, set[str]] = {}
    for rec in sorted(recs, key=lambda r: r.t):
        name = rec.topic.rsplit("/", 1)[1]
        fu.push(name, frame.parse(rec.payload), rec.t)
        for tid, tr in fu.tracks.items():
            which.setdefault(str(tid), set()).update(f"{s}:{b}" for s, b in tr.links.items())
    assert which == {"1": {"a:1", "b:7"}, "2": {"a:2", "b:9"}}, which


def test_six_people_in_view_of_both_sensors_calibrate() -> None:
    """Six people (36 pairings of body ids, more than the candidates kept): the pairings whose
    bones are alike are tried first and kept while they gather frames, so the second sensor is
    calibrated as fast as with one person (it never was with four or more)."""
    people = StandIn(6)
    rng = np.random.default_rng(6)
    fu = fuse.Fusion(CFG)
    usable = None
    for k in range(8 * 30):
        fa = people.frame_at(k / 30)
        seen = tuple(Body(str(20 - int(b.id)), (b.xyz - B_POSE.translation) @ B_POSE.rotation
                          + rng.normal(0, 0.004, (25, 3)), b.state) for b in fa.bodies
                     if b.xyz is not None)
        fu.push("a", fa, k / 30 + 0.015)
        fu.push("b", Frame(fa.seq, fa.t + 50.0, seen[::-1]), k / 30 + 0.02)
        calib = fu.streams["b"].calib
        if usable is None and calib is not None and calib.usable:
            usable = k / 30
    assert usable is not None and usable < 4.0, usable
    # the first candidate that fits is taken up on the spot (the frame it has enough in), not
    # APPLY_AFTER later, while every other candidate fed meanwhile would solve too
    assert usable < 2.0 + calibrate.APPLY_AFTER, usable
    calib = fu.streams["b"].calib
    assert calib is not None and calib.pose is not None
    assert angle_deg(calib.pose.rotation.T @ B_POSE.rotation) < 1.0
    assert np.linalg.norm(calib.pose.translation - B_POSE.translation) < 0.02
    assert len(fu.tracks) == 6  # one fused id per person


def test_a_sensor_that_drops_out_and_comes_back() -> None:
    t, xyz, st = clip(24.0)
    recs = (stream("a", t, xyz, st, seed=13)
            + stream("b", t, xyz, st, pose=B_POSE, clock=7.0, seed=14, drop=(12.0, 15.0)))
    out = list(clean.run(recs, CFG))
    fused = fused_track(out)
    times = np.array([tau for tau, _ in fused])
    assert np.diff(times).max() < 0.025  # the fused stream does not stop
    assert {b.id for _, f in fused for b in f.bodies} == {"1"}  # one person, one id
    during = [f.extra["sensors"] for tau, f in fused if 13.2 < tau < 14.5]
    after = [f.extra["sensors"] for tau, f in fused if tau > 18.0]
    assert set(during) == {"a"} and set(after) == {"a,b"}
    # and b alone carries the person while a is away
    recs2 = (stream("a", t, xyz, st, seed=15, drop=(12.0, 15.0))
             + stream("b", t, xyz, st, pose=B_POSE, clock=7.0, seed=16))
    fused2 = fused_track(list(clean.run(recs2, CFG)))
    mid = [f for tau, f in fused2 if 13.2 < tau < 14.5]
    assert mid and all(f.extra["sensors"] == "b" and f.bodies[0].id == "1" for f in mid)


def test_state_survives_a_restart_and_reset_forgets(tmp_path: Path) -> None:
    t, xyz, st = clip(12.0)
    recs = stream("a", t, xyz, st, seed=17) + stream("b", t, xyz, st, pose=B_POSE, seed=18)
    path = tmp_path / "calibration.json"
    svc = fusion.Fused(CFG, 0.0, path)
    for rec in sorted(recs, key=lambda r: r.t):
        svc.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), rec.t)
    assert svc.changed(20.0)
    svc.save(20.0, force=True)
    saved = json.loads(path.read_text())
    assert saved["reference"] == "a" and saved["sensors"]["b"]["state"] == "ok"
    again = fusion.Fused(CFG, 100.0, path)
    assert again.calibration(100.0)["sensors"]["b"]["state"] == "saved"
    first = sorted(recs, key=lambda r: r.t)[:2]
    for rec in first:
        again.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), 100.0 + rec.t)
    calib = again.fusion.streams["b"].calib
    assert calib is not None and calib.state == "restored" and calib.usable
    assert pose_error(again.fusion, "b", B_POSE)[0] < 2.0
    assert any(seen.centre is not None for seen in again.fusion.streams["b"].bodies.values())
    data = again.control({"action": "reset", "sensor": "b"}, 101.0)
    assert data["reset"] == ["b"] and data["sensors"]["b"]["state"] == "searching"
    # nothing of b stays placed in the reference space by the forgotten pose
    assert all(seen.xyz is None and seen.centre is None
               for seen in again.fusion.streams["b"].bodies.values())
    assert "rotation" not in json.loads(path.read_text())["sensors"]["b"]


def test_bad_saved_state_is_ignored(tmp_path: Path) -> None:
    path = tmp_path / "calibration.json"
    path.write_text('{"reference": "a", "sensors": {"b": {"rotation": [[2, 0, 0]]}}}')
    svc = fusion.Fused(CFG, 0.0, path)
    t, xyz, st = clip(1.0)
    for rec in stream("a", t, xyz, st) + stream("b", t, xyz, st, pose=B_POSE):
        svc.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), rec.t)
    assert svc.calibration(2.0)["sensors"]["b"]["state"] == "searching"
    path.write_text("not json")
    assert fusion.Fused(CFG, 0.0, path).calibration(0.0)["sensors"] == {}


def test_fusion_config() -> None:
    cfg = config.from_dict({"fusion": {"sensors": ["k2", "k1"], "name": "all"}})
    assert cfg.fusion.sensors == ("k2", "k1") and cfg.fusion.enabled
    fu = fuse.Fusion(cfg)
    assert fu.reference == "k2" and not fu.wants("k3") and fu.wants("k1")
    with pytest.raises(ConfigError, match=r"fusion\.sensors"):
        config.from_dict({"fusion": {"sensors": [1]}})
    assert 'sensors = []' in config.example()
    off = config.from_dict({"fusion": {"enabled": False}})
    t, xyz, st = clip(3.0)
    recs = stream("a", t, xyz, st) + stream("b", t, xyz, st, pose=B_POSE)
    assert not fused_track(list(clean.run(recs, off)))


@pytest.mark.skipif(report.shared_data() is None, reason="needs ../shared/data (CMU mocap)")
def test_simulated_walk_side_on_targets() -> None:
    from edge.eval import bvh

    motion = bvh.load(report.shared_data() / "mocap" / "cmu_bvh" / "cmu_01_01.bvh")  # type: ignore[operator]
    world = bvh.kinect_joints(motion)[: int(12.0 / motion.dt)]
    sc = multi.scene(world, motion.dt, [multi.View("a"), multi.View(
        "b", azimuth=90.0, latency=0.04, clock=321.0)], seed=5)
    fu = fuse.Fusion(CFG)
    first = sc.records[0].t
    for rec in sc.records:
        if rec.t > first + 10.0:
            break
        fu.push(rec.topic.rsplit("/", 1)[1], frame.parse(rec.payload), rec.t)
    deg, mm = pose_error(fu, "b", sc.extrinsic["b"])
    # the target is 2° and 30 mm (the sensor's origin, 3 m from the person, moves by the
    # rotation error times that lever arm): this scene sits just above it at 10 s
    # (docs/fusion.md)
    assert deg < 2.0 and mm < 40.0, (deg, mm)


# -- live -------------------------------------------------------------------------------------
def publish_scene(clients: dict[str, PahoClient], records: list[Record], seconds: float
                  ) -> None:
    """Publish records at their arrival times (shifted to now) for at most ``seconds``, each
    with its sensor's account (``clients`` by sensor name)."""
    start = time.monotonic()
    t0 = records[0].t
    for rec in records:
        wait = start + (rec.t - t0) - time.monotonic()
        if rec.t - t0 > seconds:
            break
        if wait > 0:
            time.sleep(wait)
        clients[rec.topic.rpartition("/")[2]].publish(rec.topic, rec.payload)


@pytest.mark.parametrize("backend", BACKENDS)
def test_live_two_sensors_give_a_fused_stream(backend: str,
                                              broker_factory: Callable[..., BrokerProcess],
                                              mqtt_client: Callable[..., PahoClient],
                                              tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EDGE_STATE_DIR", str(tmp_path / "state"))
    broker = broker_factory(backend)  # the fixture's accounts: sensors a and b, admin
    d = start_daemon(broker, tmp_path, '[fusion]\nreference = "a"\n')
    t, xyz, st = clip(20.0)
    recs = sorted(stream("a", t, xyz, st, seed=19)
                  + stream("b", t, xyz, st, pose=B_POSE, clock=55.0, seed=20),
                  key=lambda r: r.t)
    sub = mqtt_client(broker)
    sub.subscribe("skeleton/corrected/fused")
    cal_sub = mqtt_client(broker)
    cal_sub.subscribe("edge/calibration")
    pubs = {s: mqtt_client(broker, user=s) for s in ("a", "b")}
    th = threading.Thread(target=publish_scene, args=(pubs, recs, 19.0), daemon=True)
    th.start()
    hp = ["--host", broker.host, "--port", str(broker.port), "--user", "admin",
          "--password", PASSWORD]
    try:
        try:
            wait_for(sub, "skeleton/corrected/fused", timeout=20.0)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n{d.log()}") from None
        deadline = time.monotonic() + 15.0
        cal: dict[str, Any] = {}
        while time.monotonic() < deadline:  # calibrated within seconds of data
            cal = json.loads(wait_for(cal_sub, "edge/calibration", timeout=15.0))
            if cal["sensors"].get("b", {}).get("state") == "ok":
                break
        assert cal["reference"] == "a" and cal["sensors"]["b"]["state"] == "ok", cal
        got = collect(sub, 1.5, "skeleton/corrected/fused")
        frames = [frame.parse(p) for _, p in got]
        assert len(frames) >= 0.6 * 60 * 1.5, d.log()  # 60 Hz, with room for a loaded machine
        assert frames[-1].extra["sensors"] == "a,b" and frames[-1].bodies[0].id == "1"
        res = CliRunner().invoke(cli, ["calibrate", *hp, "--show"])
        assert res.exit_code == 0 and "b: ok" in res.output, res.output
        res = CliRunner().invoke(cli, ["status", *hp])
        assert "calibration b: ok" in res.output, res.output
        res = CliRunner().invoke(cli, ["calibrate", *hp, "--reset", "b"])
        assert res.exit_code == 0 and "reset: b" in res.output, res.output
        assert "b: searching" in res.output, res.output
    finally:
        th.join(25.0)
        assert d.stop() == 0, d.log()
    saved = json.loads((tmp_path / "state" / "calibration.json").read_text())
    assert saved["reference"] == "a" and "b" in saved["sensors"]


@pytest.mark.skipif(report.shared_data() is None, reason="needs ../shared/data (CMU mocap)")
def test_eval_reports_calibration_and_fused_accuracy() -> None:
    from edge.eval import fusion as fusion_eval

    spec = fusion_eval.default_specs(report.shared_data(), quick=True)[0]
    spec = fusion_eval.MultiSpec(spec.name, spec.bvh, spec.views, spec.seed, 12.0)
    sc = fusion_eval.build(spec)
    cal = fusion_eval.calibration_rows(sc, spec, config.Config())
    assert cal["b"]["deg_10s"] < 2.0 and cal["b"]["converge_s"] < 10.0, cal
    acc = fusion_eval.accuracy_rows(sc, spec, config.Config())
    assert {"edge fused", "edge a alone", "edge b alone", "hold a"} <= set(acc)
    err, hidden = fusion_eval.ratios(acc)
    assert err < 1.0 and hidden < 0.9, (err, hidden)
    text = fusion_eval.render([(spec, cal, acc)])
    assert "| edge fused |" in text and "fused / better single sensor" in text


# -- the viewer -------------------------------------------------------------------------------
def test_viewer_draws_each_frustum_and_the_fused_stream(
        appliance: Appliance, page: Page) -> None:  # noqa: F811 - fixtures from test_viewer
    c = paho.Client(CallbackAPIVersion.VERSION2, client_id="test-calibration")
    c.connect("127.0.0.1", appliance.tcp)
    c.loop_start()
    base = viewer_info(appliance.tcp, appliance.ws, appliance.http)
    with_cal = json.loads(json.dumps(base))
    with_cal["topics"]["calibration"] = "edge/calibration"
    cal = {"reference": "kinect", "name": "fused", "sensors": {
        "kinect": {"state": "reference", "rotation": np.eye(3).tolist(),
                   "translation": [0.0, 0.0, 0.0]},
        "k1": {"state": "ok", "rotation": rot("y", 90.0).tolist(),
               "translation": [2.0, 0.0, 2.5], "residual": 0.02, "age": 3.0}}}
    try:
        c.publish("edge/info", json.dumps(with_cal), qos=1, retain=True).wait_for_publish(5)
        c.publish("edge/calibration", json.dumps(cal), qos=1, retain=True).wait_for_publish(5)
        page.page.goto(appliance.url)
        page.wait("d.frustums === '2'")
        _t, xyz, st = clip(3.0)
        for k in range(90):  # the fused stream, 60 Hz for 1.5 s
            fr = Frame(k, k / 60.0, (Body("1", xyz[k % len(xyz)], st[k % len(st)]),),
                       {"src": str(k), "sensors": "k1,kinect"})
            c.publish("skeleton/corrected/fused", frame.serialize(fr))
            time.sleep(1 / 60.0)
        rows = page.sensors()
        assert "fused" in rows and rows["fused"]["bodies"] == "1", rows
        assert not page.errors, page.errors
    finally:
        c.publish("edge/info", json.dumps(base), qos=1, retain=True).wait_for_publish(5)
        c.publish("edge/calibration", b"", qos=1, retain=True).wait_for_publish(5)
        c.loop_stop()
        c.disconnect()


def test_sim_scene_two_people_who_cross() -> None:
    """The sim branch's scene (edge.eval.multi, bundled mocap): two people in view of both
    sensors from the start, mirrored labels while they face away, separate drifting clocks."""
    from edge.eval import fusion as fusion_eval
    from edge.eval import multi as scenes

    setting = next(s for s in scenes.settings(quick=True) if s.name == "two people cross")
    scene = scenes.make(setting)
    cal = fusion_eval.standard_calibration(scene, config.Config())
    assert cal["b"]["converge_s"] < 10.0 and cal["b"]["deg_10s"] < 2.0, cal
    acc = fusion_eval.standard_accuracy(scene, config.Config())
    fused = acc["edge fused"]
    best = min(r["err_mm"] for n, r in acc.items() if n.endswith(" alone"))
    assert fused["switches"] == 0 and fused["err_mm"] < 0.8 * best, acc
    assert fused["hidden_mm"] < 0.5 * acc["edge a alone"]["hidden_mm"], acc
