"""The rig's solve as first written: plain floats, quaternion by quaternion, one body.

The reference the array path (``edge.core.rigsolve``) is checked against in tests/test_rig.py:
the same maths as ``edge.core.rig``'s docstring, step for step, with nothing vectorised. (It was
``edge/core/rigone.py``, the live path for up to four bodies, until the array path got cheaper.)
Quaternions are ``(w, x, y, z)`` tuples; see ``edge.core.quat`` for the conventions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from edge.core.rig import Table

Q = tuple[float, float, float, float]
V = tuple[float, float, float]
IDENT: Q = (1.0, 0.0, 0.0, 0.0)


def _mul(a: Q, b: Q) -> Q:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _conj(q: Q) -> Q:
    return (q[0], -q[1], -q[2], -q[3])


def _rot(q: Q, v: V) -> V:
    """``v + w t + u × t`` with ``t = 2 u × v``."""
    w, x, y, z = q
    vx, vy, vz = v
    tx, ty, tz = 2.0 * (y * vz - z * vy), 2.0 * (z * vx - x * vz), 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def _cross(a: V, b: V) -> V:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: V, b: V) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _normalize(q: Q) -> Q:
    n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    if n2 <= 1e-24:
        return IDENT
    n = math.sqrt(n2)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _arc(a: V, b: V) -> Q:
    d = _dot(a, b)
    if 1.0 + d <= 1e-9:
        c = _cross(a, (1.0, 0.0, 0.0) if abs(a[0]) < 0.9 else (0.0, 1.0, 0.0))
        return _normalize((0.0, c[0], c[1], c[2]))
    c = _cross(a, b)
    return _normalize((1.0 + d, c[0], c[1], c[2]))


def _about(axis: V, angle: float) -> Q:
    s = math.sin(0.5 * angle)
    return (math.cos(0.5 * angle), s * axis[0], s * axis[1], s * axis[2])


def _twist(q: Q, axis: V) -> float:
    if q[0] < 0:
        q = (-q[0], -q[1], -q[2], -q[3])
    return 2.0 * math.atan2(q[1] * axis[0] + q[2] * axis[1] + q[3] * axis[2], q[0])


def _align(q: Q, ref: Q) -> Q:
    if q[0] * ref[0] + q[1] * ref[1] + q[2] * ref[2] + q[3] * ref[3] < 0:
        return (-q[0], -q[1], -q[2], -q[3])
    return q


def _unit(v: V) -> tuple[V, float]:
    n = math.sqrt(_dot(v, v))
    m = max(n, 1e-12)
    return (v[0] / m, v[1] / m, v[2] / m), n


def _sub(a: V, b: V) -> V:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class _Cue:
    src: int
    dst: int
    axis: int  # -1: none
    rest: V
    share: float
    lo: float
    hi: float


@dataclass(frozen=True)
class _Bone:
    index: int
    parent: int  # -1: the camera
    head: int
    tail: int  # -1: none
    rest: V
    limit: float
    cues: tuple[_Cue, ...]


@dataclass(frozen=True)
class _Plan:
    bones: tuple[_Bone, ...]
    cued: tuple[_Bone, ...]
    swing_levels: tuple[tuple[_Bone, ...], ...]


@cache
def _plan(tab: Table) -> _Plan:
    bones = []
    for i in range(len(tab.parent)):
        cues = tuple(
            _Cue(int(tab.cue_from[i, k]), int(tab.cue_to[i, k]), int(tab.cue_axis[i, k]),
                 (float(tab.cue_rest[i, k, 0]), float(tab.cue_rest[i, k, 1]),
                  float(tab.cue_rest[i, k, 2])),
                 float(tab.cue_share[i, k]), float(tab.cue_lo[i, k]), float(tab.cue_hi[i, k]))
            for k in range(tab.cue_from.shape[1]) if tab.cue_share[i, k] > 0)
        bones.append(_Bone(i, int(tab.parent[i]), int(tab.head[i]), int(tab.tail[i]),
                           (float(tab.rest[i, 0]), float(tab.rest[i, 1]), float(tab.rest[i, 2])),
                           float(tab.limit[i]), cues))
    return _Plan(tuple(bones), tuple(bones[int(i)] for i in tab.cued),
                 tuple(tuple(bones[int(i)] for i in lvl) for lvl in tab.swing_levels))


def solve(tab: Table, xyz: list[V], prev: list[Q] | None, dt: float,
          max_twist_speed: float, twist_smoothing: float) -> list[Q]:
    """Global rotations of one body, as ``rig.solve`` (``xyz`` J joints, ``prev`` B rotations
    or None for a first frame, ``dt`` s since ``prev``)."""
    plan = _plan(tab)
    has_prev = prev is not None
    d: list[V] = []
    length: list[float] = []
    hold: list[Q] = []
    for b in plan.bones:
        u, n = _unit(_sub(xyz[b.tail if b.tail >= 0 else b.head], xyz[b.head]))
        d.append(u)
        length.append(n)
        pv = prev[b.index] if prev is not None else IDENT
        hold.append(_mul(_arc(_rot(pv, b.rest), u), pv))
    # the cues' candidates and confidences, independent of the parents
    cands: list[list[tuple[Q, float]]] = []
    for b in plan.cued:
        db = d[b.index]
        row = []
        for c in b.cues:
            v = _sub(xyz[c.dst], xyz[c.src])
            if c.axis >= 0:  # v − (v·h) h
                h, _ = _unit(_sub(xyz[c.axis], xyz[c.src]))
                k = _dot(v, h)
                v = (v[0] - k * h[0], v[1] - k * h[1], v[2] - k * h[2])
            k = _dot(v, db)
            s, s_norm = _unit((v[0] - k * db[0], v[1] - k * db[1], v[2] - k * db[2]))
            sin = s_norm / max(math.sqrt(_dot(v, v)), 1e-9)
            conf = _smoothstep((sin - c.lo) / (c.hi - c.lo)) * c.share
            if s_norm <= 1e-4 or length[b.index] <= 1e-6:
                conf = 0.0
            q1 = _arc(b.rest, db)
            c1 = _rot(q1, c.rest)
            theta = math.atan2(_dot(_cross(c1, s), db), _dot(c1, s))
            row.append((_mul(_about(db, theta), q1), conf))
        cands.append(row)
    gain = 1.0
    step = math.inf
    if has_prev:
        if twist_smoothing > 0:
            gain = 1.0 - math.exp(-min(max(dt, 0.0), 1.0) / twist_smoothing)
        step = max_twist_speed * min(max(dt, 0.0), 0.25)

    def cued(parents: list[Q], g: list[Q]) -> None:
        for b, row in zip(plan.cued, cands, strict=True):
            db = d[b.index]
            hp = parents[b.index]
            need_ref = not has_prev or b.limit < math.pi
            ref = _mul(_arc(_rot(hp, b.rest), db), hp) if need_ref else IDENT
            hc = hold[b.index] if has_prev else ref
            tw_, tx, ty, tz = 0.0, 0.0, 0.0, 0.0
            left = 1.0
            for raw, conf in row:
                cq = _align(raw, hc)
                # the gate: a cue too far in twist from the parent's swing is ignored
                ok = not need_ref or abs(_twist(_mul(cq, _conj(ref)), db)) <= b.limit
                c = conf if ok else 0.0
                w = c * left * gain  # priority blend, times the smoothing gain
                tw_, tx, ty, tz = (tw_ + w * cq[0], tx + w * cq[1], ty + w * cq[2],
                                   tz + w * cq[3])
                left -= c * left
            r = 1.0 - gain * (1.0 - left)
            total = (tw_ + r * hc[0], tx + r * hc[1], ty + r * hc[2], tz + r * hc[3])
            n2 = sum(x * x for x in total)
            q = _normalize(total) if math.sqrt(n2) > 0.3 else hc
            tw = _twist(_mul(q, _conj(hc)), db)
            if abs(tw) > step:
                q = _mul(_about(db, min(max(tw, -step), step)), hc)
            g[b.index] = _align(q, hc)

    def swing(g: list[Q]) -> None:
        for lvl in plan.swing_levels:
            for b in lvl:
                gp = g[b.parent]
                pa = _rot(gp, b.rest)
                short = length[b.index] < 1e-6 or b.tail < 0
                g[b.index] = _align(_mul(_arc(pa, pa if short else d[b.index]), gp),
                                    hold[b.index])

    g: list[Q] = [IDENT] * len(plan.bones)
    cued([hold[b.parent] if b.parent >= 0 else IDENT for b in plan.bones], g)
    swing(g)
    if not has_prev:
        for _ in range(2):
            cued([g[b.parent] if b.parent >= 0 else IDENT for b in plan.bones], g)
            swing(g)
    return g
