"""What one sensor saw of one body, and the streams and tracks of the fused stream
(edge.core.fuse): per-joint noise, visibility from how side-on the body is, whether its labels
are mirrored, velocities (docs/fusion.md)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from edge.core import correct
from edge.core.calibrate import Calibration, median
from edge.core.frame import T
from edge.core.rigsolve import cross
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
States = npt.NDArray[np.int8]
Mask = npt.NDArray[np.bool_]

ALONG = 1.5  # noise along a sensor's viewing ray, relative to across it
FAR_WEIGHT = 0.3  # weight of a joint on the far side of a body seen side-on
NOISE_GAIN = 0.03  # per frame: how fast a joint's noise estimate follows
TORSO = ("SpineBase", "SpineMid", "SpineShoulder", "ShoulderLeft", "ShoulderRight", "HipLeft",
         "HipRight")


@dataclass
class Seen:
    """One body as one sensor saw it last: own space, reference space, noise and velocity."""

    raw: Array  # (J,3) own camera space
    state: States
    t: float  # capture time on the reference clock
    xyz: Array | None = None  # (J,3) reference space (None: sensor not calibrated)
    v: Array | None = None  # (J,3) reference space, m/s
    var: Array | None = None  # (J,) noise variance across the ray, m²
    side: Array | None = None  # (J,) visibility weight from how side-on the body is
    prev: tuple[Array, States, float] | None = None  # the measurement before (own space)
    arrived: float = 0.0
    agree: float = 0.0  # how well the labels' facing agrees with the feet's (−1…1), this frame
    feet: float = 0.0  # how much that is worth (0: the feet not seen)


@dataclass
class Stream:
    """One fused sensor."""

    name: str
    calib: Calibration | None  # None for the reference
    offset: float | None = None
    last_t: float | None = None
    last_seq: int = -1
    bodies: dict[str, Seen] = field(default_factory=dict)
    history: deque[tuple[float, dict[str, tuple[Array, States]]]] = field(
        default_factory=deque)  # the reference: (receiver time, bodies) of recent frames
    pending: deque[tuple[float, dict[str, tuple[Array, States, Array | None]]]] = field(
        default_factory=deque)  # frames waiting for the reference's frame after them
    arrived: float = -math.inf
    # before the pose is known, with several people in view: one candidate calibration per
    # pairing of body ids (reference's, this sensor's); the first that fits is the pose
    candidates: dict[tuple[str, str], Calibration] = field(default_factory=dict)


@dataclass
class Track:
    """One person in the fused stream."""

    links: dict[str, str] = field(default_factory=dict)  # sensor → its body id
    centre: Array | None = None
    xyz: Array | None = None  # the last fused measurement
    swap: dict[str, bool] = field(default_factory=dict)  # sensor → its left and right swapped
    facing: float = 0.0  # running agreement of the track's labels with the feet (−1…1)


class Geometry:
    """A topology's landmarks for the per-body measures."""

    def __init__(self, topo: Topology) -> None:
        ix = topo.index
        fj = topo.frame_joints
        self.torso = np.array([ix[j] for j in TORSO if j in ix])
        self.origin_j, self.up_j = fj[0], fj[1]
        self.shoulders = (ix.get("ShoulderLeft", fj[2]), ix.get("ShoulderRight", fj[3]))
        self.feet = [(ix[a], ix[f]) for a, f in (("AnkleLeft", "FootLeft"),
                                                 ("AnkleRight", "FootRight"))
                     if a in ix and f in ix]

    def facing(self, seen: Seen) -> None:
        """Does the labelling look mirrored? A Kinect that sees a person's back labels them as
        if they faced it; the feet (ankle → foot, whatever their labels) still point the way the
        person faces. ``agree`` < 0: mirrored, ``feet`` its weight (the feet seen)."""
        x, st = seen.raw, seen.state
        if st[self.shoulders[0]] != T or st[self.shoulders[1]] != T:
            return
        feet = np.zeros(3)
        seen_feet = 0
        for ankle, foot in self.feet:
            if st[ankle] == T and st[foot] == T:
                feet += x[foot] - x[ankle]
                seen_feet += 1
        up = x[self.up_j] - x[self.origin_j]
        across = x[self.shoulders[1]] - x[self.shoulders[0]]
        nu = norm(up)
        if nu < 1e-6 or not feet.any():
            return
        up /= nu
        forward = cross(up, across)  # the way the labels say the chest faces
        feet -= (feet @ up) * up
        nf, nw = norm(feet), norm(forward)
        if nf < 0.03 or nw < 1e-6:
            return
        seen.agree = float(forward @ feet) / (nf * nw)
        seen.feet = seen_feet / 2.0

    def side(self, raw: Array) -> Array:
        """(J,) visibility: 1 facing the sensor (or the back to it); side-on, the joints on the
        far side of the body count ``FAR_WEIGHT``."""
        o, up = raw[self.origin_j], raw[self.up_j]
        across = raw[self.shoulders[1]] - raw[self.shoulders[0]]
        normal = cross(across, up - o)
        ray = (o + up) / 2.0
        nn, nr = norm(normal), norm(ray)
        if nn < 1e-9 or nr < 1e-9:
            return np.ones(len(raw))
        c2 = (float(normal @ ray) / (nn * nr)) ** 2
        far = ((raw - (o + up) / 2.0) @ (ray / nr)) > 0.05
        out: Array = np.where(far, c2 + (1.0 - c2) * FAR_WEIGHT, 1.0)
        return out

    def centre(self, xyz: Array, state: States) -> Array:
        ok = state[self.torso] == T
        pts = xyz[self.torso][ok] if ok.any() else xyz[self.torso]
        c: Array = pts.sum(axis=0) / len(pts)  # the mean, without np.mean's machinery
        return c


def noise(var: Array, a: tuple[Array, States, float], b: tuple[Array, States, float],
           c: tuple[Array, States, float]) -> None:
    """Follow each tracked joint's noise from how far the middle of three measurements is
    off the line through its neighbours (white noise σ: variance σ²(1 + wa² + wc²) per axis)."""
    (xa, sa, ta), (xb, sb, tb), (xc, sc, tc) = a, b, c
    span = tc - ta
    if span <= 1e-3 or span > 0.2:
        return
    wa, wc = (tc - tb) / span, (tb - ta) / span
    e = xb - (wa * xa + wc * xc)
    ok = (sa == T) & (sb == T) & (sc == T)
    sample = (e * e).sum(axis=-1) / ((1.0 + wa * wa + wc * wc) * (2.0 + ALONG * ALONG))
    sample = np.minimum(sample, 9.0 * var)  # a glitch moves the estimate only so far
    var[ok] += NOISE_GAIN * (sample[ok] - var[ok])
    np.clip(var, 1e-6, 0.05 ** 2, out=var)


def velocity(seen: Seen | None) -> Array | None:
    """A body's joint velocities in its sensor's own space from its last two frames."""
    if seen is None or seen.prev is None or seen.t - seen.prev[2] <= 1e-3:
        return None
    x0, s0, t0 = seen.prev
    v: Array = (seen.raw - x0) / (seen.t - t0)
    v[(s0 != T) | (seen.state != T) | (np.linalg.norm(v, axis=-1) > 5.0)] = 0.0
    return v


def alike(topo: Topology, pairs: list[tuple[str, str]], ref: dict[str, tuple[Array, Mask]],
          obs: dict[str, tuple[Array, Mask]]) -> list[tuple[str, str]]:
    """``pairs`` (reference body, this sensor's body) ordered by how alike the two bodies'
    bone lengths are — a person's own, whatever the viewpoint: the median difference over the
    bones both track (at least four; pairings without them come last). ``ref`` and ``obs``:
    each body's positions (J,3) and the joints it tracks (J,)."""
    bodies = [*ref.values(), *obs.values()]
    length = correct.lengths(correct.bone_vectors(np.stack([x for x, _ in bodies]), topo))
    ok = np.stack([m for _, m in bodies])
    seen = ok[:, topo.child_sel] & ok.take(topo.bone_parent, axis=1)
    row = {**{("r", k): i for i, k in enumerate(ref)},
           **{("o", k): len(ref) + i for i, k in enumerate(obs)}}

    def mismatch(key: tuple[str, str]) -> float:
        i, j = row["r", key[0]], row["o", key[1]]
        both = seen[i] & seen[j]
        return (median(np.abs(length[i] - length[j])[both]) if np.count_nonzero(both) >= 4
                else math.inf)

    return sorted(pairs, key=mismatch)


def norm(v: Array) -> float:
    """|v| of one 3-vector (what np.linalg.norm gives, at a fraction of its cost)."""
    return math.sqrt(float(v @ v))
