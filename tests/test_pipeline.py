"""The correction pipeline: steady output, bodies that leave, bad order, proportions, estimates."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from edge import config, importers
from edge.core import clean, correct, frame, topology
from edge.core.pipeline import SensorPipeline

DATA = Path(__file__).parent / "data"
TOPO = topology.get()


def laban_frames() -> list[tuple[frame.Frame, float]]:
    recs = list(importers.laban(DATA / "Ges01_wavehand.csv"))
    return [(frame.parse(r.payload), r.t) for r in recs]


def run_grid(pipe: SensorPipeline, items: list[tuple[frame.Frame, float]], rate: float = 60.0
             ) -> list[tuple[float, frame.Frame]]:
    out = []
    start = items[0][1]
    k = 0
    for fr, arrival in items:
        while start + k / rate < arrival:
            o = pipe.tick(start + k / rate)
            if o is not None:
                out.append((start + k / rate, o))
            k += 1
        pipe.push(fr, arrival)
    return out


@pytest.mark.parametrize("method", ["edge", "paper"])
def test_steady_output_and_no_nan(method: str) -> None:
    cfg = dataclasses.replace(config.Pipeline(), method=method)
    out = run_grid(SensorPipeline(cfg, TOPO), laban_frames())
    times = np.array([t for t, _ in out])
    assert np.diff(times).max() < 0.025
    assert len(out) > 250
    for _, o in out:
        for b in o.bodies:
            assert b.xyz is not None and np.isfinite(b.xyz).all()
    seqs = [o.seq for _, o in out]
    assert seqs == list(range(1, len(out) + 1))
    assert int(out[-1][1].extra["src"]) > 100


def _bone_cv(frames: list[frame.Frame]) -> float:
    xyz = np.stack([b.xyz for f in frames for b in f.bodies if b.xyz is not None])
    lengths = correct.lengths(correct.bone_vectors(xyz, TOPO))
    return float(np.mean(lengths.std(axis=0) / lengths.mean(axis=0)))


def test_edge_holds_bone_lengths_far_tighter_than_the_input_when_the_fit_may() -> None:
    # bone_fit lets the length fit move tracked joints (by up to that many σ of their noise)
    items = laban_frames()
    cfg = dataclasses.replace(config.Pipeline(), bone_fit=100.0)
    out = run_grid(SensorPipeline(cfg, TOPO), items)
    raw_cv = _bone_cv([f for f, _ in items])
    out_cv = _bone_cv([o for _, o in out[30:]])
    assert out_cv < 0.015
    assert out_cv < raw_cv / 3


def test_by_default_tracked_joints_keep_the_sensors_proportions() -> None:
    # the default fit moves only joints the sensor did not track: bones between tracked
    # joints vary as the sensor's do (issue 12: tracked joints stay at their measurements)
    items = laban_frames()
    out = run_grid(SensorPipeline(config.Pipeline(), TOPO), items)
    raw_cv = _bone_cv([f for f, _ in items])
    out_cv = _bone_cv([o for _, o in out[30:]])
    assert 0.5 * raw_cv < out_cv < 1.25 * raw_cv


def test_body_times_out_as_lost_once_then_returns() -> None:
    items = laban_frames()[:20]
    pipe = SensorPipeline(config.Pipeline(), TOPO)
    for fr, arrival in items:
        pipe.push(fr, arrival)
    last = items[-1][1]
    assert pipe.tick(last + 0.1) is not None
    lost = pipe.tick(last + 0.6)
    assert lost is not None and [b.lost for b in lost.bodies] == [True]
    assert pipe.tick(last + 0.62) is None
    fr, _ = items[0]
    again = frame.Frame(10_000, items[-1][0].t + 1.0, fr.bodies)
    assert pipe.push(again, last + 1.0) is None
    back = pipe.tick(last + 1.01)
    assert back is not None and not back.bodies[0].lost


def test_explicit_lost_and_duplicate_and_stale() -> None:
    items = laban_frames()[:5]
    pipe = SensorPipeline(config.Pipeline(), TOPO)
    for fr, arrival in items[:3]:
        assert pipe.push(fr, arrival) is None
    assert pipe.push(items[2][0], items[2][1] + 0.001) == "duplicate"
    assert pipe.push(items[1][0], items[2][1] + 0.002) == "stale"
    gone = frame.Frame(99, items[3][0].t, (frame.Body("0"),))
    assert pipe.push(gone, items[3][1]) is None
    out = pipe.tick(items[3][1])
    assert out is not None and out.bodies[0].lost and pipe.active == 0


def test_clock_jump_restarts_filters_without_a_glitch() -> None:
    items = laban_frames()[:40]
    pipe = SensorPipeline(config.Pipeline(), TOPO)
    for fr, arrival in items[:20]:
        pipe.push(fr, arrival)
    for fr, arrival in items[20:]:  # the sensor clock steps back by an hour
        pipe.push(frame.Frame(fr.seq, fr.t - 3600.0, fr.bodies), arrival)
    out = pipe.tick(items[-1][1] + 0.01)
    assert out is not None
    body = out.bodies[0]
    raw = items[-1][0].bodies[0]
    assert body.xyz is not None and raw.xyz is not None
    assert np.abs(body.xyz - raw.xyz).max() < 0.1


def test_more_people_than_slots_evicts_the_longest_silent() -> None:
    cfg = dataclasses.replace(config.Pipeline(), max_bodies=2)
    pipe = SensorPipeline(cfg, TOPO)
    base = laban_frames()[0][0].bodies[0]
    for i, bid in enumerate(["a", "b", "c"]):
        pipe.push(frame.Frame(i, i * 0.03, (frame.Body(bid, base.xyz, base.state),)), i * 0.03)
    out = pipe.tick(0.07)
    assert out is not None
    assert sorted((b.id, b.lost) for b in out.bodies) == [("a", True), ("b", False),
                                                           ("c", False)]


def _occluded(items: list[tuple[frame.Frame, float]], joints: list[str], start: int
              ) -> list[tuple[frame.Frame, float]]:
    """Hide ``joints`` from frame ``start`` on, with garbage positions (as a Kinect does)."""
    idx = [TOPO.index[j] for j in joints]
    out = []
    for k, (fr, arrival) in enumerate(items):
        b = fr.bodies[0]
        assert b.xyz is not None and b.state is not None
        xyz, st = b.xyz.copy(), b.state.copy()
        if k >= start:
            xyz[idx] = xyz[TOPO.index["SpineMid"]]  # bunched up on the torso
            st[idx] = frame.N
        out.append((frame.Frame(fr.seq, fr.t, (frame.Body("0", xyz, st),)), arrival))
    return out


@pytest.mark.parametrize("method", ["edge", "paper"])
def test_hidden_joints_are_estimated_near_the_truth(method: str) -> None:
    items = laban_frames()[:60]
    hidden = ["WristLeft", "HandLeft", "HandTipLeft", "ThumbLeft"]
    occ = _occluded(items, hidden, 40)
    cfg = dataclasses.replace(config.Pipeline(), method=method)
    pipe = SensorPipeline(cfg, TOPO)
    for fr, arrival in occ:
        pipe.push(fr, arrival)
    out = pipe.tick(occ[-1][1])
    assert out is not None
    b, truth = out.bodies[0], items[-1][0].bodies[0]
    assert b.xyz is not None and b.state is not None and truth.xyz is not None
    idx = [TOPO.index[j] for j in hidden]
    assert set(b.state[idx].tolist()) == {frame.E}
    garbage = np.linalg.norm(occ[-1][0].bodies[0].xyz[idx] - truth.xyz[idx], axis=1).mean()
    err = np.linalg.norm(b.xyz[idx] - truth.xyz[idx], axis=1).mean()
    assert err < garbage / 2


def test_live_tuning_keeps_state_and_applies() -> None:
    items = laban_frames()[:30]
    pipe = SensorPipeline(config.Pipeline(), TOPO)
    for fr, arrival in items:
        pipe.push(fr, arrival)
    before = pipe.tick(items[-1][1])
    pipe.configure(dataclasses.replace(config.Pipeline(), process_noise=0.5))
    after = pipe.tick(items[-1][1] + 0.001)
    assert before is not None and after is not None
    assert pipe.active == 1 and after.seq == before.seq + 1


def test_clean_is_deterministic_and_sorted() -> None:
    recs = list(importers.laban(DATA / "Ges01_wavehand.csv"))
    a = [r.to_json() for r in clean.run(recs, config.Config())]
    b = [r.to_json() for r in clean.run(list(reversed(recs)), config.Config())]
    assert a == b and len(a) > 250


def test_never_poisoned_by_what_it_is_given() -> None:
    """Non-finite and absurd coordinates count as not tracked; a non-finite time is dropped;
    a huge step of the sensor clock restarts the filters; the output stays finite."""
    items = laban_frames()[:40]
    pipe = SensorPipeline(config.Pipeline(), TOPO)
    for k, (fr, arrival) in enumerate(items):
        b = fr.bodies[0]
        assert b.xyz is not None and b.state is not None
        xyz = b.xyz.copy()
        if k % 7 == 3:
            xyz[5] = np.nan
            xyz[9] = 1e308
            xyz[13, 2] = -np.inf
        pipe.push(frame.Frame(fr.seq, fr.t, (frame.Body("0", xyz, b.state),)), arrival)
        out = pipe.tick(arrival + 0.005)
        assert out is not None
        for body in out.bodies:
            assert body.xyz is not None and np.isfinite(body.xyz).all()
            assert np.abs(body.xyz).max() < 10.0
    last, arrival = items[-1]
    assert pipe.push(frame.Frame(10_000, float("inf"), last.bodies), arrival + 0.03) == "time"
    assert pipe.push(frame.Frame(10_001, 1e300, last.bodies), arrival + 0.06) is None
    out = pipe.tick(arrival + 0.07)
    assert out is not None and out.bodies[0].xyz is not None
    raw = last.bodies[0].xyz
    assert raw is not None
    assert np.abs(out.bodies[0].xyz - raw).max() < 0.1  # restarted at the new frame


def test_a_body_the_sensor_moves_as_a_whole_is_shown_where_it_says() -> None:
    """Two people merging make a Kinect put one id on the other person and back, a metre
    away, several times a second (NTU S017…A055). edge shows each place as the sensor gives
    it, at once, instead of dragging the body between them at the speed limit or carrying it
    past on a velocity learned from the jump; one joint that jumps does not do this."""
    items = laban_frames()[:60]
    pipe = SensorPipeline(config.Pipeline(), TOPO)
    shift = np.array([0.8, 0.0, 0.3])
    for k, (fr, arrival) in enumerate(items):
        b = fr.bodies[0]
        assert b.xyz is not None and b.state is not None
        xyz = b.xyz + shift if k in (40, 42, 43) else b.xyz.copy()
        if k == 30:
            xyz[7] += shift  # one hand glitches: the body is not started again
        pipe.push(frame.Frame(fr.seq, fr.t, (frame.Body("0", xyz, b.state),)), arrival)
        out = pipe.tick(arrival + 0.004)
        assert out is not None and out.bodies[0].xyz is not None
        shown = out.bodies[0].xyz
        off = np.linalg.norm(shown - xyz, axis=-1)
        if k == 30:
            others = np.delete(off, 7)
            assert np.median(others) < 0.03, np.median(others)  # the rest kept their track
            assert off[7] > 0.3  # the glitching hand was not taken at its word
        if k >= 40:  # each whole-body move, there and back, is shown in the next tick
            assert np.median(off) < 0.03, (k, np.median(off))
