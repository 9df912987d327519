"""edge eval: the BVH loader, the simulated Kinect, the baselines against hand-computed values,
the metrics, and the report command."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from edge import config
from edge.cli import cli
from edge.core import clean, frame, topology
from edge.core.pipeline import SensorPipeline
from edge.eval import baselines, bvh, methods, metrics, report, simulate

EXCERPT = Path(__file__).parents[1] / "edge" / "data" / "cmu_01_01_8s.bvh.gz"
SHARED = report.shared_data()
TOPO = topology.get()

TWO_BONES = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {
    OFFSET 10 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -10 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0083333
0 20 0 0 0 0 0 0 0
1 20 0 90 0 0 0 90 0
"""


def _clip(seconds: float = 4.0, seed: int = 3, azimuth: float = 45.0) -> report.Clip:
    spec = report.ClipSpec(EXCERPT, seed, simulate.Scene(azimuth=azimuth), 0.0, seconds)
    return report.simulate_clip(spec)


# -- BVH ----------------------------------------------------------------------------------------
def test_bvh_forward_kinematics_follows_channel_order(tmp_path: Path) -> None:
    path = tmp_path / "two.bvh"
    path.write_text(TWO_BONES)
    m = bvh.load(path)
    assert m.names == ("Hips", "Arm", "Arm_End")
    assert m.dt == pytest.approx(0.0083333)
    assert m.scale == pytest.approx(bvh.CMU_UNIT)  # 20 units tall: CMU units
    np.testing.assert_allclose(m.xyz[0], [[0, 20, 0], [10, 20, 0], [10, 10, 0]], atol=1e-12)
    # frame 2: the root moved 1 along x and turned 90° about z (x → y); the arm's channels are
    # Z X Y, here 90° about x, which turns its end (0, −10, 0) to (0, 0, −10)
    np.testing.assert_allclose(m.xyz[1], [[1, 20, 0], [1, 30, 0], [1, 30, -10]], atol=1e-9)


def test_bvh_units_detected() -> None:
    metres = np.array([[0.0, 0.0, 0.0], [0.0, 1.7, 0.0]])
    assert bvh._detect_scale(metres) == 1.0
    assert bvh._detect_scale(metres * 100) == 0.01
    assert bvh._detect_scale(metres / bvh.CMU_UNIT) == pytest.approx(bvh.CMU_UNIT)


def test_bundled_excerpt_maps_to_kinect_joints() -> None:
    m = bvh.load(EXCERPT)
    xyz = bvh.kinect_joints(m)
    assert xyz.shape == (len(m.xyz), 25, 3)
    assert m.dt == pytest.approx(1 / 60, rel=1e-3)
    L = np.linalg.norm(xyz[:, TOPO.bone_child] - xyz[:, TOPO.bone_parent], axis=-1)
    assert np.all(L.std(axis=0) < 0.01)  # rigid bones
    thigh = L[0, TOPO.bones_by_name().index(("HipLeft", "KneeLeft"))]
    assert 0.35 < thigh < 0.5  # metres, a human thigh
    head = xyz[:, TOPO.index["Head"], 1] - xyz[:, TOPO.index["SpineBase"], 1]
    assert np.all(head > 0.3)  # y is up


@pytest.mark.skipif(SHARED is None, reason="no shared data")
def test_shared_cmu_files_map_both_namings() -> None:
    assert SHARED is not None
    for name in ("cmu_01_01.bvh", "cmu_scaled_131_01.bvh"):
        m = bvh.load(SHARED / "mocap" / "cmu_bvh" / name)
        xyz = bvh.kinect_joints(m)
        L = np.linalg.norm(xyz[0, TOPO.bone_child] - xyz[0, TOPO.bone_parent], axis=-1)
        assert np.all(L > 0.02) and np.all(L < 0.5)


# -- the simulated Kinect -------------------------------------------------------------------------
def test_simulation_is_deterministic_and_well_formed() -> None:
    a, b, c = _clip(seed=3), _clip(seed=3), _clip(seed=4)
    assert [r.to_json() for r in a.records] == [r.to_json() for r in b.records]
    assert [r.payload for r in a.records] != [r.payload for r in c.records]
    arrival = np.array([r.t for r in a.records])
    frames = [frame.parse(r.payload) for r in a.records]
    capture = np.array([f.t for f in frames])
    assert np.all(np.diff(arrival) > 0) and np.all(arrival > capture)  # in order, after capture
    np.testing.assert_allclose(capture * 30, np.round(capture * 30), atol=1e-3)  # 30 Hz capture
    rate = (len(frames) - 1) / (arrival[-1] - arrival[0])
    assert 18.0 < rate < 21.0  # sent at 20 Hz
    states = np.stack([f.bodies[0].state for f in frames])
    assert (states == frame.I).any() and (states == frame.N).any()
    assert (states == frame.T).mean() > 0.6


def test_simulated_noise_and_bias_look_like_a_kinect() -> None:
    clip = _clip(seconds=8.0, seed=5, azimuth=0.0)
    frames = [frame.parse(r.payload) for r in clip.records]
    xyz = np.stack([f.bodies[0].xyz for f in frames])
    st = np.stack([f.bodies[0].state for f in frames])
    L = np.linalg.norm(xyz[:, TOPO.bone_child] - xyz[:, TOPO.bone_parent], axis=-1)
    limbs = [TOPO.bones_by_name().index(b) for b in (("ShoulderLeft", "ElbowLeft"),
                                                     ("ElbowRight", "WristRight"),
                                                     ("HipLeft", "KneeLeft"),
                                                     ("KneeRight", "AnkleRight"))]
    ok = (st[:, TOPO.bone_child] == frame.T) & (st[:, TOPO.bone_parent] == frame.T)
    cv = [L[ok[:, b], b].std() / L[ok[:, b], b].mean() for b in limbs]
    assert 0.02 < np.mean(cv) < 0.09  # "several per cent", as real Kinect v2 limbs (4–7 %)
    err = np.linalg.norm(xyz - clip.truth.at(np.array([f.t for f in frames])), axis=-1)
    assert 0.005 < np.median(err[st == frame.T]) < 0.05


def test_truth_interpolates_and_reports_states() -> None:
    clip = _clip()
    t = clip.truth
    mid = 0.5 * (t.t[10] + t.t[11])
    np.testing.assert_allclose(t.at(np.array([mid]))[0], 0.5 * (t.xyz[10] + t.xyz[11]))
    s = t.state_at(np.array([t.tc[5] + 1e-6]))
    np.testing.assert_array_equal(s[0], t.state[5])


# -- baselines against hand-computed values -------------------------------------------------------
def test_holt_matches_hand_computed_values() -> None:
    p = baselines.HoltParams()  # 0.25 / 0.25 / 0.25, jitter 0.03 m, max deviation 0.05 m
    s = baselines.HoltState.empty(1)
    tracked = np.array([frame.T], dtype=np.int8)
    outs = []
    for x in (1.0, 1.02, 1.05, 1.10):
        s, out = baselines.holt_update(s, np.array([[x, 0.0, 2.0]]), tracked, p)
        outs.append(out[0, 0])
    # frame 1: f = 1, b = 0, out = 1
    # frame 2: f = (1.02 + 1)/2 = 1.01, b = 0.25 (1.01 − 1) = 0.0025, out = 1.01 + 0.000625
    # frame 3: |1.05 − 1.01| = 0.04 > 0.03: no jitter blend; f = 0.75·1.05 + 0.25·(1.01 + 0.0025)
    #          = 1.040625, b = 0.25 (1.040625 − 1.01) + 0.75·0.0025 = 0.00953125,
    #          out = f + 0.25 b = 1.0430078125
    # frame 4: |1.10 − 1.040625| = 0.059375 > 0.03; f = 0.75·1.1 + 0.25·(1.040625 + 0.00953125)
    #          = 1.087539…, b = 0.25 (f − 1.040625) + 0.75 b′, out = f + 0.25 b (within 0.05)
    f4 = 0.75 * 1.1 + 0.25 * (1.040625 + 0.00953125)
    b4 = 0.25 * (f4 - 1.040625) + 0.75 * 0.00953125
    np.testing.assert_allclose(outs, [1.0, 1.010625, 1.0430078125, f4 + 0.25 * b4], atol=1e-12)


def test_holt_jitter_radius_and_max_deviation() -> None:
    p = baselines.HoltParams()
    tracked = np.array([frame.T], dtype=np.int8)
    s = baselines.HoltState.empty(1)
    for x in (1.0, 1.0, 1.0):
        s, _ = baselines.holt_update(s, np.array([[x, 0.0, 2.0]]), tracked, p)
    # a 1 cm step is inside the 3 cm jitter radius: blended by 1/3 before the smoothing
    s1, out = baselines.holt_update(s, np.array([[1.01, 0.0, 2.0]]), tracked, p)
    f = (1.01 / 3 + 1.0 * 2 / 3) * 0.75 + 1.0 * 0.25
    assert s1.filtered[0, 0] == pytest.approx(f)
    # an inferred joint doubles the radii: a 5 cm step is still blended (radius 6 cm)
    s2, _ = baselines.holt_update(s, np.array([[1.05, 0.0, 2.0]]),
                                  np.array([frame.I], dtype=np.int8), p)
    assert s2.filtered[0, 0] == pytest.approx((1.05 * 5 / 6 + 1.0 / 6) * 0.75 + 0.25)
    # a far jump is capped to the max deviation from the raw position
    big = baselines.HoltParams(prediction=20.0)
    _, out = baselines.holt_update(s1, np.array([[1.3, 0.0, 2.0]]), tracked, big)
    assert abs(out[0, 0] - 1.3) == pytest.approx(0.05)


def test_one_euro_matches_hand_computed_values() -> None:
    p = baselines.OneEuroParams()  # min cutoff 1 Hz, beta 0, derivative cutoff 1 Hz
    s = baselines.one_euro_update(None, np.array([[0.0, 0.0, 0.0]]), 0.0, p)
    s = baselines.one_euro_update(s, np.array([[1.0, 0.0, 0.0]]), 0.1, p)
    tau = 1.0 / (2 * math.pi)
    alpha = 1.0 / (1.0 + tau / 0.1)  # ≈ 0.3858
    assert s.x[0, 0] == pytest.approx(alpha * 1.0)
    assert s.dx[0, 0] == pytest.approx(alpha * 10.0)  # dx = (1 − 0)/0.1, low-passed
    beta = baselines.OneEuroParams(beta=1.0)
    s2 = baselines.one_euro_update(None, np.zeros((1, 3)), 0.0, beta)
    s2 = baselines.one_euro_update(s2, np.array([[1.0, 0.0, 0.0]]), 0.1, beta)
    a2 = 1.0 / (1.0 + 1.0 / (2 * math.pi * (1.0 + alpha * 10.0)) / 0.1)
    assert s2.x[0, 0] == pytest.approx(a2)  # cutoff 1 + β|dx̂| Hz


def test_baseline_runner_matches_clean_run_on_the_same_grid() -> None:
    clip = _clip(seconds=3.0)
    cfg = config.Config()
    ours = list(baselines.run(clip.records, cfg, lambda topo: SensorPipeline(cfg.pipeline, topo)))
    ref = list(clean.run(clip.records, cfg))
    assert [r.to_json() for r in ours] == [r.to_json() for r in ref]
    hold = list(baselines.run(clip.records, cfg, baselines.makers(cfg)["hold"]))
    assert [r.t for r in hold] == [r.t for r in ref]


# -- metrics --------------------------------------------------------------------------------------
def test_metrics_on_known_tracks() -> None:
    n, J = 120, 25
    tau = np.arange(n) / 60.0
    base = np.random.default_rng(0).normal(size=(J, 3))
    xyz = base[None] + np.array([0.5, 0.0, 0.0])[None, None] * tau[:, None, None]  # 0.5 m/s
    tr = metrics.Track(tau, tau - 0.01, xyz, np.full((n, J), frame.T, np.int8), n, 0,
                       (0.0, tau[-1]))
    s = metrics.stream(tr)
    assert s["jitter_mm"] == pytest.approx(0.0, abs=1e-9)
    assert s["bone_pct"] == pytest.approx(0.0, abs=1e-9)
    assert s["age_ms"] == pytest.approx(10.0)
    assert s["rate_hz"] == pytest.approx(60.0)
    assert s["max_gap_ms"] == pytest.approx(1000 / 60)
    assert s["jumps_per_min"] == 0.0
    jumpy = xyz.copy()
    jumpy[50, 7] += 0.5
    assert metrics.jumps(metrics.Track(tau, tau, jumpy, tr.state, n, 0, (0, 1))) > 0


def test_error_against_truth_is_zero_for_the_truth_itself() -> None:
    clip = _clip(seconds=2.0)
    tau = np.arange(clip.truth.t[0], clip.truth.t[-1], 1 / 60)
    xyz = clip.truth.at(tau)
    tr = metrics.Track(tau, tau, xyz, np.full(xyz.shape[:2], frame.T, np.int8), len(tau), 0,
                       (tau[0], tau[-1]))
    m = metrics.with_truth(tr, clip.truth)
    assert m["err_mm"] == pytest.approx(0.0, abs=1e-9)
    assert m["bone_pct"] < 0.1


def test_report_renders_tables(tmp_path: Path) -> None:
    specs = {"tuning": [report.ClipSpec(EXCERPT, 1, simulate.Scene(), 0.0, 3.0)]}
    ev = report.evaluate(specs, config.Config())
    text = report.render(ev)
    assert "| edge |" in text and "| holt |" in text and "| edge --smooth |" in text
    assert set(ev.sets["tuning"]) == set(methods.METHODS)


def test_eval_command_quick_without_shared_data(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EDGE_SHARED_DATA", str(tmp_path / "none"))
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["eval", "--quick", "--bvh", str(EXCERPT), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "| edge |" in r.output and "Real Kinect v2" in r.output  # bundled recordings
    assert "Over the family (7 settings)" in r.output  # the quick family, on the excerpt
    assert (out / "report.md").exists()
    for png in ("error_over_time.png", "trajectory.png", "skeletons.png"):
        assert 5_000 < (out / png).stat().st_size < 200_000


def test_learn_lengths_takes_a_median_then_a_slow_clipped_average() -> None:
    from edge.core import correct

    W = 5
    L, n = np.zeros((1, 2)), np.zeros((1, 2))
    first = np.full((1, 2, W), np.inf)
    use = np.array([[True, False]])
    for sample in (0.30, 0.90, 0.31, 0.29, 0.30):  # a glitch among five samples
        L, n = correct.learn_lengths(L, n, first, np.array([[sample, 9.0]]), use, 0.1)
    assert L[0, 0] == pytest.approx(0.30) and n[0, 0] == 5
    assert L[0, 1] == 0.0 and n[0, 1] == 0  # never seen: not learned
    for _ in range(40):  # far past the buffer, with a bone still unseen
        L, n = correct.learn_lengths(L, n, first, np.array([[0.5, 9.0]]), use, 0.1)
    assert 0.30 < L[0, 0] < 0.5
    L2, _ = correct.learn_lengths(L, n, first, np.array([[5.0, 9.0]]), use, 0.1)
    assert L2[0, 0] - L[0, 0] == pytest.approx(0.1 * 0.2 * L[0, 0])  # the pull is clipped
