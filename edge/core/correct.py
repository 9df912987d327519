"""Correct a body's proportions and estimate its hidden joints (the paper's stage 1, and edge's).

Pure functions over a batch of K bodies of one topology: ``xyz (K,J,3)`` metres, ``state (K,J)``
codes from ``edge.core.frame``. Bones are vectors ``D (K,B,3)`` from parent to child; positions are
rebuilt root to leaves with ``X = X_root + path @ D``, so a scaled bone carries its subtree.

* The paper (§3.2–3.3): ``average_fit`` and ``paper_positions``, joint by joint from the root.
* edge: ``learn_lengths`` (a median, then a slow clipped average), ``body_axes`` (the body
  frame, one hip enough), ``anchors``/``swing``/``rebuild_hidden`` (hidden joints hung off their
  nearest seen ancestor along their last seen directions), ``hold_lengths`` (the output held in
  proportion), over index ``tables`` built once per topology.

No I/O, no clocks, no logging.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from itertools import chain
from math import atan2, cos, pi, sin, sqrt

import numpy as np
import numpy.typing as npt

from edge.core import smooth
from edge.core.frame import T
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

ONE_BY_ONE = 8  # body_axes: up to this many bodies, plain floats body by body beat the batch
SHORT = 0.25  # hold_lengths: a bone shorter than this part of its length has lost its direction

_LIMB_GROUPS = ("arm", "hand", "leg", "foot")


def bone_vectors(xyz: Array, topo: Topology) -> Array:
    """(K,J,3) positions → (K,B,3) bone vectors, child minus parent."""
    return xyz[:, topo.child_sel] - xyz.take(topo.bone_parent, axis=1)


def lengths(bones: Array) -> Array:
    """(K,B,3) → (K,B) Euclidean lengths, m."""
    out: Array = np.sqrt(smooth.dot(bones, bones))
    return out


def unit(v: Array, eps: float = 1e-9) -> Array:
    """Normalise the last axis; zero vectors stay zero."""
    n = np.sqrt(smooth.dot(v, v))[..., None]
    out: Array = v / np.maximum(n, eps)
    return out


def average_fit(length: Array, mean: Array, count: Array, window: int, tolerance: float
                ) -> tuple[Mask, Mask]:
    """The paper's average fit (Algorithm 1): which measured lengths to accept, which to fit.

    A length within ``tolerance`` of the moving average (or while the window is still filling)
    is accepted into the average; one beyond it is fitted back to the average. Returns
    ``(accept, fit)`` masks (K,B). Callers pass only bones whose two ends are tracked.
    """
    filling = count < window
    off = np.abs(length - mean) > tolerance * mean
    fit = off & ~filling
    return ~fit, fit


def limb_bones(topo: Topology) -> Mask:
    """(B,) the paper's limb rule: a limb joint continues along its parent bone's direction.

    Arms, hands, legs and feet are limbs; shoulders, hips, spine and head are not (they keep
    their own last direction, so the shoulders hang off the spine).
    """
    return np.array([topo.group[c] in _LIMB_GROUPS for c in topo.bone_child.tolist()])


def parent_bone(topo: Topology) -> npt.NDArray[np.intp]:
    """(B,) index of each bone's parent bone, -1 for bones that start at the root."""
    bone_of = {int(c): b for b, c in enumerate(topo.bone_child.tolist())}
    return np.array([bone_of.get(int(p), -1) for p in topo.bone_parent.tolist()], dtype=np.intp)


def depth_levels(topo: Topology) -> list[npt.NDArray[np.intp]]:
    """Bones grouped by depth from the root, root-most first (for sequential rules)."""
    bone_depth = topo.path[topo.bone_child].sum(axis=1).astype(int)  # bones on root → child
    return [np.flatnonzero(bone_depth == d) for d in range(1, int(bone_depth.max()) + 1)]


# -- edge's correction: tables, learned lengths, body axes, hidden joints, length hold ----------
@dataclass(frozen=True, eq=False)
class Tables:
    """Index arrays derived from a topology once, for the vectorised edge path.

    Attributes:
        child, parent: (B,) joints at the two ends of each bone; ``child_sel`` the same as a
            slice when that is possible (a view instead of a gather).
        bone_of: (J,) the bone ending at each joint (-1 for the root).
        depth_of: (J,J) float, depth + 1 of ``a`` where ``a`` is ``j`` or lies on root → j, else 0.
        path: (J,B) float, as ``Topology.path``.
        hips: (left bone, right bone) indices of the bones root → hip; ``hip_bones`` the same
            as an index array.
        ends: (4,) the body frame's joints (origin, up, left hip, right hip), ``frame_joints``.
        lead_b, lead_a: (P,) the pairs (bone b, a ``leads`` bone a above it): the bones whose
            swing may turn b when b is hidden. ``lead_pair`` (B,B+1) the pair of (b, a), 0 where
            (b, a) is no pair (a = -1, the last column: the root). ``dir_from`` (B+P,) every
            bone then each pair's a, ``dir_from_seen`` every bone then each pair's b.
        mirror: (B,) each bone's left/right twin (itself for bones on the midline).
        leads: (B+1,) bones long and steady enough to carry hidden bones below them with
            their swing: upper arms, forearms, thighs, shins (a hand bone is too short and
            noisy); the last entry, False, answers for bone index -1 (the root).
        bones: (1,B) bone indices, for gathers by bone.
    """

    child: npt.NDArray[np.intp]
    child_sel: slice | npt.NDArray[np.intp]
    parent: npt.NDArray[np.intp]
    bone_of: npt.NDArray[np.intp]
    depth_of: Array
    path: Array
    hips: tuple[int, int]
    mirror: npt.NDArray[np.intp]
    leads: Mask
    bones: npt.NDArray[np.intp]
    hip_bones: npt.NDArray[np.intp]
    ends: npt.NDArray[np.intp]
    lead_b: npt.NDArray[np.intp]
    lead_a: npt.NDArray[np.intp]
    lead_pair: npt.NDArray[np.intp]
    dir_from: npt.NDArray[np.intp]
    dir_from_seen: npt.NDArray[np.intp]

    @property
    def n_bones(self) -> int:
        return len(self.child)


def _twin_name(name: str) -> str:
    if "Left" in name:
        return name.replace("Left", "Right")
    return name.replace("Right", "Left")


@cache
def tables(topo: Topology) -> Tables:
    """The Tables of a topology (cached per topology object)."""
    J = topo.n_joints
    bone_of = np.full(J, -1, dtype=np.intp)
    bone_of[topo.bone_child] = np.arange(topo.n_bones)
    ancestor = np.eye(J, dtype=bool) | (topo.path[:, bone_of.clip(0)] > 0) & (bone_of >= 0)
    depth_of = ancestor * ancestor.sum(axis=1).astype(np.float64)[None, :]
    _, _, left, right = topo.frame_joints
    twin = [topo.index.get(_twin_name(j), i) for i, j in enumerate(topo.joints)]
    mirror = bone_of[np.array(twin)[topo.bone_child]]
    leads = np.array([topo.group[c] in ("arm", "leg") for c in topo.bone_child.tolist()]
                     + [False])
    above = parent_bone(topo)
    pairs = []  # (b, a) for every leads bone a on the chain above bone b
    for b in range(topo.n_bones):
        a = int(above[b])
        while a >= 0:
            if leads[a]:
                pairs.append((b, a))
            a = int(above[a])
    lead_b, lead_a = np.array(pairs, dtype=np.intp).reshape(-1, 2).T
    lead_pair = np.zeros((topo.n_bones, topo.n_bones + 1), dtype=np.intp)
    lead_pair[lead_b, lead_a] = np.arange(len(pairs))
    return Tables(topo.bone_child, topo.child_sel, topo.bone_parent, bone_of, depth_of,
                  np.ascontiguousarray(topo.path), (int(bone_of[left]), int(bone_of[right])),
                  mirror, leads, np.arange(topo.n_bones)[None],
                  np.array([bone_of[left], bone_of[right]]), np.array(topo.frame_joints),
                  lead_b.copy(), lead_a.copy(), lead_pair,
                  np.concatenate([np.arange(topo.n_bones), lead_a]),
                  np.concatenate([np.arange(topo.n_bones), lead_b]))


def with_mirror(L: Array, n: Array, body_dir: Array, known: Mask, tb: Tables,
                trust: float = 1.0) -> tuple[Array, Mask, Array, Mask]:
    """Fill bones never seen from their left/right twin (the body is symmetric to a per cent
    or two): its length once the twin has ``trust`` samples, and its direction in the body
    frame mirrored (body x flipped). Returns (L, has a length, body_dir, known) (K,B…)."""
    own = n > 0
    if np.count_nonzero(own) == own.size and np.count_nonzero(known) == known.size:
        return L, own, body_dir, known  # nothing to lend
    m = tb.mirror
    twin = (n[:, m] >= trust) & ~own
    L = np.where(twin, L[:, m], L)
    flip = body_dir[:, m] * np.array([-1.0, 1.0, 1.0])
    body_dir = np.where(known[..., None], body_dir, flip)
    return L, own | twin, body_dir, known | known[:, m]


def learn_lengths(L: Array, n: Array, first: Array, length: Array, use: Mask, rate: float,
                  outlier: float = 0.2) -> tuple[Array, Array]:
    """Learn each bone's length from the samples ``length`` where ``use`` (K,B).

    While a bone has fewer samples than its buffer ``first`` (K,B,W) holds, each sample goes
    into the buffer and the length is their median (robust: a glitch reported as tracked, or a
    joint bunched onto its neighbour, does not become the bone). After that, an exponential
    average with weight ``rate`` whose every pull is clipped to ±``outlier``·L:
    L = L + rate · clip(ℓ − L, ±outlier·L). ``first`` is updated in place (unfilled slots hold
    +∞); ``n`` counts samples. Returns new (L, n).
    """
    L, n = L.copy(), n.copy()
    learn_lengths_into(L, n, first, length, use, rate, outlier)
    return L, n


def learn_lengths_into(L: Array, n: Array, first: Array, length: Array, use: Mask, rate: float,
                       outlier: float = 0.2) -> None:
    """``learn_lengths`` updating ``L``, ``n`` and ``first`` in place."""
    W = first.shape[-1]
    early = n < W
    if np.count_nonzero(early):
        k, b = np.nonzero(use & early)
        if len(k):  # only the bones that took a sample change their median
            first[k, b, n[k, b].astype(np.intp)] = length[k, b]
            n[k, b] += 1.0
            srt = np.sort(first[k, b], axis=-1)
            mid = ((np.clip(n[k, b], 1.0, W) - 1.0) // 2).astype(np.intp)  # the lower median
            L[k, b] = srt[np.arange(len(k)), mid]
        use = use & ~early
        if not np.count_nonzero(use):
            return
    took = use.astype(np.float64)  # 1 where a sample, else 0
    lim = outlier * L
    pull = length - L
    np.maximum(pull, -lim, out=pull)
    np.minimum(pull, lim, out=pull)  # clip(ℓ − L, ±outlier·L)
    pull *= took
    pull *= rate
    L += pull
    n += took


def body_axes(xyz: Array, state: npt.NDArray[np.int8], hip_dir: Array, hip_known: Mask,
              prev: Array, topo: Topology) -> Array:
    """Rotation (K,3,3) from body to camera axes; columns x (left → right hip), y (up the
    spine), z = x × y.

    Works with one hip hidden: each tracked hip gives its own estimate of x, turning the
    horizontal part of its bone (root → hip) back by the angle α that bone was learned at in
    the body frame, ``hip_dir`` (K,2,3) for the left and right hip bones:
    x = d cos α + (y × d) sin α. Where the spine or both hips are not tracked, ``prev`` stands.
    """
    if len(xyz) <= ONE_BY_ONE:  # a few bodies: plain floats body by body cost less
        return _axes_floats(xyz, state, hip_dir, hip_known, prev, topo)
    ends = list(topo.frame_joints)  # origin, up, left hip, right hip
    P = xyz[:, ends]  # (K,4,3)
    tracked = state[:, ends] == T  # (K,4)
    y = P[:, 1] - P[:, 0]
    y /= np.maximum(np.sqrt(smooth.dot(y, y)), 1e-9)[:, None]
    d = P[:, 2:] - P[:, :1]  # (K,2,3) origin → each hip
    d -= smooth.dot(d, y[:, None])[..., None] * y[:, None]  # part ⟂ y
    d /= np.maximum(np.sqrt(smooth.dot(d, d)), 1e-9)[..., None]
    h = np.where(hip_known[..., None], hip_dir, _UNTAUGHT)
    alpha = np.arctan2(h[..., 2], h[..., 0])[..., None]
    x_est = d * np.cos(alpha)
    x_est += _cross(y[:, None], d) * np.sin(alpha)
    w = tracked[:, 2:] & tracked[:, :1]  # (K,2) the hips that count
    x = x_est[:, 0] * w[:, :1]
    x += x_est[:, 1] * w[:, 1:]
    nx = np.sqrt(smooth.dot(x, x))
    x /= np.maximum(nx, 1e-9)[:, None]
    rot = np.empty((len(xyz), 3, 3))
    rot[..., 0], rot[..., 1], rot[..., 2] = x, y, _cross(x, y)
    ok = (w[:, 0] | w[:, 1]) & tracked[:, 1] & tracked[:, 0] & (nx > 0.5)
    return np.where(ok[:, None, None], rot, prev)


_UNTAUGHT = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # before a hip is learned: along ±x


def _cross(a: Array, b: Array) -> Array:
    """a × b over the last axis (np.cross without its axis bookkeeping)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def body_axes_one(xyz: Array, state: npt.NDArray[np.int8], hip_dir: Array, hip_known: Mask,
                  prev: Array, topo: Topology) -> Array:
    """``body_axes`` for one body (``xyz (J,3)``, ``hip_dir (2,3)``, ``prev (1,3,3)``); ``prev``
    itself where it stands."""
    return _axes_floats(xyz[None], state[None], hip_dir[None], hip_known[None], prev, topo)


def _axes_floats(xyz: Array, state: npt.NDArray[np.int8], hip_dir: Array, hip_known: Mask,
                 prev: Array, topo: Topology) -> Array:
    """``body_axes`` for a few bodies in plain floats: the same maths, a fraction of the calls
    (the frame joints read out once, body by body in floats, the rotations made an array once).
    ``prev`` itself where it stands for every body."""
    K = len(xyz)
    ends = tables(topo).ends
    rots: list[tuple[float, ...] | None] = []
    # per body, flat: origin, up, left hip, right hip (12); the hips' learned directions (6)
    for p, (so, su, sl, sr), h, (kl, kr) in zip(
            xyz.take(ends, axis=1).reshape(K, 12).tolist(),
            (state.take(ends, axis=1) == T).tolist(), hip_dir.reshape(K, 6).tolist(),
            hip_known.tolist(), strict=True):
        if not (so and su and (sl or sr)):  # no spine, or no hip: as before
            rots.append(None)
            continue
        o0, o1, o2 = p[0], p[1], p[2]
        y0, y1, y2 = p[3] - o0, p[4] - o1, p[5] - o2
        n = sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        s = 1.0 / (1e-9 if n < 1e-9 else n)
        y0, y1, y2 = y0 * s, y1 * s, y2 * s
        x0 = x1 = x2 = 0.0
        # each tracked hip (at p[i:i+3], its direction at h[j:j+3]): its direction learned
        # (α from the hip bone), or along ∓x before
        for i, j, seen, taught, a0 in ((6, 0, sl, kl, pi), (9, 3, sr, kr, 0.0)):
            if not seen:
                continue
            d0, d1, d2 = p[i] - o0, p[i + 1] - o1, p[i + 2] - o2
            k = d0 * y0 + d1 * y1 + d2 * y2
            d0, d1, d2 = d0 - k * y0, d1 - k * y1, d2 - k * y2  # the part ⟂ y
            n = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            s = 1.0 / (1e-9 if n < 1e-9 else n)
            d0, d1, d2 = d0 * s, d1 * s, d2 * s
            a = atan2(h[j + 2], h[j]) if taught else a0
            c, sn = cos(a), sin(a)
            # x += d cos α + (y × d) sin α
            x0 += d0 * c + (y1 * d2 - y2 * d1) * sn
            x1 += d1 * c + (y2 * d0 - y0 * d2) * sn
            x2 += d2 * c + (y0 * d1 - y1 * d0) * sn
        nx = sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        if nx < 0.5:  # the hips' estimates of x cancel: as before
            rots.append(None)
            continue
        x0, x1, x2 = x0 / nx, x1 / nx, x2 / nx
        rots.append((x0, y0, x1 * y2 - x2 * y1,
                     x1, y1, x2 * y0 - x0 * y2,
                     x2, y2, x0 * y1 - x1 * y0))  # row by row; columns x, y, z = x × y
    got = [k for k, r in enumerate(rots) if r is not None]
    if not got:
        return prev
    made = np.fromiter(chain.from_iterable(r for r in rots if r is not None), np.float64,
                       9 * len(got))
    if len(got) == K:
        return made.reshape(K, 3, 3)
    out = prev.copy()
    out[got] = made.reshape(-1, 3, 3)
    return out


def anchors(hidden: Mask, tb: Tables) -> npt.NDArray[np.intp]:
    """(K,J) for each joint the deepest ancestor-or-self that is not hidden (the root never is).

    ``tb.depth_of`` holds depth + 1 of a where a is an ancestor-or-self of j, else 0; the root
    column is always positive, so argmax finds the deepest ancestor not hidden."""
    return np.argmax(tb.depth_of * ~hidden[:, None, :], axis=-1)  # type: ignore[no-any-return]


def swing(a: Array, b: Array, v: Array) -> Array:
    """Turn ``v`` by the smallest rotation taking unit ``a`` onto unit ``b`` (all (K,B,3)).

    That rotation is R = I − (a+b)(a+b)ᵀ/(1 + a·b) + 2 b aᵀ (it maps a to b and fixes a × b),
    so R v = v − s (a+b) + 2 (a·v) b with s = (a+b)·v / (1 + a·b). Bounded as a → −b, where
    the rotation is undefined: |s (a+b)| ≤ 2 |v|.
    """
    ab = a + b
    c = smooth.dot(a, b)
    c += 1.0
    s = smooth.dot(ab, v)
    s /= np.maximum(c, 1e-9)
    av = smooth.dot(a, v)
    av *= 2.0
    out: Array = v - s[..., None] * ab
    out += av[..., None] * b
    return out


def rebuild_hidden(z: Array, hidden: Mask, est: Array, tb: Tables,
                   a: npt.NDArray[np.intp] | None = None) -> Array:
    """Place hidden joints from their nearest seen ancestor along estimated bones.

    ``z (K,J,3)`` positions (garbage where hidden), ``est (K,B,3)`` bone vectors to use for bones
    whose child is hidden. A hidden joint j with seen ancestor a goes to
    X_j = z_a + Σ_{bones a→j} est_b = z_a + C_j − C_a with C = path · (est where hidden).
    Seen joints keep their positions, so a seen joint below a hidden one is never moved.
    ``a`` are the anchors when already known.
    """
    C = np.matmul(tb.path, est * hidden[:, tb.child_sel, None])
    if a is None:
        a = anchors(hidden, tb)
    D = z - C
    X = D[np.arange(len(z))[:, None], a]
    X += C
    return np.where(hidden[..., None], X, z)


def hold_lengths(pos: Array, lo: Array, hi: Array, tb: Tables, prev: Array | None = None
                 ) -> Array:
    """Hold every bone's length within [lo, hi] (K,B), root to leaves.

    Each bone keeps its direction and is scaled into its range, carrying its subtree with it:
    X = X_root + path · (D · clip(ℓ, lo, hi)/ℓ). Bones not held have lo = 0, hi = ∞. A bone
    shrunk below ``SHORT`` of its length (a hidden joint estimated onto a seen one) has no
    direction worth stretching: it takes its direction from ``prev`` (K,J,3), the positions
    shown last, when given.
    """
    bones = pos[:, tb.child_sel] - np.take(pos, tb.parent, axis=1)
    ln = np.sqrt(smooth.dot(bones, bones))
    if prev is not None:
        short = ln < SHORT * lo
        if short.any():
            old = prev[:, tb.child_sel] - np.take(prev, tb.parent, axis=1)
            bones = np.where(short[..., None], old, bones)
            ln = np.where(short, np.sqrt(smooth.dot(old, old)), ln)
    scale = np.minimum(np.maximum(ln, lo), hi)
    scale /= np.maximum(ln, 1e-12)
    bones *= scale[..., None]
    out: Array = np.matmul(tb.path, bones)
    out += pos[:, :1]
    return out


def paper_positions(xyz: Array, tracked: Mask, mean: Array, has: Mask, filled: Mask,
                    last_dir: Array, tolerance: float, topo: Topology
                    ) -> tuple[Array, Mask, Mask]:
    """The paper's correction (§3.2–3.3), joint by joint from the root to the leaves.

    A tracked joint keeps its position unless its distance to its (corrected) parent is more
    than ``tolerance`` off the average (``filled`` windows only): then it is set at the average
    distance along the same direction (average fit). A joint that is not tracked is estimated at
    the average distance from its parent along its parent bone's direction (limbs) or its own
    last tracked direction (Algorithm 2). ``mean, has, filled (K,B)``, ``last_dir (K,B,3)``.
    Returns positions (K,J,3) and the fitted and estimated masks (K,B).
    """
    X = xyz.copy()
    limb = limb_bones(topo)
    pb = parent_bone(topo)
    hidden = ~tracked[:, topo.bone_child] & has
    fit = np.zeros_like(hidden)
    for level in depth_levels(topo):
        c, p = topo.bone_child[level], topo.bone_parent[level]
        P = X[:, p]
        d = xyz[:, c] - P
        ln = np.sqrt(smooth.dot(d, d))
        m = mean[:, level]
        f = tracked[:, c] & has[:, level] & filled[:, level] & (np.abs(ln - m) > tolerance * m)
        fitted = P + d * (m / np.maximum(ln, 1e-9))[..., None]
        par = pb[level]
        up = unit(P - X[:, topo.bone_parent[np.maximum(par, 0)]])
        along = np.where((limb[level] & (par >= 0))[None, :, None], up, last_dir[:, level])
        est = P + along * m[..., None]
        h = hidden[:, level]
        X[:, c] = np.where(h[..., None], est, np.where(f[..., None], fitted, xyz[:, c]))
        fit[:, level] = f & ~h
    return X, fit, hidden
