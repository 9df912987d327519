"""Multi-sensor scenes: clocks, true extrinsics (and the bump), per-sensor occlusion, people
walking between views and crossing, a sensor dropping out; valid SKEL/1 that edge clean takes."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from edge import config
from edge.cli import cli
from edge.core import clean, frame
from edge.core.frame import T
from edge.eval import family, metrics, multi

IX = family.TOPO.index
SETTINGS = {s.name: s for s in multi.settings(quick=True)}


@cache
def scene(name: str) -> multi.MultiScene:
    return multi.make(SETTINGS[name])


def _frames(sc: multi.MultiScene, sensor: str) -> list[tuple[float, frame.Frame]]:
    return [(r.t, frame.parse(r.payload)) for r in sc.records
            if r.topic == f"skeleton/raw/{sensor}"]


def test_deterministic_and_each_sensor_on_its_own_clock() -> None:
    name = "three sensors 120° apart"
    a, b = scene(name), multi.make(SETTINGS[name])
    assert [r.to_json() for r in a.records] == [r.to_json() for r in b.records]
    assert np.all(np.diff([r.t for r in a.records]) >= 0)
    for rig in SETTINGS[name].rigs:
        st = a.sensors[rig.name]
        got = _frames(a, rig.name)
        seq = np.array([f.seq for _, f in got])
        sensor_t = np.array([f.t for _, f in got])
        arrival = np.array([t for t, _ in got])
        m = rig.model
        np.testing.assert_allclose(sensor_t, m.clock_offset + st.tc[seq] * (1 + m.clock_drift),
                                   atol=2e-6)
        assert np.all(arrival - st.tc[seq] >= m.latency)
        assert np.median(arrival - st.tc[seq]) < m.latency + 0.01
        # 30 Hz on its own clock
        np.testing.assert_allclose(np.diff(st.sensor_t), 1 / 30, rtol=1e-9)
    offsets = {r.model.clock_offset for r in SETTINGS[name].rigs}
    assert len(offsets) == 3 and max(offsets) > 3600


def test_extrinsics_map_each_sensor_onto_the_reference_and_the_bump_moves_them() -> None:
    sc = scene("b bumped mid-recording")
    bump = SETTINGS["b bumped mid-recording"].rigs[1].bump
    assert bump is not None
    st = sc.sensors["b"]
    truth_a = sc.truth(0)
    for before in (True, False):
        k = np.flatnonzero((st.tc < bump.t) if before else (st.tc >= bump.t + 0.1))[::20]
        E = sc.extrinsic("b", float(st.tc[k[0]]))
        mapped = st.capture[0, k] @ E[:3, :3].T + E[:3, 3]
        np.testing.assert_allclose(mapped, truth_a.at(st.tc[k]), atol=1e-6)
    deg, mm = sc.calibration_error("b", sc.extrinsic("b", 0.0), bump.t)
    assert deg == pytest.approx(float(np.linalg.norm(bump.rotation)), rel=1e-6)
    assert mm == pytest.approx(1e3 * float(np.linalg.norm(bump.translation)), rel=1e-6)
    assert sc.calibration_error("b", sc.extrinsic("b", 0.0), 0.0) == pytest.approx((0.0, 0.0),
                                                                                   abs=1e-4)
    # the reference is the identity; sensors stand 60–120° apart
    np.testing.assert_allclose(sc.extrinsic("a"), np.eye(4), atol=1e-12)
    for name in ("two sensors 90° apart, one person walking", "three sensors 120° apart"):
        s = scene(name)
        for rig in SETTINGS[name].rigs[1:]:
            deg, _ = s.calibration_error(rig.name, np.eye(4))
            assert 60.0 <= deg <= 125.0


def test_upside_down_sensor_sees_the_person_upside_down() -> None:
    sc = scene("b upside-down across the room")
    cap = sc.sensors["b"].capture[0]
    head_up = cap[:, IX["Head"], 1] - cap[:, IX["SpineBase"], 1]
    assert np.all(head_up < 0)
    deg, _ = sc.calibration_error("b", np.eye(4))
    assert deg > 150.0


def test_side_on_body_hides_its_far_limbs_from_that_sensor_only() -> None:
    sc = scene("side-on to a")
    limbs = [IX[j] for j in ("ElbowLeft", "KneeLeft", "AnkleLeft", "ElbowRight", "KneeRight",
                             "AnkleRight")]
    hidden = {s: float((st.state[0][:, limbs] != T).mean()) for s, st in sc.sensors.items()}
    assert hidden["a"] > 0.25 and hidden["a"] > 3 * hidden["b"]


def test_walking_out_of_one_view_into_the_other() -> None:
    sc = scene("walks out of a's view into b's")
    a, b = sc.sensors["a"].present[0], sc.sensors["b"].present[0]
    n = len(a)
    assert a[15 : n // 5].all() and not a[-n // 5:].any()  # found after 0.3 s
    assert b[-n // 5:].all() and not b[: n // 5].any()
    tc_a, tc_b = sc.sensors["a"].tc, sc.sensors["b"].tc
    both = np.interp(tc_a, tc_b, b.astype(float)) > 0.5
    assert (a & both).sum() / 30 > 1.5  # seconds seen by both, to calibrate from


def test_two_people_cross_and_hide_each_other() -> None:
    sc = scene("two people cross")
    assert sc.xyz.shape[0] == 2
    gap = np.linalg.norm(sc.world[0, :, 0, ::2] - sc.world[1, :, 0, ::2], axis=-1)
    assert gap.min() < 0.8 < gap.max()
    ids = {p: {i for i, q in sc.bodies["a"].items() if q == p} for p in (0, 1)}
    assert ids[0] and ids[1] and not ids[0] & ids[1]
    frames = _frames(sc, "a")
    assert max(len(f.bodies) for _, f in frames) == 2
    # somebody was behind somebody: fewer than two bodies in some frames, or joints hidden
    assert min(len(f.bodies) for _, f in frames[5:]) < 2 or (sc.sensors["a"].state != T).any()


def test_sensor_drops_out_and_comes_back_with_new_ids() -> None:
    sc = scene("b drops out and comes back")
    rig = SETTINGS["b drops out and comes back"].rigs[1]
    assert rig.dropout is not None
    lo, hi = rig.dropout
    frames = _frames(sc, "b")
    times = np.array([t for t, _ in frames])
    assert not ((times > lo + 0.1) & (times < hi)).any()
    assert (times < lo).any() and (times > hi + 1).any()
    before = {b.id for t, f in frames if t < lo for b in f.bodies}
    after = {b.id for t, f in frames if t > hi + 1 for b in f.bodies}
    assert before and after and not before & after


def test_edge_clean_takes_a_multi_sensor_recording_and_the_truth_scores_it() -> None:
    sc = scene("two sensors 90° apart, one person walking")
    stats = clean.Stats()
    out = list(clean.run(sc.records, config.Config(), stats))
    assert stats.frames_in == len(sc.records) and not stats.dropped
    topics = {r.topic for r in out}
    assert topics == {"skeleton/corrected/a", "skeleton/corrected/b"}
    for sensor in ("a", "b"):
        truth = sc.truth(0, sensor)
        tr, switches = multi.person_track(out, truth, f"skeleton/corrected/{sensor}")
        r = metrics.with_truth(tr, truth)
        assert switches == 0 and 0.01 < r["err_mm"] / 1e3 < 0.5
        assert len(tr.tau) > 0.9 * 60 * SETTINGS[sc.name].duration


def test_scene_files_hold_the_truth_and_extrinsics(tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["eval", "--quick", "--write-scenes", str(tmp_path)])
    assert res.exit_code == 0, res.output
    d = tmp_path / "multi" / "b-bumped-mid-recording"
    z = np.load(d / "truth.npz")
    sc = scene("b bumped mid-recording")
    np.testing.assert_allclose(z["xyz"], sc.xyz)
    np.testing.assert_allclose(z["extrinsic_b"], sc.extrinsic("b", 0.0))
    assert not np.allclose(z["extrinsic_b"], z["extrinsic_after_b"])
    out = tmp_path / "out.jsonl"
    res = CliRunner().invoke(cli, ["clean", str(d / "scene.jsonl"), str(out), "--rate", "60"])
    assert res.exit_code == 0 and "dropped: none; bad lines: 0" in res.output, res.output
    assert math.isfinite(float(z["t"][-1]))
