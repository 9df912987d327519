"""Regression: on a real Kinect v2 recording, thinned as the paper's link sends it, edge shows
frames closer to the withheld ones than sample-and-hold does (edge.eval.withheld)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from edge import config
from edge.core import frame
from edge.eval import methods, withheld

DATA = Path(__file__).parent / "data"
BUNDLED = Path(__file__).parents[1] / "edge" / "data"


def _judge(path: Path, rate: float) -> dict[str, dict[str, float]]:
    run = methods.runners(config.Config())
    cap = withheld.load(path)
    return withheld.judge(cap, rate, {m: run[m] for m in ("hold", "edge")}, references=False)


@pytest.mark.parametrize("rate", [20.0, 15.0])
def test_edge_beats_sample_and_hold_on_withheld_frames(rate: float) -> None:
    r = _judge(DATA / "Ges01_wavehand.csv", rate)
    assert r["edge"]["err_mm"] < 0.9 * r["hold"]["err_mm"]
    assert r["edge"]["bias_max_mm"] < 10.0 + r["hold"]["bias_max_mm"]


def test_edge_beats_sample_and_hold_on_another_bundled_recording() -> None:
    r = _judge(BUNDLED / "Ges05_demopoint.csv", 20.0)
    assert r["edge"]["err_mm"] < r["hold"]["err_mm"]


def test_thinning_withholds_one_frame_in_three_at_20_hz() -> None:
    cap = withheld.load(DATA / "Ges01_wavehand.csv")
    th = withheld.thin(cap, 20.0, seed=3)
    n = len(cap.frames)
    assert abs(len(th.withheld) - n / 3) < 0.05 * n
    delays = np.array([r.t - f.t for r, f in zip(th.sent, th.sent_frames, strict=True)])
    assert delays.min() >= 0.010 and delays.max() <= 0.025
    sent_t = {f.t for f in th.sent_frames}
    assert not sent_t & {f.t for f in th.withheld}
    assert withheld.thin(cap, 20.0, seed=3).sent == th.sent  # seeded


def test_interpolated_output_scores_zero_against_itself() -> None:
    cap = withheld.load(DATA / "Ges01_wavehand.csv")
    refs = withheld._refs(cap.frames[10:40])
    out = withheld.Output(np.array([f.t for f in cap.frames]),
                          np.stack([f.bodies[0].xyz for f in cap.frames]))  # type: ignore[misc]
    s = withheld.score({"0": out}, refs)
    assert s["err_mm"] < 1e-9 and abs(s["shift_ms"]) < 1e-6 and s["bias_max_mm"] < 1e-9


def test_the_linear_oracle_averages_white_noise_and_never_loses_to_hold() -> None:
    """``oracle``: on a body standing still with white noise the best fixed linear predictor
    averages its past frames (√(1 + 1/9) σ against hold's √2 σ); on a real recording it is
    never worse than sample-and-hold, which is one of the predictors it chooses from."""
    rng = np.random.default_rng(5)
    rest = withheld.load(DATA / "Ges01_wavehand.csv").frames[0].bodies[0]
    assert rest.xyz is not None and rest.state is not None
    frames = [frame.Frame(k + 1, k / 30.0, (frame.Body("1", rest.xyz + rng.normal(
        0.0, 0.01, rest.xyz.shape), np.full(len(rest.state), frame.T, np.int8)),))
        for k in range(300)]
    r = withheld.judge(withheld.Capture("still", frames), 20.0,
                       {"hold": methods.runners(config.Config())["hold"]})
    assert r["oracle"]["err_mm"] < 0.8 * r["hold"]["err_mm"], r
    real = withheld.judge(withheld.load(DATA / "Ges01_wavehand.csv"), 15.0,
                          {"hold": methods.runners(config.Config())["hold"]})
    assert real["oracle"]["err_mm"] < real["hold"]["err_mm"]
    assert real["interp"]["err_mm"] < real["oracle"]["err_mm"]  # it sees the future
