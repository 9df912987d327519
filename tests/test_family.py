"""The simulator family: deterministic, and each effect present at the size it was asked for."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from edge import config
from edge.cli import cli
from edge.core import frame, topology
from edge.core.frame import I, N, T
from edge.eval import effects, family, suite

TOPO = topology.get()
IX = TOPO.index
# nothing but what a test switches on
BARE = family.Model(across=0.0, ratio=1.0, bias=0.0, occlusion=False, fov=False, spike_p=0.0)


def _scene(model: family.Model, view: family.View | None = None, seed: int = 7,
           seconds: float = 4.0, start: float = 0.5) -> family.Scene:
    s = family.Setting("t", family.Take(family.EXCERPT, start, seconds),
                       view or family.View(), model, seed)
    return family.make(s)


def _frames(scene: family.Scene) -> list[frame.Frame]:
    return [frame.parse(r.payload) for r in scene.records]


def test_family_is_deterministic_and_seeded() -> None:
    s = family.family(quick=True)
    assert [x.name for x in s] == list(family.QUICK)
    assert family.family(quick=True) == s
    a, b = family.make(s[-1]), family.make(s[-1])
    assert [r.to_json() for r in a.records] == [r.to_json() for r in b.records]
    c = family.make(dataclasses.replace(s[-1], seed=s[-1].seed + 1))
    assert [r.payload for r in a.records] != [r.payload for r in c.records]
    full = family.family(data=None)
    assert len(full) == len(family._named()) + 6
    assert len({x.name for x in full}) == len(full)


def test_white_noise_across_and_along_the_ray() -> None:
    sc = _scene(dataclasses.replace(BARE, across=0.008, ratio=1.8))
    e = sc.raw - sc.capture
    u = effects.rays(sc.capture)
    along = np.einsum("cjd,cjd->cj", e, u)
    across = e - along[..., None] * u
    assert along.std() == pytest.approx(0.008 * 1.8, rel=0.06)
    assert math.sqrt((across**2).sum(-1).mean() / 2) == pytest.approx(0.008, rel=0.06)
    lag1 = np.mean(along[1:] * along[:-1]) / np.mean(along**2)
    assert abs(lag1) < 0.1  # white


def test_correlated_noise_has_its_correlation_time() -> None:
    tau = 0.3
    sc = _scene(dataclasses.replace(BARE, corr=0.006, corr_tau=tau, ratio=1.5))
    e = sc.raw - sc.capture
    lag1 = float(np.mean(e[1:] * e[:-1]) / np.mean(e**2))
    assert lag1 == pytest.approx(math.exp(-1 / 30 / tau), abs=0.05)
    along = np.einsum("cjd,cjd->cj", e, effects.rays(sc.capture))
    assert along.std() == pytest.approx(0.009, rel=0.3)  # few independent samples


def test_bias_drifts_slowly_at_its_size() -> None:
    sc = _scene(dataclasses.replace(BARE, bias=0.015, bias_tau=5.0), seconds=7.0)
    e = sc.raw - sc.capture
    rms = float(np.sqrt((e**2).mean()))
    assert 0.5 * 0.015 < rms < 1.5 * 0.015
    step = np.abs(np.diff(e, axis=0)).mean()
    assert step < 0.02 * rms * 3  # smooth: frame-to-frame change is tiny


def test_scale_drift_changes_every_bone_together() -> None:
    sc = _scene(dataclasses.replace(BARE, scale=0.03, scale_tau=3.0), seconds=7.0)
    L = np.linalg.norm(sc.raw[:, TOPO.bone_child] - sc.raw[:, TOPO.bone_parent], axis=-1)
    L0 = np.linalg.norm(sc.capture[:, TOPO.bone_child] - sc.capture[:, TOPO.bone_parent],
                        axis=-1)
    ratio = L / L0
    np.testing.assert_allclose(ratio, ratio[:, :1].repeat(ratio.shape[1], 1), atol=1e-9)
    assert 0.01 < float(np.std(ratio[:, 0] - 1) + abs(np.mean(ratio[:, 0] - 1))) < 0.1


def test_outliers_jump_snap_and_swap() -> None:
    model = dataclasses.replace(BARE, jump_rate=3.0, snap_rate=1.0, swap_rate=1.0)
    sc = _scene(model, seed=11)
    f = sc.flags
    assert f["jump"].any() and f["snap"].any() and f["swap"].any()
    d = np.linalg.norm(sc.raw - sc.capture, axis=-1)
    clean = ~(f["jump"] | f["snap"] | f["swap"])
    assert np.all(d[clean] < 1e-9)
    only_jump = f["jump"] & ~f["snap"] & ~f["swap"]
    assert np.all(d[only_jump] >= 0.15)
    assert sum(f["jump"][k].sum() for k in range(len(d))) == f["jump"].sum()  # one frame each
    # a swapped arm sits where the other arm truly is
    arms = family._LIMBS["arms"]
    other = f["snap"] | f["jump"]
    k = np.flatnonzero(f["swap"][:, IX["ElbowLeft"]] & ~other[:, IX["ElbowLeft"]]
                       & ~other[:, IX["ElbowRight"]])
    assert len(k)
    np.testing.assert_allclose(sc.raw[k, IX[arms[0][1]]], sc.capture[k, IX[arms[1][1]]],
                               atol=1e-9)
    # snaps last several frames and stay reported as tracked
    runs = effects.runs(f["snap"])
    assert runs.max() >= 3
    assert np.all(sc.truth.state[f["snap"]] == T)


def test_side_on_hides_the_far_limbs() -> None:
    sc = _scene(dataclasses.replace(BARE, across=0.004, occlusion=True),
                family.View(azimuth=90.0, turn=0.0, travel=0.0), start=3.0)
    st = sc.truth.state
    left = [IX[j] for j in ("ElbowLeft", "WristLeft", "KneeLeft", "AnkleLeft")]
    right = [IX[j] for j in ("ElbowRight", "WristRight", "KneeRight", "AnkleRight")]
    far, near = ((left, right) if sc.capture[:, left, 2].mean() > sc.capture[:, right, 2].mean()
                 else (right, left))
    hidden_far = (st[:, far] != T).mean()
    assert hidden_far > 0.15 and hidden_far > 3 * (st[:, near] != T).mean()
    assert (st == I).any() and (st == N).any()
    inferred = sc.flags["inferred"]
    # inferred positions are biased towards the camera, not just noisier
    e = sc.raw - sc.capture
    along = np.einsum("cjd,cjd->cj", e, effects.rays(sc.capture))
    assert along[inferred].mean() < -0.01
    assert abs(along[st == T].mean()) < 0.002


def test_limbs_leaving_the_view_are_inferred_at_its_border() -> None:
    view = family.View(distance=1.7, height=0.8, travel=0.0)
    sc = _scene(dataclasses.replace(BARE, across=0.003, fov=True), view)
    out = sc.flags["out_of_view"]
    assert out.mean() > 0.02
    assert np.all(sc.truth.state[out] != T)
    inferred = out & sc.flags["inferred"]
    assert inferred.any()
    assert np.all(effects.in_view(sc.raw[inferred] * [0.999, 0.999, 1.0]))


@pytest.mark.parametrize("rate", [15.0, 20.0, 30.0])
def test_send_rate_latency_and_clock(rate: float) -> None:
    model = dataclasses.replace(BARE, send_rate=rate, latency=0.02, jitter=0.003,
                                clock_offset=3600.5, clock_drift=1e-4)
    sc = _scene(model)
    arrival = np.array([r.t for r in sc.records])
    fr = _frames(sc)
    assert (len(arrival) - 1) / (sc.truth.tc[sc.sent[-1]] - sc.truth.tc[sc.sent[0]]) == \
        pytest.approx(rate, rel=0.04)
    delay = arrival - sc.truth.tc[sc.sent]
    assert np.all(delay >= 0.02) and np.median(delay) == pytest.approx(0.023, abs=0.003)
    assert np.all(np.diff(arrival) > 0)
    sensor = np.array([f.t for f in fr])
    np.testing.assert_allclose(sensor, 3600.5 + sc.truth.tc[sc.sent] * (1 + 1e-4), atol=2e-6)
    assert [f.seq for f in fr] == list(sc.sent)


def test_scene_files_are_valid_skel_that_edge_clean_accepts(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(cli, ["eval", "--quick", "--write-scenes", str(tmp_path)])
    assert res.exit_code == 0, res.output
    harsh = tmp_path / "single" / "harsh"
    truth = np.load(harsh / "truth.npz")
    assert truth["xyz"].shape[1:] == (25, 3) and truth["capture"].shape == truth["raw"].shape
    out = tmp_path / "out.jsonl"
    res = runner.invoke(cli, ["clean", str(harsh / "scene.jsonl"), str(out), "--rate", "60"])
    assert res.exit_code == 0, res.output
    assert "dropped: none; bad lines: 0" in res.output
    assert out.stat().st_size > 0


def test_suite_scores_every_method_with_ratios() -> None:
    s = family.Setting("short", family.Take(family.EXCERPT, 0.0, 2.0), family.View(),
                       family.TYPICAL, 3)
    res = suite.evaluate([s], config.Config(), methods=("hold", "holt", "paper", "edge"))
    row = res.rows["short"]
    best = min(row[m]["err_mm"] for m in ("hold", "holt", "paper"))
    assert row["edge"]["ratio_best"] == pytest.approx(row["edge"]["err_mm"] / best)
    assert min(row[m]["ratio_best"] for m in ("hold", "holt", "paper")) == pytest.approx(1.0)
    summ = suite.summary(res)
    assert summ["edge"]["err_mm"][0] == summ["edge"]["err_mm"][1] == row["edge"]["err_mm"]
    text = suite.render(res)
    assert "| edge |" in text and "short" in text
