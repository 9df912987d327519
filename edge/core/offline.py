"""Offline cleanup for artists: a non-causal smoother for recordings (``edge clean --smooth``).

The live pipeline must show each frame before the next measurement arrives, so it predicts and
lags. A recording can look both ways: ``smooth_records`` runs a Rauch–Tung–Striebel smoother
(``smooth.rts``; a forward Kalman pass, then a backward pass) over each body's track of corrected
frames, per joint, on the same constant-velocity model and per-group process noise as the live
filter, then holds every bone at the length learned by the end of the track (a weighted fit that
moves each joint by its own uncertainty, ``edge.core.fit``).

Input is the corrected output of ``edge.core.clean.run`` (topics ``<corrected_prefix>/<sensor>``);
raw records (``<raw_prefix>/<sensor>``) are first run through it. The output keeps every record's
time, topic, header (``seq``, ``t``, ``src``) and joint states, and replaces only the positions: it
is well-formed SKEL/1 on the same 60 Hz grid. A track is a run of frames in which a body is
present, split where it is lost or the grid has a gap.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import clean, correct, fit, frame, smooth, topology
from edge.core.frame import E, F, I, N, T
from edge.core.recording import Record
from edge.core.topology import Topology
from edge.errors import FrameError

Array = npt.NDArray[np.float64]

SMOOTH_Q = 3.0  # m²/s³: white-acceleration density the smoother assumes (human motion)
TAIL = 0.25  # the held bone lengths: the mean over this last fraction of a track


def smooth_track(xyz: Array, state: npt.NDArray[np.int8], tau: Array, cfg: config.Pipeline,
                 topo: Topology) -> Array:
    """Smooth one body's track: ``xyz (n,J,3)`` m at times ``tau (n,)`` s, states ``(n,J)``.

    Forward Kalman filter with measurement noise ``smooth_noise`` (×2 inferred, ×4 estimated
    or not tracked) and process noise ``SMOOTH_Q`` per group, then the RTS backward pass; finally
    every bone is held at its mean length over the last ``TAIL`` of the track. Returns (n,J,3).
    """
    n, J = xyz.shape[:2]
    if n < 2:
        return xyz.copy()
    factor = np.array([getattr(cfg, f"{g}_noise") for g in topo.group])
    q = SMOOTH_Q * factor  # the motion prior of a recording, not the live filter's
    sigma = np.zeros(5)
    sigma[[T, F]] = cfg.smooth_noise
    sigma[I] = 2.0 * cfg.smooth_noise
    sigma[[E, N]] = 4.0 * cfg.smooth_noise
    r2 = sigma[state] ** 2  # (n,J)
    xf, vf, Pf = np.empty_like(xyz), np.empty_like(xyz), np.empty((n, J, 3))
    xp, vp, Pp = np.empty_like(xyz), np.empty_like(xyz), np.empty((n, J, 3))
    x, v, P = smooth.initial(xyz[0], r2[0])
    xf[0], vf[0], Pf[0] = x, v, P
    use = np.ones(J, dtype=bool)
    for k in range(1, n):
        dt = max(float(tau[k] - tau[k - 1]), 1e-4)
        x, v, P = smooth.predict(x, v, P, dt, q)
        xp[k], vp[k], Pp[k] = x, v, P
        y, S, _ = smooth.innovation(x, P, xyz[k], r2[k])
        x, v, P = smooth.update(x, v, P, y, S, use)
        xf[k], vf[k], Pf[k] = x, v, P
    out = np.empty_like(xyz)
    var = np.empty((n, J))
    x, v, P = xf[-1], vf[-1], Pf[-1]
    out[-1], var[-1] = x, P[..., 0]
    for k in range(n - 2, -1, -1):
        dt = max(float(tau[k + 1] - tau[k]), 1e-4)
        x, v, P = smooth.rts(xf[k], vf[k], Pf[k], xp[k + 1], vp[k + 1], Pp[k + 1], dt, x, v, P)
        out[k], var[k] = x, P[..., 0]
    tb = correct.tables(topo)
    tail = out[-max(2, int(TAIL * n)):]
    L = correct.lengths(correct.bone_vectors(tail, topo)).mean(axis=0)
    # the lengths held by the weighted fit (edge.core.fit): each joint moves by its own
    # smoothed uncertainty, not with every parent's correction down the chain
    sigma = np.broadcast_to(np.maximum(cfg.bone_tolerance, 1e-4) * L, (n, len(L)))
    return fit.fit_lengths(out, var, np.broadcast_to(L, (n, len(L))), sigma, tb)


def _tracks(frames: list[frame.Frame], tau: Array, body: str, rate: float
            ) -> list[list[int]]:
    """Indices of the frames in which ``body`` is present, split where it is lost or absent
    or where the grid skips (a gap longer than 1.5 ticks)."""
    runs: list[list[int]] = []
    run: list[int] = []
    for k, fr in enumerate(frames):
        here = any(b.id == body and not b.lost for b in fr.bodies)
        if here and run and tau[k] - tau[run[-1]] > 1.5 / rate:
            runs.append(run)
            run = []
        if here:
            run.append(k)
        elif run:
            runs.append(run)
            run = []
    if run:
        runs.append(run)
    return runs


def _smooth_topic(records: list[Record], cfg: config.Pipeline) -> list[Record]:
    """Smooth the corrected records of one topic (one sensor)."""
    frames: list[frame.Frame] = []
    kept: list[Record] = []
    for rec in records:
        try:
            frames.append(frame.parse(rec.payload, max_bodies=max(cfg.max_bodies, 64)))
            kept.append(rec)
        except FrameError:
            continue  # clean.run never writes one; a hand-edited file might
    if not frames:
        return []
    tau = np.array([r.t for r in kept])
    topo = topology.get(frames[0].topology)
    positions: dict[tuple[int, str], Array] = {}
    ids = sorted({b.id for fr in frames for b in fr.bodies if not b.lost})
    for body in ids:
        for run in _tracks(frames, tau, body, cfg.rate):
            sub = [next(b for b in frames[k].bodies if b.id == body) for k in run]
            xyz = np.stack([b.xyz for b in sub if b.xyz is not None])
            st = np.stack([b.state for b in sub if b.state is not None])
            if xyz.shape[1] != topo.n_joints:
                continue
            out = smooth_track(xyz, st, tau[run], cfg, topo)
            for i, k in enumerate(run):
                positions[(k, body)] = out[i]
    result = []
    for k, (rec, fr) in enumerate(zip(kept, frames, strict=True)):
        bodies = tuple(dataclasses.replace(b, xyz=positions[(k, b.id)])
                       if (k, b.id) in positions else b for b in fr.bodies)
        payload = frame.serialize(dataclasses.replace(fr, bodies=bodies)).decode("ascii")
        result.append(Record(rec.t, rec.topic, payload))
    return result


def smooth_records(records: list[Record], cfg: config.Config) -> list[Record]:
    """Non-causally smooth a recording; see the module docstring. Records of other topics
    pass through unchanged; the result is in time order."""
    dc = cfg.daemon
    raw = [r for r in records if clean.sensor_of(r.topic, dc.raw_prefix) is not None]
    rest = [r for r in records if clean.sensor_of(r.topic, dc.raw_prefix) is None]
    if raw:
        rest += list(clean.run(raw, cfg))
    by_topic: dict[str, list[Record]] = {}
    other: list[Record] = []
    for rec in rest:
        if clean.sensor_of(rec.topic, dc.corrected_prefix) is not None:
            by_topic.setdefault(rec.topic, []).append(rec)
        else:
            other.append(rec)
    out = list(other)
    for topic in sorted(by_topic):
        out += _smooth_topic(sorted(by_topic[topic], key=lambda r: r.t), cfg.pipeline)
    return sorted(out, key=lambda r: r.t)

