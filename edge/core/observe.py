"""What one sensor saw of one body, and the streams and tracks of the fused stream
(edge.core.fuse): per-joint noise, visibility from how side-on the body is, whether its labels
are mirrored, velocities (docs/fusion.md)."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from edge.core import correct, smooth
from edge.core.calibrate import Calibration, median, mirror_index
from edge.core.frame import T
from edge.core.rigsolve import cross
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
States = npt.NDArray[np.int8]
Mask = npt.NDArray[np.bool_]

ALONG = 1.5  # noise along a sensor's viewing ray, relative to across it
FAR_WEIGHT = 0.3  # weight of a joint on the far side of a body seen side-on
NOISE_GAIN = 0.03  # per frame: how fast a joint's noise estimate follows
SWAP_MARGIN = 0.02  # m: a labelling must fit this much better to replace the other
TURN_WINDOW = 0.2  # s: every sensor's labels flipping within this is the body turning …
FRONTAL = 0.5  # … if one of them saw it within 45° of front- or back-on (cos² > this)
TORSO = ("SpineBase", "SpineMid", "SpineShoulder", "ShoulderLeft", "ShoulderRight", "HipLeft",
         "HipRight")


@dataclass
class Seen:
    """One body as one sensor saw it last: own space, reference space, noise and velocity."""

    raw: Array  # (J,3) own camera space
    state: States
    t: float  # capture time on the reference clock
    xyz: Array | None = None  # (J,3) reference space (None: sensor not calibrated)
    centre: Array | None = None  # (3,) its torso centre there (``Geometry.centre``)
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

    @property
    def suspect(self) -> bool:
        """Its newest frames stopped fitting its calibration (it may have been moved)."""
        return self.calib is not None and self.calib.suspect


@dataclass
class Track:
    """One person in the fused stream."""

    links: dict[str, str] = field(default_factory=dict)  # sensor → its body id
    centre: Array | None = None
    xyz: Array | None = None  # the last fused measurement
    swap: dict[str, bool] = field(default_factory=dict)  # sensor → its left and right swapped
    facing: float = 0.0  # running agreement of the track's labels with the feet (−1…1)
    flips: dict[str, tuple[float, float]] = field(default_factory=dict)  # sensor → its last
    # flip of labels against the track: (receiver time, ``Geometry.frontal`` then)

    def turned(self, sensor: str, now: float, frontal: float) -> bool:
        """``sensor``'s labels just flipped against the track's: has the body turned? A Kinect
        starts or stops mirroring a body only as the body passes side-on to it, never while
        the body faces it or shows it its back, and never every sensor at once; a body that
        turns faster than the track follows flips every sensor that does not mirror. So: True
        when every linked sensor flipped within ``TURN_WINDOW`` s, one of them while the body
        was within 45° of front- or back-on to it (``FRONTAL``); the flips are then used up."""
        self.flips[sensor] = (now, frontal)
        recent = [self.flips.get(n) for n in self.links]
        if len(recent) < 2 or any(r is None or now - r[0] > TURN_WINDOW for r in recent):
            return False
        if max(r[1] for r in recent if r is not None) <= FRONTAL:
            return False
        self.flips.clear()
        return True


class Geometry:
    """A topology's landmarks for the per-body measures."""

    def __init__(self, topo: Topology) -> None:
        ix = topo.index
        fj = topo.frame_joints
        self.torso = [ix[j] for j in TORSO if j in ix]
        self.origin_j, self.up_j = fj[0], fj[1]
        self.shoulders = (ix.get("ShoulderLeft", fj[2]), ix.get("ShoulderRight", fj[3]))
        self.feet = [(ix[a], ix[f]) for a, f in (("AnkleLeft", "FootLeft"),
                                                 ("AnkleRight", "FootRight"))
                     if a in ix and f in ix]
        self.mirror = mirror_index(topo)
        self.lateral = self.mirror != np.arange(topo.n_joints)  # joints with a side

    def facing(self, raw: Array, st: States) -> tuple[Array, Array]:
        """Do the labellings of K bodies (``raw`` (K,J,3), ``st`` (K,J)) look mirrored? A
        Kinect that sees a person's back labels them as if they faced it; the feet (ankle →
        foot, whatever their labels) still point the way the person faces. Returns (K,)
        ``agree`` (< 0: mirrored) and ``feet``, its weight (0: the shoulders or feet not seen,
        or the body too bunched to tell)."""
        s0, s1 = self.shoulders
        feet = np.zeros((len(raw), 3))
        seen_feet = np.zeros(len(raw))
        for ankle, foot in self.feet:
            both = (st[:, ankle] == T) & (st[:, foot] == T)
            feet += np.where(both[:, None], raw[:, foot] - raw[:, ankle], 0.0)
            seen_feet += both
        up = raw[:, self.up_j] - raw[:, self.origin_j]
        across = raw[:, s1] - raw[:, s0]
        nu = np.sqrt(smooth.dot(up, up))
        ok = (st[:, s0] == T) & (st[:, s1] == T) & (nu >= 1e-6) & (feet != 0.0).any(axis=1)
        up /= np.where(ok, nu, 1.0)[:, None]
        forward = cross(up, across)  # the way the labels say the chest faces
        feet -= smooth.dot(feet, up)[:, None] * up
        nf, nw = np.sqrt(smooth.dot(feet, feet)), np.sqrt(smooth.dot(forward, forward))
        ok &= (nf >= 0.03) & (nw >= 1e-6)
        agree = np.where(ok, smooth.dot(forward, feet) / np.where(ok, nf * nw, 1.0), 0.0)
        return agree, np.where(ok, seen_feet / 2.0, 0.0)

    def swapped(self, seen: Seen, last: Array, was: bool) -> bool:
        """Whether this sensor labels the body's left and right the other way round from the
        fused track (a body seen from behind), with a margin against flapping; judged on the
        joints with a side only (side-on, the spine's would outvote the near side's), the
        spine's offset from the track taken out (a body that moved or glitched as a whole)."""
        assert seen.xyz is not None
        tracked = seen.state == T
        ok, okm = tracked & self.lateral, tracked[self.mirror] & self.lateral
        if np.count_nonzero(ok) < 4 or np.count_nonzero(okm) < 4:
            return was
        mid = tracked & ~self.lateral  # the spine: the body's offset from the track
        shift = (seen.xyz[mid] - last[mid]).mean(axis=0) if np.count_nonzero(mid) else 0.0
        off = np.array([seen.xyz, seen.xyz[self.mirror]]) - last - shift  # as labelled, swapped
        dist = np.sqrt(smooth.dot(off, off))
        d, dm = median(dist[0][ok]), median(dist[1][okm])
        return not d < dm - SWAP_MARGIN if was else dm < d - SWAP_MARGIN

    def _chest(self, raw: Array) -> tuple[Array, Array, Array, Mask]:
        """For K bodies (``raw`` (K,J,3)): cos² of the angle between the chest's normal and
        the sensor's ray to the body (K,), the body's middle (K,3), the ray (K,3), and where
        they could be told (K,)."""
        o, up = raw[:, self.origin_j], raw[:, self.up_j]
        across = raw[:, self.shoulders[1]] - raw[:, self.shoulders[0]]
        normal = cross(across, up - o)
        mid = (o + up) / 2.0
        nn, nr = np.sqrt(smooth.dot(normal, normal)), np.sqrt(smooth.dot(mid, mid))
        ok = (nn >= 1e-9) & (nr >= 1e-9)
        c2 = (smooth.dot(normal, mid) / np.where(ok, nn * nr, 1.0)) ** 2
        return c2, mid, mid / np.where(ok, nr, 1.0)[:, None], ok

    def frontal(self, raw: Array, st: States) -> Array:
        """(K,) how squarely K bodies face the sensor or show it their back: cos² of the
        angle between the chest and the ray, 0 where a shoulder is not tracked (side-on, the
        far one is hidden and its guess says nothing)."""
        c2, _mid, _ray, ok = self._chest(raw)
        ok &= (st[:, self.shoulders[0]] == T) & (st[:, self.shoulders[1]] == T)
        return np.where(ok, c2, 0.0)

    def side(self, raw: Array) -> Array:
        """(K,J) visibility of K bodies' joints (``raw`` (K,J,3)): 1 facing the sensor (or
        the back to it); side-on, the joints on the far side of the body count
        ``FAR_WEIGHT``."""
        c2, mid, ray, ok = self._chest(raw)
        far = smooth.dot(raw - mid[:, None, :], ray[:, None, :]) > 0.05
        far &= ok[:, None]
        out: Array = np.where(far, (c2 + (1.0 - c2) * FAR_WEIGHT)[:, None], 1.0)
        return out

    def centre(self, xyz: Array, state: States) -> Array:
        """The mean of the torso joints the sensor tracked (of all of them when none), in
        plain floats: a few calls instead of a dozen numpy ones (the same sums, in order)."""
        s, rows = state.tolist(), xyz.tolist()
        pts = [rows[j] for j in self.torso if s[j] == T] or [rows[j] for j in self.torso]
        x = y = z = 0.0
        for p in pts:
            x += p[0]
            y += p[1]
            z += p[2]
        n = len(pts)
        return np.array([x / n, y / n, z / n])


def noise(var: Array, a: tuple[Array, States, Array], b: tuple[Array, States, Array],
          c: tuple[Array, States, Array]) -> None:
    """Follow K bodies' tracked joints' noise ``var`` (K,J) from how far the middle of three
    measurements (each (K,J,3) positions, (K,J) states, (K,) times) is off the line through
    its neighbours (white noise σ: variance σ²(1 + wa² + wc²) per axis); a body whose three
    span more than 0.2 s (or none) keeps its estimate."""
    (xa, sa, ta), (xb, sb, tb), (xc, sc, tc) = a, b, c
    span = tc - ta
    fit = (span > 1e-3) & (span <= 0.2)
    if not np.count_nonzero(fit):
        return
    span = np.where(fit, span, 1.0)
    wa, wc = (tc - tb) / span, (tb - ta) / span
    e = xb - (wa[:, None, None] * xa + wc[:, None, None] * xc)
    ok = (sa == T) & (sb == T) & (sc == T) & fit[:, None]
    sample = (e * e).sum(axis=-1) / ((1.0 + wa * wa + wc * wc) * (2.0 + ALONG * ALONG))[:, None]
    sample = np.minimum(sample, 9.0 * var)  # a glitch moves the estimate only so far
    var[ok] += NOISE_GAIN * (sample[ok] - var[ok])
    var[fit] = np.clip(var[fit], 1e-6, 0.05 ** 2)


def _stacked(m: list[tuple[Array, States, float]]) -> tuple[Array, States, Array]:
    """K measurements (positions, states, time) as (K,J,3), (K,J), (K,) arrays."""
    return (np.array([x for x, _s, _t in m]), np.array([s for _x, s, _t in m]),
            np.array([t for _x, _s, t in m]))


def see(geo: Geometry, olds: list[Seen | None], raw: Array, st: States, t: float,
        arrival: float, r2: float, to_ref: Callable[[Array], Array] | None) -> list[Seen]:
    """What a sensor sees of the K bodies of one frame (``raw`` (K,J,3), ``st`` (K,J),
    captured at ``t`` on the reference clock), all at once: each body's noise (from its last
    two measurements in ``olds`` and this one; ``r2`` m² to start with), visibility, facing,
    and, where the sensor can be placed in the reference space (``to_ref``), its position,
    smoothed velocity and torso centre there."""
    K, J = st.shape
    var = np.array([o.var if o is not None and o.var is not None else np.full(J, r2)
                    for o in olds])  # (K,J), a copy
    if any(o is not None and o.prev is not None for o in olds):
        here = [(raw[k], st[k], t - 1.0) for k in range(K)]  # (a span that fits nothing,
        # for a body without two measurements before this one)
        before = [o.prev if o is not None and o.prev is not None else h
                  for o, h in zip(olds, here, strict=True)]
        last = [(o.raw, o.state, o.t) if o is not None and o.prev is not None else h
                for o, h in zip(olds, here, strict=True)]
        noise(var, _stacked(before), _stacked(last), (raw, st, np.full(K, t)))
    side = geo.side(raw)
    agree, feet = geo.facing(raw, st)
    xyz = v = None
    if to_ref is not None:
        xyz = to_ref(raw)
        v = np.zeros_like(raw)
        had = [(k, o) for k, o in enumerate(olds) if o is not None and o.xyz is not None
               and o.v is not None and (t - o.t) > 1e-3]
        if had:  # the velocity, followed from the joints tracked in both frames
            moved, prev = [k for k, _o in had], [o for _k, o in had]
            dt = t - np.array([o.t for o in prev])
            ox, ov = np.array([o.xyz for o in prev]), np.array([o.v for o in prev])
            both = (st[moved] == T) & (np.array([o.state for o in prev]) == T)
            sample = (xyz[moved] - ox) / dt[:, None, None]
            both &= np.sqrt(smooth.dot(sample, sample)) < 5.0
            g = np.minimum(1.0, 0.4 * dt * 30.0)[:, None, None]
            v[moved] = np.where(both[..., None], ov + g * (sample - ov), 0.8 * ov)
    out = []
    for k, old in enumerate(olds):
        seen = Seen(raw[k], st[k], t, var=var[k], side=side[k], arrived=arrival,
                    prev=(old.raw, old.state, old.t) if old is not None else None,
                    agree=float(agree[k]), feet=float(feet[k]))
        if xyz is not None and v is not None:
            seen.xyz, seen.v = xyz[k], v[k]
            seen.centre = geo.centre(seen.xyz, seen.state)
        out.append(seen)
    return out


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
