"""Quality metrics of a corrected 60 Hz stream, with and without ground truth.

A method's output for one body is a ``Track``: display times ``tau (n,)`` (the records' times),
pose times ``t (n,)`` (the frames' ``t``), positions ``xyz (n,J,3)`` m and states ``(n,J)``.

With truth (simulation): the error of the frame shown at τ against the truth at τ (the
simulation's sensor and arrival clocks are one clock), over all joints, over the joints the
sensor tracked at τ, and over those it did not (inferred or not tracked); its 95th percentile.
Without truth too: jitter (mean norm of the second difference at the output rate), bone-length
variation (coefficient of variation of each bone over the stream, averaged over bones and its
worst bone), jumps (a joint moving more than ``JUMP`` m between two output frames, per minute),
age (τ minus the pose time), output rate, the longest gap, bad frames (missing or not finite).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge.core import frame, topology
from edge.core.frame import I, N, T
from edge.core.recording import Record
from edge.errors import FrameError
from edge.eval.simulate import Truth

Array = npt.NDArray[np.float64]

JUMP = 0.3  # m between two output frames (18 m/s at 60 Hz): no body part moves like that


@dataclass(frozen=True)
class Track:
    """One body through one method (see the module docstring)."""

    tau: Array
    t: Array
    xyz: Array
    state: npt.NDArray[np.int8]
    frames: int  # output frames seen, with or without this body
    bad: int  # frames that did not parse, or lacked the body, or had non-finite values
    span: tuple[float, float]  # first and last output time, s


def track(records: Iterable[Record], body: str = "1", topo_name: str = "kinect_v2") -> Track:
    """Collect one body's frames from corrected records (frames without it count as bad)."""
    J = topology.get(topo_name).n_joints
    tau, t, xyz, st = [], [], [], []
    frames = bad = 0
    first = last = 0.0
    for rec in records:
        frames += 1
        first = rec.t if frames == 1 else first
        last = rec.t
        try:
            fr = frame.parse(rec.payload, max_bodies=64)
        except FrameError:
            bad += 1
            continue
        found = next((b for b in fr.bodies if b.id == body and not b.lost), None)
        if found is None or found.xyz is None or found.state is None:
            if not any(b.id == body for b in fr.bodies):
                bad += 1
            continue
        if not np.all(np.isfinite(found.xyz)):
            bad += 1
            continue
        tau.append(rec.t)
        t.append(fr.t)
        xyz.append(found.xyz)
        st.append(found.state)
    if not xyz:
        return Track(np.zeros(0), np.zeros(0), np.zeros((0, J, 3)), np.zeros((0, J), np.int8),
                     frames, bad, (first, last))
    return Track(np.array(tau), np.array(t), np.stack(xyz), np.stack(st), frames, bad,
                 (first, last))


def jitter(tr: Track, rate: float = 60.0) -> float:
    """Mean ‖x[k+1] − 2 x[k] + x[k−1]‖ over joints and consecutive grid frames, m."""
    if len(tr.tau) < 3:
        return float("nan")
    step = np.diff(tr.tau)
    ok = (np.abs(step[1:] - 1.0 / rate) < 0.25 / rate) & (np.abs(step[:-1] - 1.0 / rate)
                                                          < 0.25 / rate)
    d2 = tr.xyz[2:] - 2.0 * tr.xyz[1:-1] + tr.xyz[:-2]
    return float(np.linalg.norm(d2[ok], axis=-1).mean()) if ok.any() else float("nan")


def bone_variation(xyz: Array, topo_name: str = "kinect_v2") -> tuple[float, float]:
    """(mean over bones, worst bone) of std/mean of each bone's length over the frames."""
    topo = topology.get(topo_name)
    if len(xyz) < 2:
        return float("nan"), float("nan")
    L = np.linalg.norm(xyz[:, topo.bone_child] - xyz[:, topo.bone_parent], axis=-1)
    cv = L.std(axis=0) / np.maximum(L.mean(axis=0), 1e-9)
    return float(cv.mean()), float(cv.max())


def jumps(tr: Track) -> float:
    """Joint moves of more than ``JUMP`` m between two consecutive output frames, per minute."""
    if len(tr.tau) < 2:
        return 0.0
    step = np.linalg.norm(np.diff(tr.xyz, axis=0), axis=-1)
    minutes = max(tr.tau[-1] - tr.tau[0], 1e-9) / 60.0
    return float((step > JUMP).sum() / minutes)


def stream(tr: Track, rate: float = 60.0) -> dict[str, float]:
    """The metrics that need no truth."""
    gaps = np.diff(tr.tau) if len(tr.tau) > 1 else np.zeros(1)
    span = max(tr.tau[-1] - tr.tau[0], 1e-9) if len(tr.tau) > 1 else float("nan")
    bone, worst = bone_variation(tr.xyz)
    return {
        "jitter_mm": 1e3 * jitter(tr, rate),
        "bone_pct": 100.0 * bone,
        "bone_worst_pct": 100.0 * worst,
        "jumps_per_min": jumps(tr),
        "age_ms": 1e3 * float(np.mean(tr.tau - tr.t)) if len(tr.t) else float("nan"),
        "rate_hz": (len(tr.tau) - 1) / span,
        "max_gap_ms": 1e3 * float(gaps.max()),
        "bad": float(tr.bad),
    }


def errors(tr: Track, truth: Truth) -> tuple[Array, npt.NDArray[np.int8]]:
    """Per frame and joint: error against the truth at τ (n,J) m (NaN outside the truth), and
    the state (n,J) the sensor gave that joint in its newest capture at τ."""
    inside = (tr.tau >= truth.t[0]) & (tr.tau <= truth.t[-1])
    err = np.full(tr.xyz.shape[:2], np.nan)
    seen = np.full(tr.xyz.shape[:2], T, dtype=np.int8)
    if inside.any():
        tau = tr.tau[inside]
        err[inside] = np.linalg.norm(tr.xyz[inside] - truth.at(tau), axis=-1)
        seen[inside] = truth.state_at(tau)
    return err, seen


def with_truth(tr: Track, truth: Truth, rate: float = 60.0) -> dict[str, float]:
    """All metrics for a simulated clip: ``stream`` plus the errors at display time (mm)."""
    err, state = errors(tr, truth)
    ok = np.isfinite(err)

    def mean_mm(mask: npt.NDArray[np.bool_]) -> float:
        return 1e3 * float(err[mask].mean()) if mask.any() else float("nan")

    out = {
        "err_mm": mean_mm(ok),
        "p95_mm": 1e3 * float(np.percentile(err[ok], 95)),
        "tracked_mm": mean_mm(ok & (state == T)),
        "hidden_mm": mean_mm(ok & (state != T)),
        "inferred_mm": mean_mm(ok & (state == I)),
        "untracked_mm": mean_mm(ok & (state == N)),
    }
    out.update(stream(tr, rate))
    return out


def raw_track(records: Iterable[Record], body: str = "1") -> Track:
    """The raw frames themselves as a Track (τ = arrival), for raw bone-length statistics."""
    return track(records, body)
