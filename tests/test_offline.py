"""edge clean --smooth: the Rauch–Tung–Striebel smoother keeps the recording well formed and
brings it closer to the truth than the live output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from edge import config
from edge.cli import cli
from edge.core import clean, frame, offline, smooth
from edge.eval import metrics, report, simulate

DATA = Path(__file__).parent / "data"
EXCERPT = Path(__file__).parents[1] / "edge" / "data" / "cmu_01_01_8s.bvh.gz"


def test_rts_step_matches_the_matrix_smoother() -> None:
    rng = np.random.default_rng(1)
    n, q, r2 = 30, 2.0, 1e-3
    t = np.cumsum(rng.uniform(0.02, 0.07, n))
    z = np.cumsum(rng.normal(0, 0.05, (n, 1, 3)), axis=0)
    x, v, P = smooth.initial(z[0], np.full(1, r2))
    filt, pred = [(x, v, P)], [None]
    for k in range(1, n):
        x, v, P = smooth.predict(x, v, P, t[k] - t[k - 1], np.full(1, q))
        pred.append((x, v, P))
        y, S, _ = smooth.innovation(x, P, z[k], np.full(1, r2))
        x, v, P = smooth.update(x, v, P, y, S, np.ones(1, dtype=bool))
        filt.append((x, v, P))
    xs, vs, Ps = filt[-1]
    ours = [xs[0, 0]]
    for k in range(n - 2, -1, -1):
        p = pred[k + 1]
        assert p is not None
        xs, vs, Ps = smooth.rts(*filt[k], *p, t[k + 1] - t[k], xs, vs, Ps)
        ours.append(xs[0, 0])
    # the same with plain 2×2 matrices, one axis
    X, PP = np.array([z[0, 0, 0], 0.0]), np.diag([r2, 1.0])
    H = np.array([[1.0, 0.0]])
    XF, PF, XP, PPp, FF = [X], [PP], [X], [PP], [np.eye(2)]
    for k in range(1, n):
        dt = t[k] - t[k - 1]
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        Xp, Pp = F @ X, F @ PP @ F.T + Q
        K = Pp @ H.T / (H @ Pp @ H.T + r2)
        X, PP = Xp + (K * (z[k, 0, 0] - Xp[0])).ravel(), (np.eye(2) - K @ H) @ Pp
        XF.append(X), PF.append(PP), XP.append(Xp), PPp.append(Pp), FF.append(F)
    Xs, Pss = XF[-1], PF[-1]
    ref = [Xs[0]]
    for k in range(n - 2, -1, -1):
        C = PF[k] @ FF[k + 1].T @ np.linalg.inv(PPp[k + 1])
        Xs, Pss = XF[k] + C @ (Xs - XP[k + 1]), PF[k] + C @ (Pss - PPp[k + 1]) @ C.T
        ref.append(Xs[0])
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def _sim(seconds: float = 6.0, seed: int = 21) -> report.Clip:
    return report.simulate_clip(report.ClipSpec(EXCERPT, seed, simulate.Scene(azimuth=-30.0),
                                                0.0, seconds))


def test_smoothed_records_keep_times_headers_and_states() -> None:
    clip = _sim()
    cfg = config.Config()
    live = list(clean.run(clip.records, cfg))
    out = offline.smooth_records(live, cfg)
    assert [(r.t, r.topic) for r in out] == [(r.t, r.topic) for r in live]
    for a, b in zip(live, out, strict=True):
        fa, fb = frame.parse(a.payload), frame.parse(b.payload)
        assert (fa.seq, fa.t, fa.extra) == (fb.seq, fb.t, fb.extra)
        assert [x.id for x in fa.bodies] == [x.id for x in fb.bodies]
        for ba, bb in zip(fa.bodies, fb.bodies, strict=True):
            assert ba.lost == bb.lost
            if ba.state is not None and bb.xyz is not None:
                np.testing.assert_array_equal(ba.state, bb.state)
                assert np.isfinite(bb.xyz).all()


def test_smoothing_is_closer_to_the_truth_smoother_and_in_proportion() -> None:
    clip = _sim()
    cfg = config.Config()
    live = list(clean.run(clip.records, cfg))
    a = metrics.with_truth(metrics.track(live), clip.truth)
    b = metrics.with_truth(metrics.track(offline.smooth_records(live, cfg)), clip.truth)
    assert b["err_mm"] < a["err_mm"]
    assert b["jitter_mm"] < 0.5 * a["jitter_mm"]
    assert b["bone_pct"] < 0.5
    assert b["max_gap_ms"] < 25.0 and b["bad"] == 0


def test_raw_records_are_cleaned_first() -> None:
    clip = _sim(seconds=3.0)
    cfg = config.Config()
    direct = offline.smooth_records(list(clip.records), cfg)
    via = offline.smooth_records(list(clean.run(clip.records, cfg)), cfg)
    assert [r.to_json() for r in direct] == [r.to_json() for r in via]


def test_clean_smooth_command(tmp_path: Path) -> None:
    runner = CliRunner()
    raw, out = tmp_path / "raw.jsonl", tmp_path / "out.jsonl"
    r = runner.invoke(cli, ["import", "laban", str(DATA / "Ges01_wavehand.csv"), str(raw)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["clean", "--smooth", str(raw), str(out)])
    assert r.exit_code == 0, r.output
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) > 250
    times = np.array([x["t"] for x in lines])
    assert np.diff(times).max() < 0.025
    for x in lines:
        fr = frame.parse(x["payload"])
        for b in fr.bodies:
            assert b.lost or (b.xyz is not None and np.isfinite(b.xyz).all())


@pytest.mark.parametrize("n", [1, 2])
def test_short_tracks(n: int) -> None:
    cfg = config.Config()
    recs = list(clean.run(_sim(seconds=1.0).records, cfg))[:n]
    out = offline.smooth_records(recs, cfg)
    assert len(out) == n
