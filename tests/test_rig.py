"""The rig (edge/core/rig.py): bone rotations from corrected joints, RIG/1, forward kinematics.

Round trips on real recordings (the MSR Labanotation CSVs through ``edge clean``) and on
simulated scenes (CMU mocap through the simulated Kinect and the pipeline): FK from the RIG/1
wire text and the per-frame lengths rebuilds every corrected joint a bone reaches within 5 mm,
every frame. Continuity: unit quaternions, sign continuity, no twist faster than the limit, and
on continuous input no step beyond what the motion itself turns.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge import config, importers
from edge.core import clean, frame, quat, recording, rig, rigframe, trackers
from edge.errors import FrameError
from edge.eval import report, simulate

DATA = Path(__file__).parents[1] / "edge" / "data"
TESTS = Path(__file__).parent / "data"
EXCERPT = DATA / "cmu_01_01_8s.bvh.gz"
TAB = rig.table()
IX = TAB.topo.index
TOL = 0.005  # m: the promise of docs/rig.md
CFG = config.Config()


def _corrected(records: list[recording.Record]) -> list[frame.Frame]:
    return [frame.parse(r.payload) for r in clean.run(records, CFG)]


def _round_trip(frames: list[frame.Frame]) -> tuple[float, int, list[rig.RigFrame]]:
    """The worst FK error (m) over all frames and joints, the frames compared, the rig frames
    as parsed back from the wire."""
    r = rig.Rig()
    worst, n, out = 0.0, 0, []
    for fr in frames:
        rf = r.update(fr)
        assert rf is not None
        back = rigframe.parse(rigframe.serialize(rf))
        assert back.seq == fr.seq and back.t == pytest.approx(fr.t, abs=1e-6)
        assert [b.id for b in back.bodies] == [b.id for b in fr.bodies]
        wire = frame.parse(frame.serialize(fr))  # what a subscriber of the corrected stream sees
        for body, rb in zip(wire.bodies, back.bodies, strict=True):
            assert body.lost == rb.lost
            if rb.rot is None or body.xyz is None:
                continue
            assert rb.length is not None and rb.offset is not None
            xyz = rig.fk(TAB, rb.rot[None], rb.length[None], rb.offset[None])[0]
            err = np.linalg.norm(xyz[TAB.joints] - body.xyz[TAB.joints], axis=1).max()
            worst = max(worst, float(err))
            n += 1
        out.append(back)
    return worst, n, out


def _steps(frames: list[rig.RigFrame]) -> tuple[np.ndarray, np.ndarray]:
    """Per consecutive pair of a body's frames: quaternion dot products (B,) and angles (B,)."""
    prev: dict[str, np.ndarray] = {}
    dots, angles = [], []
    for rf in frames:
        for b in rf.bodies:
            if b.rot is None:
                prev.pop(b.id, None)
                continue
            if b.id in prev:
                dots.append(np.sum(b.rot * prev[b.id], axis=1))
                angles.append(quat.angle(b.rot, prev[b.id]))
            prev[b.id] = b.rot
    return np.array(dots), np.array(angles)


def _worst_twist_speed(frames: list[rig.RigFrame]) -> float:
    """The fastest twist (rad/s) of a bone with cues about its own axis, from one frame to the
    next: the rotation against last frame's swung onto the new direction (the hold)."""
    cued = TAB.cued
    a = TAB.rest[cued]
    prev: dict[str, tuple[float, np.ndarray]] = {}
    worst = 0.0
    for rf in frames:
        for b in rf.bodies:
            if b.rot is None:
                continue
            g = rig.world(TAB, b.rot[None])[0][cued]
            if b.id in prev and rf.t > prev[b.id][0]:
                t0, g0 = prev[b.id]
                d = quat.rotate(g, a)
                hold = quat.mul(quat.arc(quat.rotate(g0, a), d), g0)
                tw = np.abs(quat.twist_angle(quat.mul(g, quat.conj(hold)), d))
                worst = max(worst, float(tw.max()) / (rf.t - t0))
            prev[b.id] = (rf.t, g)
    return worst


@pytest.mark.parametrize("name", sorted(p.name for p in DATA.glob("Ges*.csv")))
def test_fk_rebuilds_real_recordings_within_5mm(name: str) -> None:
    frames = _corrected(list(importers.laban(DATA / name)))
    worst, n, out = _round_trip(frames)
    assert n > 200
    assert worst < TOL, f"{name}: FK off by {worst * 1000:.2f} mm"
    dots, _ = _steps(out)
    assert (dots > 0).all()  # sign continuity: never the far one of ±q
    assert _worst_twist_speed(out) <= rig.Rig().max_twist_speed * 1.001  # no flips
    for rf in out:
        for b in rf.bodies:
            if b.rot is not None:
                np.testing.assert_allclose(np.linalg.norm(b.rot, axis=1), 1.0, atol=1e-9)


def test_fk_rebuilds_the_recorded_corrected_stream() -> None:
    recs = list(recording.read(TESTS / "Ges01_wavehand.corrected.jsonl"))
    frames = [frame.parse(r.payload) for r in recs]
    worst, n, _ = _round_trip(frames)
    assert n > 300 and worst < TOL


@pytest.mark.parametrize("azimuth", [0.0, 40.0])
def test_fk_rebuilds_simulated_scenes_within_5mm(azimuth: float) -> None:
    spec = report.ClipSpec(EXCERPT, 5, simulate.Scene(azimuth=azimuth), 0.0, 4.0)
    clip = report.simulate_clip(spec)
    worst, n, out = _round_trip(_corrected(clip.records))
    assert n > 200 and worst < TOL
    dots, _ = _steps(out)
    assert (dots > 0).all()


def _truth_frames(seconds: float = 6.0) -> list[frame.Frame]:
    """Continuous input: the mocap truth in camera space at 60 Hz, every joint tracked."""
    clip = report.simulate_clip(report.ClipSpec(EXCERPT, 1, simulate.Scene(), 0.0, seconds))
    t = np.arange(0.0, clip.truth.t[-1], 1.0 / 60.0)
    xyz = clip.truth.at(t)
    state = np.full(TAB.topo.n_joints, frame.T, dtype=np.int8)
    return [frame.Frame(i, float(ti), (frame.Body("1", xyz[i], state),))
            for i, ti in enumerate(t)]


def test_continuous_input_gives_continuous_rotations() -> None:
    frames = _truth_frames()
    worst, _, out = _round_trip(frames)
    assert worst < TOL
    dots, angles = _steps(out)
    assert (dots > 0).all()
    # how far each bone's own direction turns per frame bounds its swing; the twist adds at
    # most max_twist_speed / 60 Hz (20 rad/s: 19°). Nothing flips (a flip is ~180°).
    lim = rig.Rig().max_twist_speed / 60.0
    tail = np.where(TAB.tail >= 0, TAB.tail, TAB.head)
    dirs = np.stack([f.bodies[0].xyz[tail] - f.bodies[0].xyz[TAB.head] for f in frames
                     if f.bodies[0].xyz is not None])
    dirs /= np.maximum(np.linalg.norm(dirs, axis=-1, keepdims=True), 1e-9)
    turn = np.arccos(np.clip(np.sum(dirs[1:] * dirs[:-1], axis=-1), -1, 1))  # (T-1, B)
    assert np.degrees(angles.max()) < 45.0
    # a local rotation changes by at most its own and its parent's turn plus the twist limit
    par = np.where(TAB.parent >= 0, TAB.parent, 0)
    bound = turn + np.where(TAB.parent >= 0, turn[:, par], 0.0) + 2 * lim + np.radians(2.0)
    assert (angles <= bound).all(), np.degrees((angles - bound).max())


def _tpose(rotation: np.ndarray | None = None) -> np.ndarray:
    """A T-pose facing the sensor (−z), 2.5 m away, optionally turned by ``rotation``."""
    x = np.zeros((TAB.topo.n_joints, 3))

    def put(j: str, base: str, d: tuple[float, float, float]) -> None:
        x[IX[j]] = x[IX[base]] + np.array(d)

    put("SpineMid", "SpineBase", (0, 0.25, 0))
    put("SpineShoulder", "SpineMid", (0, 0.25, 0))
    put("Neck", "SpineShoulder", (0, 0.08, 0))
    put("Head", "Neck", (0, 0.12, 0))
    for side, s in (("Left", -1.0), ("Right", 1.0)):
        put(f"Shoulder{side}", "SpineShoulder", (0.18 * s, 0, 0))
        put(f"Elbow{side}", f"Shoulder{side}", (0.28 * s, 0, 0))
        put(f"Wrist{side}", f"Elbow{side}", (0.25 * s, 0, 0))
        put(f"Hand{side}", f"Wrist{side}", (0.08 * s, 0, 0))
        put(f"HandTip{side}", f"Hand{side}", (0.05 * s, 0, 0))
        put(f"Thumb{side}", f"Wrist{side}", (0, 0, -0.04))
        put(f"Hip{side}", "SpineBase", (0.09 * s, 0, 0))
        put(f"Knee{side}", f"Hip{side}", (0, -0.42, 0))
        put(f"Ankle{side}", f"Knee{side}", (0, -0.40, 0))
        put(f"Foot{side}", f"Ankle{side}", (0, 0, -0.12))
    if rotation is not None:
        x = quat.rotate(rotation, x)
    out: np.ndarray = x + np.array([0.1, 0.0, 2.5])
    return out


def _body(xyz: np.ndarray, state: int = frame.T, bid: str = "7") -> frame.Body:
    return frame.Body(bid, xyz, np.full(len(xyz), state, dtype=np.int8))


def test_the_rest_pose_is_the_identity_and_a_turned_body_turns_only_the_hips() -> None:
    r = rig.Rig()
    rf = r.update(frame.Frame(1, 0.0, (_body(_tpose()),)))
    assert rf is not None and rf.bodies[0].rot is not None
    np.testing.assert_allclose(rf.bodies[0].rot, np.tile([1.0, 0, 0, 0], (len(rig.NAMES), 1)),
                               atol=1e-9)
    turn = quat.about(np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2]),
                      np.array(2.0))
    rf = rig.Rig().update(frame.Frame(1, 0.0, (_body(_tpose(turn)),)))
    assert rf is not None and rf.bodies[0].rot is not None
    rot = rf.bodies[0].rot
    assert quat.angle(rot[0], turn) < 1e-6  # Hips: relative to the camera frame
    assert np.degrees(quat.angle(rot[1:], np.array([1.0, 0, 0, 0]))).max() < 1e-4
    assert rf.bodies[0].offset is not None
    np.testing.assert_allclose(rf.bodies[0].offset[0], _tpose(turn)[IX["SpineBase"]])


def test_twist_comes_from_the_elbow_plane_and_the_thumb() -> None:
    x = _tpose()
    # left elbow bent 90° forward: the forearm points −z; the upper arm's local rotation stays
    # the identity (the rest's bend plane), the forearm's is 90° about y
    x[IX["WristLeft"]] = x[IX["ElbowLeft"]] + [0, 0, -0.25]
    x[IX["HandLeft"]] = x[IX["WristLeft"]] + [0, 0, -0.08]
    x[IX["HandTipLeft"]] = x[IX["HandLeft"]] + [0, 0, -0.05]
    x[IX["ThumbLeft"]] = x[IX["WristLeft"]] + [0.04, 0, -0.03]  # still toward the body's front
    rf = rig.Rig().update(frame.Frame(1, 0.0, (_body(x),)))
    assert rf is not None and rf.bodies[0].rot is not None
    rot = rf.bodies[0].rot
    up, low = rig.NAMES.index("LeftUpperArm"), rig.NAMES.index("LeftLowerArm")
    assert np.degrees(quat.angle(rot[up], np.array([1.0, 0, 0, 0]))) < 1e-4
    want = quat.arc(np.array([-1.0, 0, 0]), np.array([0, 0, -1.0]))
    assert np.degrees(quat.angle(rot[low], want)) < 1e-4
    # the upper arm rolled 90° about its axis (elbow now bends downward): the twist follows
    y = _tpose()
    y[IX["WristLeft"]] = y[IX["ElbowLeft"]] + [0, -0.25, 0]
    y[IX["HandLeft"]] = y[IX["WristLeft"]] + [0, -0.08, 0]
    y[IX["HandTipLeft"]] = y[IX["HandLeft"]] + [0, -0.05, 0]
    y[IX["ThumbLeft"]] = y[IX["WristLeft"]] + [0.0, -0.03, -0.04]
    rf = rig.Rig().update(frame.Frame(1, 0.0, (_body(y),)))
    assert rf is not None and rf.bodies[0].rot is not None
    roll = quat.twist_angle(rf.bodies[0].rot[up], np.array([-1.0, 0, 0]))
    assert np.degrees(abs(roll)) == pytest.approx(90.0, abs=1e-3)


def test_a_straightened_arm_holds_its_twist_and_a_flip_is_rate_limited() -> None:
    r = rig.Rig(twist_smoothing=0.0)
    up = rig.NAMES.index("LeftUpperArm")
    axis = np.array([-1.0, 0, 0])
    bent = _tpose()
    bent[IX["WristLeft"]] = bent[IX["ElbowLeft"]] + [0, -0.18, -0.18]  # elbow plane 45° down
    bent[IX["HandLeft"]] = bent[IX["WristLeft"]] + [0, -0.05, -0.05]
    bent[IX["HandTipLeft"]] = bent[IX["HandLeft"]] + [0, -0.03, -0.03]
    straight = _tpose()
    rolls = []
    for i in range(30):
        x = bent if i < 10 else straight
        rf = r.update(frame.Frame(i, i / 60.0, (_body(x),)))
        assert rf is not None and rf.bodies[0].rot is not None
        rolls.append(float(np.degrees(quat.twist_angle(rf.bodies[0].rot[up], axis))))
    assert rolls[0] == pytest.approx(45.0, abs=1e-3)
    assert np.allclose(rolls[10:], 45.0, atol=1e-3)  # straight: the twist holds
    # the thumb jumps to the other side (a half turn of the forearm): turned at ≤ 20 rad/s
    low = rig.NAMES.index("LeftLowerArm")
    flipped = _tpose()
    flipped[IX["ThumbLeft"]] = flipped[IX["WristLeft"]] + [-0.03, 0, 0.04]
    r = rig.Rig(twist_smoothing=0.0)
    r.update(frame.Frame(0, 0.0, (_body(_tpose()),)))
    prev = 0.0
    for i in range(1, 40):
        rf = r.update(frame.Frame(i, i / 60.0, (_body(flipped),)))
        assert rf is not None and rf.bodies[0].rot is not None
        roll = float(np.degrees(quat.twist_angle(rf.bodies[0].rot[low], axis)))
        assert abs(roll - prev) <= np.degrees(20.0 / 60.0) + 1e-6
        prev = roll


def test_an_estimated_joint_is_followed_and_lost_bodies_are_forgotten() -> None:
    r = rig.Rig()
    x = _tpose()
    other = _body(x + np.array([1.0, 0, 0]), bid="b")
    rf = r.update(frame.Frame(1, 0.0, (_body(x, frame.E, "a"), other)))
    assert rf is not None and [b.id for b in rf.bodies] == ["a", "b"]
    assert rf.bodies[0].state is not None and (rf.bodies[0].state == frame.E).all()
    assert rf.bodies[1].state is not None and (rf.bodies[1].state == frame.T).all()
    rf = r.update(frame.Frame(2, 1 / 60, (frame.Body("a"), other)))
    assert rf is not None and rf.bodies[0].lost and set(r.state) == {"b"}
    text = rigframe.serialize(rf).decode()
    assert "body a lost" in text
    assert rig.Rig().update(frame.Frame(1, 0.0, (), {"topo": "kinect_v1"})) is None


def test_rig1_parse_refuses_what_it_cannot_trust() -> None:
    rf = rig.Rig().update(frame.Frame(3, 1.5, (_body(_tpose()),), {"src": "k1"}))
    assert rf is not None
    text = rigframe.serialize(rf).decode()
    assert text.startswith("RIG/1 seq=3 t=1.500000 src=k1\nbody 7\nHips 1.000000 ")
    back = rigframe.parse(text)
    assert back.extra == {"src": "k1"}
    bad = {
        "header": text.replace("RIG/1", "RIG/2"),
        "norm": text.replace("Spine 1.000000", "Spine 1.100000"),
        "missing": "\n".join(line for line in text.splitlines() if not line.startswith("Neck")),
        "offset": text.replace(text.splitlines()[2], " ".join(text.splitlines()[2].split()[:7])),
        "unknown": text.replace("Chest ", "Torso "),
        "nan": text.replace("Spine 1.000000", "Spine nan"),
        "state": text.replace(" T\n", " Q\n", 1),
    }
    for what, payload in bad.items():
        with pytest.raises(FrameError):
            rigframe.parse(payload)
        assert what


def test_quaternion_helpers_agree_with_matrices() -> None:
    rng = np.random.default_rng(4)
    q = quat.normalize(rng.standard_normal((200, 4)))
    q = np.where(q[:, :1] < 0, -q, q)
    np.testing.assert_allclose(quat.from_matrix(quat.to_matrix(q)), q, atol=1e-12)
    v = rng.standard_normal((200, 3))
    np.testing.assert_allclose(quat.rotate(q, v), np.einsum("nij,nj->ni", quat.to_matrix(q), v),
                               atol=1e-12)
    a = v / np.linalg.norm(v, axis=1, keepdims=True)
    b = np.roll(a, 1, axis=0)
    np.testing.assert_allclose(quat.rotate(quat.arc(a, b), a), b, atol=1e-9)
    np.testing.assert_allclose(quat.rotate(quat.arc(a, -a), a), -a, atol=1e-9)
    ang = rng.uniform(-3.0, 3.0, 200)
    np.testing.assert_allclose(quat.twist_angle(quat.about(a, ang), a), ang, atol=1e-9)


def test_unity_euler_is_what_quaternion_euler_takes() -> None:
    rng = np.random.default_rng(5)
    deg = np.column_stack((rng.uniform(-85, 85, 100), rng.uniform(-179, 179, 100),
                           rng.uniform(-179, 179, 100)))
    r = np.radians(deg)
    ex, ey, ez = (np.eye(3)[i] for i in range(3))
    # Quaternion.Euler(x, y, z) rotates about z, then x, then y: q = q_y ⊗ q_x ⊗ q_z
    q = quat.mul(quat.about(np.tile(ey, (100, 1)), r[:, 1]),
                 quat.mul(quat.about(np.tile(ex, (100, 1)), r[:, 0]),
                          quat.about(np.tile(ez, (100, 1)), r[:, 2])))
    np.testing.assert_allclose(trackers.unity_euler(q), deg, atol=1e-7)
    # the z mirror: a rest pose facing the sensor (−z) faces Unity's +z
    p, qu = trackers.to_unity(np.array([[0.0, 0.0, -1.0]]), np.array([[1.0, 0, 0, 0]]))
    assert p[0, 2] == 1.0 and qu[0, 0] == 1.0


def test_play_space_puts_the_feet_on_the_floor_facing_forward() -> None:
    turn = quat.about(np.array([0.0, 1.0, 0.0]), np.array(0.6))
    x = _tpose(turn) + np.array([0, -1.1, 0])  # the sensor 1.1 m above the hips' level
    fr = frame.Frame(1, 0.0, (_body(x),))
    rf = rig.Rig().update(fr)
    assert rf is not None and rf.bodies[0].rot is not None
    g = rig.world(TAB, rf.bodies[0].rot[None])[0]
    space = trackers.calibrate([(x, g[0])] * 5)
    got = {n: (p, e) for n, p, e in trackers.trackers(trackers.DEFAULT_KINDS, x, g, space)}
    assert set(got) == {"1", "2", "3", "4", "5", "6", "7", "8", "head"}
    assert got["3"][0][1] == pytest.approx(0.0, abs=1e-9)  # the ankle sits on the floor here
    assert got["1"][0][1] == pytest.approx(0.82, abs=1e-9)  # the hips above it
    np.testing.assert_allclose(got["1"][0][[0, 2]], 0.0, atol=1e-9)  # over the origin
    np.testing.assert_allclose(got["1"][1], 0.0, atol=1e-6)  # hips facing +z, upright
    fixed = trackers.calibrate([(x, g[0])], yaw=90.0, height=2.0)
    assert fixed.floor == -2.0 and fixed.yaw == 90.0


def test_clean_rig_writes_a_rig_beside_every_corrected_frame(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from edge.cli import cli

    src, dst = tmp_path / "raw.jsonl", tmp_path / "out.jsonl"
    (tmp_path / "none.toml").write_text("")
    with recording.atomic_writer(src) as w:
        w.write_all(importers.laban(DATA / "Ges06_chickenwing.csv"))
    res = CliRunner().invoke(cli, ["--config", str(tmp_path / "none.toml"), "clean", str(src),
                                   str(dst), "--rig"])
    assert res.exit_code == 0, res.output
    out = list(recording.read(dst))
    corrected = [r for r in out if r.topic == "skeleton/corrected/kinect"]
    rigs = [r for r in out if r.topic == "skeleton/rig/kinect"]
    assert len(corrected) == len(rigs) > 200
    worst, n, _ = _round_trip([frame.parse(r.payload) for r in corrected])
    for c, r in zip(corrected[:50], rigs[:50], strict=True):
        assert rigframe.parse(r.payload).seq == frame.parse(c.payload).seq and r.t == c.t
    assert worst < TOL and n > 200


def test_status_lists_running_bridges() -> None:
    from edge import ask
    from edge.cli.client import format_status

    snap = ask.Snapshot("box", 1883, status={"online": True, "version": "x"},
                        bridges={"osc-box-1": {"id": "osc-box-1", "kind": "osc",
                                               "target": "10.0.0.2:9000", "online": True,
                                               "stream": "skeleton/corrected/k1", "body": "3",
                                               "sent_hz": 60.0}})
    text = format_status(snap, [])
    assert "bridge osc-box-1: osc → 10.0.0.2:9000, stream skeleton/corrected/k1, body 3, " \
           "60.0 Hz" in text


def test_osc_refuses_a_bad_target_or_tracker_kind(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from edge.cli import cli

    (tmp_path / "none.toml").write_text("")
    base = ["--config", str(tmp_path / "none.toml"), "osc", "--host", "127.0.0.1"]
    for extra, word in ((["--target", "nowhere"], "HOST:PORT"),
                        (["--trackers", "hip,tail"], "--trackers")):
        res = CliRunner().invoke(cli, [*base, *extra])
        assert res.exit_code == 3 and word in res.output, res.output


def test_a_flexed_wrist_does_not_twist_the_forearm() -> None:
    low = rig.NAMES.index("LeftLowerArm")
    x = _tpose()
    wrist = x[IX["WristLeft"]].copy()
    flex = quat.about(np.array([0.0, 0.0, 1.0]), np.array(np.radians(60.0)))  # hand down
    for j in ("HandLeft", "HandTipLeft", "ThumbLeft"):
        x[IX[j]] = wrist + quat.rotate(flex, x[IX[j]] - wrist)
    rf = rig.Rig().update(frame.Frame(1, 0.0, (_body(x),)))
    assert rf is not None and rf.bodies[0].rot is not None
    roll = quat.twist_angle(rf.bodies[0].rot[low], np.array([-1.0, 0, 0]))
    assert abs(np.degrees(roll)) < 1e-3
    hand = rf.bodies[0].rot[rig.NAMES.index("LeftHand")]
    assert np.degrees(quat.angle(hand, flex)) < 1e-3  # the flexion is the hand's own


@pytest.mark.parametrize("source", ["Ges05_demopoint.csv", "simulated"])
def test_the_array_path_agrees_with_the_step_by_step_reference(source: str) -> None:
    """tests/rigref.py is the first, plain-float, quaternion-by-quaternion version of the solve;
    Rig's frame-based arrays must give the same global rotations (up to the quaternion's sign,
    which is not on the wire), through first frames, holds and lost bodies."""
    import rigref

    if source == "simulated":
        spec = report.ClipSpec(EXCERPT, 2, simulate.Scene(azimuth=30.0), 0.0, 3.0)
        frames = _corrected(report.simulate_clip(spec).records)
    else:
        frames = _corrected(list(importers.laban(DATA / source)))
    r = rig.Rig()
    prev_f: list[tuple[float, float, float, float]] | None = None
    t0, n = 0.0, 0
    for fr in frames:
        body = next((b for b in fr.bodies if b.xyz is not None), None)
        if body is None or body.xyz is None:
            prev_f = None
            r.update(frame.Frame(fr.seq, fr.t, ()))
            continue
        rf = r.update(frame.Frame(fr.seq, fr.t, (body,)))
        assert rf is not None and rf.bodies[0].rot is not None
        g_a = rig.world(TAB, rf.bodies[0].rot[None])[0]
        g_f = np.array(rigref.solve(TAB, body.xyz.tolist(), prev_f, fr.t - t0, 20.0, 0.03))
        np.testing.assert_allclose(quat.align(g_a, g_f), g_f, atol=1e-9)
        prev_f, t0 = [tuple(q) for q in g_f.tolist()], fr.t
        n += 1
    assert n > 150


def test_many_bodies_take_the_array_path_and_agree_with_one() -> None:
    frames = _corrected(list(importers.laban(DATA / "Ges03_drawlines.csv")))[:120]
    many, one = rig.Rig(), rig.Rig()
    for fr in frames:
        body = next((b for b in fr.bodies if b.xyz is not None), None)
        if body is None:
            continue
        crowd = tuple(frame.Body(str(i), body.xyz, body.state)
                      for i in range(6))
        a = many.update(frame.Frame(fr.seq, fr.t, crowd))
        b = one.update(frame.Frame(fr.seq, fr.t, (crowd[0],)))
        assert a is not None and b is not None
        for rb in a.bodies:
            assert rb.rot is not None and b.bodies[0].rot is not None
            np.testing.assert_allclose(rb.rot, b.bodies[0].rot, atol=1e-9)


def test_rig1_text_is_pythons_formatting_written_in_one_go() -> None:
    """rigframe.serialize writes every number with fixed.render: the text Python's formatting
    gives, but for a zero's sign; a number too wide or not finite takes Python's path."""
    frames = _corrected(list(importers.laban(DATA / "Ges06_chickenwing.csv")))[:80]
    r = rig.Rig()
    n = 0
    for fr in frames:
        rf = r.update(frame.Frame(fr.seq, fr.t, (*fr.bodies, frame.Body("gone"))))
        assert rf is not None
        slow = rigframe._serialize_slow(rf).decode().replace("-0.0000 ", "0.0000 ")
        slow = slow.replace("-0.000000 ", "0.000000 ").replace("-0.0000\n", "0.0000\n")
        assert rigframe.serialize(rf).decode() == slow
        n += len(rf.bodies)
    assert n > 80
    body = rf.bodies[0]
    assert body.rot is not None and body.length is not None and body.offset is not None
    far = rig.RigFrame(1, 0.0, (rig.RigBody("x", body.rot, body.length, body.offset + 1e4,
                                            body.state),))
    assert rigframe.serialize(far) == rigframe._serialize_slow(far)
    assert rigframe.parse(rigframe.serialize(far)).bodies[0].offset[0, 2] > 1e4
