"""``rig``'s solve as a few array operations over every bone of every body (docs/rig.md).

The maths of ``rig``'s module docstring, written on *frames* instead of quaternions: a bone's
global rotation ``G`` is known from its live direction ``d = G a`` and the image ``e = G c`` of
one rest axis ``c ⊥ a`` (``t = d × e`` completes it), so every step is a few vector operations:

- the *hold* (last frame's rotation swung onto today's direction) and a bone without cues (its
  parent's rotation swung onto it) are both the shortest-arc swing of a vector:
  ``swing(u → d) r = r − (r·d)/(1 + u·d) (u + d)`` for ``r ⊥ u``;
- every candidate rotation of a bone with cues maps ``a`` onto ``d``, so it is the base
  rotation (the hold; on a body's first frame the parent's swing) turned about ``d`` by an
  angle: a cue's angle is ``atan2(s·t, s·e)`` in the base frame, the blend of unit quaternions
  ``Σ wₖ (cos θₖ/2, sin θₖ/2 d) ⊗ base`` is the angle ``2 atan2(Σ wₖ sin θₖ/2, Σ wₖ cos θₖ/2)``,
  and the twist-speed limit clips that angle;
- local rotations and offsets are dot products of a bone's frame with its parent's (one matrix
  product for all bones), turned into quaternions once, at the end (Shepperd's method).

The index tables are built once per bone table (``plan``). tests/rigref.py keeps the first,
step-by-step quaternion version; tests/test_rig.py checks that both give the same rotations.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from itertools import pairwise
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from edge.core.rig import Table

Arr = npt.NDArray[np.float64]
Idx = npt.NDArray[np.intp]

SHORT = 1e-6  # m: a bone shorter than this has no direction of its own
FLAT = 1e-9  # 1 + u·d below this: u and d opposite, the swing is a half turn


@dataclass(frozen=True, eq=False)
class Plan:
    """Index tables over a bone table. Frames are ``(N, B + 1, 4, 3)``, bones in the internal
    order (``order``): per bone the rows ``d, e, t`` and the head's offset from the parent's
    head; row ``B`` is the camera frame."""

    b: int
    k: int  # bones with cues: internal positions 0 … K − 1 (bones are kept in the order
    levels: tuple[slice, ...]  # cued, then the levels of bones without cues, parents first)
    order: Idx  # (B,) internal position → bone
    inv: Idx  # (B,) bone → internal position
    to: Idx  # (M,) joints: vectors to − frm: bones B | cue axes K·C | cues K·C | offsets B
    frm: Idx
    root_head: int
    short_fixed: npt.NDArray[np.bool_]  # (B,) bones that never have a direction (no tail)
    rest: Arr  # (B, 2, 3): a, c — a new body's "previous frame"
    cue_pick: Idx  # (2K,) rows of the parent frame giving G_p a, G_p c of the cued bones
    cue_sign: Arr  # (2K, 1)
    level_pick: tuple[tuple[Idx, Arr], ...]
    sigma: Arr  # (K, C, 1): cue rest = σ c
    any_axis: bool
    lo: Arr  # (K, C)
    span: Arr  # (K, C): 1 / (hi − lo)
    share: Arr  # (K, C)
    limit: Arr  # (K, C)
    out_pick: Idx  # (B·12,) entries of (G_p-frame · bone-frame) giving L (9) and offset (3)
    out_sign: Arr  # (B·12,)
    parent: Idx  # (B,) internal: the parent's position, B for the root
    ht: Idx  # (2B,) head joints, then tail joints (head for none)


def _rest_frame(a: Arr, c: Arr) -> Arr:
    """Columns a, c, a × c."""
    return np.column_stack((a, c, np.cross(a, c)))


def _pick(rest_p: Arr, x: Arr) -> tuple[int, float]:
    """Which parent-frame row (0 d, 1 e, 2 t) is ``G_p x``, and its sign, for an axis x."""
    co = rest_p.T @ x
    i = int(np.argmax(np.abs(co)))
    if abs(abs(co[i]) - 1.0) > 1e-12:
        raise AssertionError("rest directions must be coordinate axes")
    return i, float(np.sign(co[i]))


@cache
def plan(tab: Table) -> Plan:
    b = len(tab.parent)
    cued = tab.cued
    k, c = tab.cue_from[cued].shape
    rest_a = tab.rest
    rest_c = np.zeros((b, 3))
    sigma = np.ones((k, c, 1))
    for i in range(b):
        p = int(tab.parent[i])
        if tab.has_cues[i]:
            rest_c[i] = tab.cue_rest[i, 0]
        elif abs(rest_a[i] @ rest_a[p]) > 0.5:
            rest_c[i] = rest_c[p]
        else:
            rest_c[i] = rest_a[p]
    for n, i in enumerate(cued):
        for s in range(c):
            if tab.cue_share[i, s] > 0:
                sig = float(tab.cue_rest[i, s] @ rest_c[i])
                if abs(abs(sig) - 1.0) > 1e-12:
                    raise AssertionError("a bone's cue rest directions must be ± one axis")
                sigma[n, s, 0] = sig
    if cued[0] != 0 or (tab.parent[1:] < 0).any():
        raise AssertionError("the first bone must be the only root, and have cues")
    order = np.concatenate((cued, *tab.swing_levels)).astype(np.intp)
    inv = np.argsort(order).astype(np.intp)
    bounds = np.cumsum([0, k] + [len(lvl) for lvl in tab.swing_levels])[1:]
    levels = tuple(slice(int(x), int(y)) for x, y in pairwise(bounds.tolist()))
    frames = [_rest_frame(rest_a[i], rest_c[i]) for i in order] + [np.eye(3)]
    parent = np.array([inv[tab.parent[i]] if tab.parent[i] >= 0 else b for i in order],
                      dtype=np.intp)

    def picks(pos: range) -> tuple[Idx, Arr]:
        rows, signs = [], []
        for vec in (rest_a, rest_c):
            for j in pos:
                row, s = _pick(frames[parent[j]], vec[order[j]])
                rows.append(parent[j] * 4 + row)
                signs.append(s)
        return np.array(rows, dtype=np.intp), np.array(signs)[:, None]

    out_pick, out_sign = [], []
    for bone in range(b):
        i = int(inv[bone])
        rp, rb = frames[parent[i]], frames[i]
        # L = Rest_p M Rest_bᵀ, M_ij = f_p,i · x_b,j: each entry one ±M entry; offset_x likewise
        for x in range(3):
            ip, sp = _pick(rp, np.eye(3)[x])
            for y in range(3):
                jb, sb = _pick(rb, np.eye(3)[y])
                out_pick.append(i * 12 + ip * 4 + jb)
                out_sign.append(sp * sb)
        for x in range(3):
            ip, sp = _pick(rp, np.eye(3)[x])
            out_pick.append(i * 12 + ip * 4 + 3)
            out_sign.append(sp)
    tail = np.where(tab.tail >= 0, tab.tail, tab.head)
    axis = np.where(tab.cue_axis[cued] >= 0, tab.cue_axis[cued], tab.cue_from[cued]).ravel()
    head_p = tab.head[np.maximum(tab.parent, 0)]
    to = np.concatenate((tail[order], axis, tab.cue_to[cued].ravel(), tab.head[order]))
    frm = np.concatenate((tab.head[order], tab.cue_from[cued].ravel(),
                          tab.cue_from[cued].ravel(), head_p[order]))
    lo, hi = tab.cue_lo[cued], tab.cue_hi[cued]
    cue_pick, cue_sign = picks(range(k))
    return Plan(
        b=b, k=k, levels=levels, order=order, inv=inv, to=to.astype(np.intp),
        frm=frm.astype(np.intp), root_head=int(tab.head[0]),
        short_fixed=(tab.tail < 0)[order],
        rest=np.stack((rest_a, rest_c), axis=1)[order],
        cue_pick=cue_pick, cue_sign=cue_sign,
        level_pick=tuple(picks(range(lvl.start, lvl.stop)) for lvl in levels),
        sigma=sigma, any_axis=bool((tab.cue_axis[cued] >= 0).any()), lo=lo,
        span=1.0 / (hi - lo), share=tab.cue_share[cued],
        limit=np.broadcast_to(tab.limit[cued][:, None], lo.shape).copy(),
        out_pick=np.array(out_pick, dtype=np.intp), out_sign=np.array(out_sign),
        parent=parent, ht=np.concatenate((tab.head, tail)).astype(np.intp),
    )


_P1 = np.array([1, 2, 0])
_P2 = np.array([2, 0, 1])


def cross(a: Arr, b: Arr) -> Arr:
    """``a × b`` from four gathers (np.cross costs several times more on small arrays)."""
    out: Arr = a.take(_P1, axis=-1) * b.take(_P2, axis=-1) - a.take(_P2, axis=-1) * b.take(
        _P1, axis=-1)
    return out


def swing(u: Arr, r: Arr, d: Arr) -> Arr:
    """``r ⊥ u`` turned by the shortest rotation taking unit ``u`` onto unit ``d``; when they
    are opposite, by the half turn about ``u × x̂`` (``u × ŷ`` near x), as ``quat.arc``."""
    den = 1.0 + np.vecdot(u, d)
    if den.min() > FLAT:
        out: Arr = r - (np.vecdot(r, d) / den)[..., None] * (u + d)
        return out
    flat = den <= FLAT
    out = r - (np.vecdot(r, d) / np.where(flat, 1.0, den))[..., None] * (u + d)
    if True:
        alt = cross(u, np.where(np.abs(u[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
        alt /= np.maximum(np.linalg.norm(alt, axis=-1, keepdims=True), 1e-12)
        half = 2.0 * np.vecdot(alt, r)[..., None] * alt - r
        out = np.where(flat[..., None], half, out)
    res: Arr = out
    return res


# Shepperd: 4 q_i q_j as an affine map of the matrix entries m00 … m22 (row-major)
_K16 = np.zeros((9, 16))
_K0 = np.zeros(16)
for _i, _j, _terms in (
        (0, 0, ((0, 1), (4, 1), (8, 1))), (1, 1, ((0, 1), (4, -1), (8, -1))),
        (2, 2, ((0, -1), (4, 1), (8, -1))), (3, 3, ((0, -1), (4, -1), (8, 1))),
        (0, 1, ((7, 1), (5, -1))), (0, 2, ((2, 1), (6, -1))), (0, 3, ((3, 1), (1, -1))),
        (1, 2, ((1, 1), (3, 1))), (1, 3, ((2, 1), (6, 1))), (2, 3, ((5, 1), (7, 1)))):
    for _m, _s in _terms:
        _K16[_m, _i * 4 + _j] = _K16[_m, _j * 4 + _i] = _s
    if _i == _j:
        _K0[_i * 5] = 1.0
_DIAG = np.array([0, 5, 10, 15])
_EYE = np.eye(3)


def from_matrix(m9: Arr) -> Arr:
    """Rotation matrices, row-major ``(..., 9)``, → unit quaternions (sign of the largest
    component positive): the row of ``4 q qᵀ`` with the largest diagonal, normalised."""
    k16 = m9 @ _K16 + _K0
    k = np.argmax(k16.take(_DIAG, axis=-1), axis=-1)
    row = k16.reshape(-1).take(_rows(k.shape) + 4 * k[..., None])
    out: Arr = row / np.sqrt(np.vecdot(row, row))[..., None]
    return out


@cache
def _rows(shape: tuple[int, ...]) -> Idx:
    """Flat indices of the first row of each ``4 × 4`` block of a ``(*shape, 16)`` array."""
    return np.arange(int(np.prod(shape)) * 16, step=16).reshape(*shape, 1) + np.arange(4)


def solve(tab: Table, xyz: Arr, prev: Arr, has_prev: npt.NDArray[np.bool_], dt: Arr,
          max_twist_speed: float, twist_smoothing: float) -> tuple[Arr, Arr, Arr]:
    """Frames ``(N, B + 1, 4, 3)`` (Plan), bone lengths ``(N, B)`` and ``(N, B, 12)``: each
    bone's local rotation matrix (row-major, 9) and head offset in the parent's frame (3).

    ``xyz (N, J, 3)``; ``prev (N, B, 2, 3)`` the previous frame's ``d, e`` per bone (used where
    ``has_prev``); ``dt (N,)`` s since it.
    """
    p = plan(tab)
    n, b = xyz.shape[0], p.b
    k, c = p.lo.shape
    kc = k * c
    v = xyz.take(p.to, axis=1) - xyz.take(p.frm, axis=1)  # (N, M, 3)
    head = v[:, : b + kc]
    norm = np.sqrt(np.vecdot(head, head))
    unit = head / np.maximum(norm, 1e-12)[..., None]
    d, length = unit[:, :b], norm[:, :b]
    short = (length < SHORT) | p.short_fixed
    # the cues: the component of v ⊥ the bone (v first made ⊥ the cue's axis, if any)
    cv = v[:, b + kc: b + 2 * kc].reshape(n, k, c, 3)
    if p.any_axis:
        h = unit[:, b:].reshape(n, k, c, 3)
        cv = cv - np.vecdot(cv, h)[..., None] * h
    dc = d[:, :k]
    dc4 = dc[:, :, None]
    s = cv - np.vecdot(cv, dc4)[..., None] * dc4
    sn = np.sqrt(np.vecdot(s, s))
    vn = np.sqrt(np.vecdot(cv, cv))
    x = np.minimum(np.maximum((sn / np.maximum(vn, 1e-9) - p.lo) * p.span, 0.0), 1.0)
    ok = (sn > 1e-4) & ~short[:, :k, None]
    conf = np.where(ok, x * x * (3.0 - 2.0 * x) * p.share, 0.0)
    s = s * (p.sigma / np.maximum(sn, 1e-12)[..., None])  # unit, and images of c, not ± c
    # the hold: last frame's frame swung onto today's direction (a new body: the rest's)
    prev = np.where(has_prev[:, None, None, None], prev, p.rest)
    dh = np.where(short[..., None], prev[:, :, 0], d)
    eh = swing(prev[:, :, 0], prev[:, :, 1], dh)
    hold = np.empty((n, b + 1, 4, 3))
    hold[:, b, :3] = _EYE
    hold[:, :b, 0], hold[:, :b, 1], hold[:, :b, 2] = dh, eh, cross(dh, eh)
    all_prev = bool(has_prev.all())
    some_prev = all_prev or bool(has_prev.any())
    dt = np.minimum(np.maximum(dt, 0.0), 1.0)
    gain = 1.0 - np.exp(dt * (-1.0 / twist_smoothing)) if twist_smoothing > 0 else np.ones(n)
    lim = max_twist_speed * np.minimum(dt, 0.25)
    if not all_prev:
        gain, lim = np.where(has_prev, gain, 1.0), np.where(has_prev, lim, np.inf)
    gain, lim = gain[:, None, None], lim[:, None]
    hp = has_prev[:, None, None]
    short_c = short[:, :k, None]
    dh_c, eh_c = dh[:, :k], eh[:, :k]
    frames = hold.copy()

    def solve_cued(parents: Arr) -> None:
        """The bones with cues, given their parents' frames (the gate's reference and, on a
        body's first frame, the base)."""
        ur = parents.reshape(n, -1, 3).take(p.cue_pick, axis=1) * p.cue_sign
        u, r = ur[:, :k], ur[:, k:]
        dr = np.where(short_c, u, dc)
        er = swing(u, r, dr)  # the parent's rotation swung onto the bone: its image of c
        if all_prev:
            bd, be = dh_c, eh_c
        elif not some_prev:
            bd, be = dr, er
        else:
            bd, be = np.where(hp, dh_c, dr), np.where(hp, eh_c, er)
        bt = cross(bd, be)
        # angles in the base frame of each cue's s and of the reference: (N, K, C + 1)
        sr = np.concatenate((s, er[:, :, None]), axis=2)
        ang = np.arctan2(np.vecdot(sr, bt[:, :, None]), np.vecdot(sr, be[:, :, None]))
        theta = ang[..., :c]
        off = np.abs(np.mod(theta - ang[..., c:] + np.pi, 2.0 * np.pi) - np.pi)
        cf = np.where(off <= p.limit, conf, 0.0)
        # priority blend: cue k takes its confidence of what earlier cues left, times the gain
        w = cf.copy()
        left = 1.0 - cf[..., 0]
        for j in range(1, c):
            w[..., j] *= left
            left = left * (1.0 - cf[..., j])
        half = 0.5 * theta
        w *= gain
        cq = np.vecdot(w, np.cos(half)) + (1.0 - gain[..., 0] * (1.0 - left))  # + the base's
        sq = np.vecdot(w, np.sin(half))
        phi = np.where(cq * cq + sq * sq > 0.09, 2.0 * np.arctan2(sq, cq), 0.0)
        phi = np.minimum(np.maximum(phi, -lim), lim)[..., None]  # the twist speed limit
        co, si = np.cos(phi), np.sin(phi)
        fc = frames[:, :k]  # a view
        fc[:, :, 0], fc[:, :, 1], fc[:, :, 2] = bd, co * be + si * bt, co * bt - si * be

    def solve_swing() -> None:
        """The bones without cues: the parent's frame swung onto the bone, level by level."""
        for lvl, (pick, sign) in zip(p.levels, p.level_pick, strict=True):
            ur = frames.reshape(n, -1, 3).take(pick, axis=1) * sign
            m = lvl.stop - lvl.start
            u, r = ur[:, :m], ur[:, m:]
            dd = np.where(short[:, lvl, None], u, d[:, lvl])
            e = swing(u, r, dd)
            fl = frames[:, lvl]  # a view
            fl[:, :, 0], fl[:, :, 1], fl[:, :, 2] = dd, e, cross(dd, e)

    solve_cued(hold)
    solve_swing()
    if not all_prev:  # a new body: twice more, each bone's base now its solved parent's
        for _ in range(2):
            solve_cued(np.where(hp[..., None], hold, frames))
            solve_swing()
    rel = v[:, b + 2 * kc:]
    rel[:, 0] = xyz[:, p.root_head]
    frames[:, :b, 3] = rel
    frames[:, b, 3] = 0.0
    fp = frames.take(p.parent, axis=1)[:, :, :3]
    m = np.matmul(fp, frames[:, :b].swapaxes(-1, -2))  # (N, B, 3, 4): f_p,i · x_b,j
    out = (m.reshape(n, -1).take(p.out_pick, axis=1) * p.out_sign).reshape(n, b, 12)
    return frames, length.take(p.inv, axis=1), out
