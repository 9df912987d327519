"""Correct a body's proportions and estimate its hidden joints (the paper's stage 1, and edge's).

Pure functions over a batch of K bodies of one topology: ``xyz (K,J,3)`` metres, ``state (K,J)``
codes from ``edge.frame``. Bones are handled as vectors ``D (K,B,3)`` from parent to child;
positions are rebuilt root to leaves with ``X = X_root + path @ D`` so a corrected bone carries
its whole subtree (paper §3.2). No I/O, no clocks, no logging.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from edge.topology import Topology

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

_LIMB_GROUPS = ("arm", "hand", "leg", "foot")


def bone_vectors(xyz: Array, topo: Topology) -> Array:
    """(K,J,3) positions → (K,B,3) bone vectors, child minus parent."""
    return xyz[:, topo.child_sel] - np.take(xyz, topo.bone_parent, axis=1)


def assemble(root: Array, bones: Array, topo: Topology) -> Array:
    """Rebuild (K,J,3) positions from the root (K,3) and bone vectors (K,B,3): X = X₀ + path·D."""
    return root[:, None, :] + np.matmul(topo.path, bones)


def lengths(bones: Array) -> Array:
    """(K,B,3) → (K,B) Euclidean lengths, m."""
    return np.sqrt(np.einsum("kbd,kbd->kb", bones, bones))


def unit(v: Array, eps: float = 1e-9) -> Array:
    """Normalise the last axis; zero vectors stay zero."""
    n = np.sqrt(np.einsum("...d,...d->...", v, v))[..., None]
    return v / np.maximum(n, eps)


def scale_to(bones: Array, length: Array, target: Array) -> Array:
    """Scale bone vectors of ``length`` (K,B) to ``target`` (K,B) along their own direction."""
    return bones * (target / np.maximum(length, 1e-9))[..., None]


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


def body_frame(xyz: Array, topo: Topology) -> tuple[Array, Mask]:
    """Rotation (K,3,3) from body to camera axes, built from the torso, and a validity mask.

    Columns: x from the left hip to the right hip, y from the pelvis up the spine, z = x × y.
    A frame whose axes are degenerate (joints on top of each other) is flagged invalid.
    """
    if len(xyz) == 1:
        return _body_frame_one(xyz[0], topo)
    o, u, left, right = topo.frame_joints
    y = xyz[:, u] - xyz[:, o]
    x = xyz[:, right] - xyz[:, left]
    ny = np.sqrt(np.einsum("kd,kd->k", y, y))
    y /= np.maximum(ny, 1e-9)[:, None]
    x -= np.einsum("kd,kd->k", x, y)[:, None] * y  # Gram–Schmidt: x ⟂ y
    nx = np.sqrt(np.einsum("kd,kd->k", x, x))
    x /= np.maximum(nx, 1e-9)[:, None]
    rot = np.empty((len(xyz), 3, 3))
    rot[:, :, 0] = x
    rot[:, :, 1] = y
    # z = x × y, written out (np.cross costs more than the rest of this function)
    rot[:, 0, 2] = x[:, 1] * y[:, 2] - x[:, 2] * y[:, 1]
    rot[:, 1, 2] = x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2]
    rot[:, 2, 2] = x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]
    ok = (ny > 0.05) & (nx > 0.02)
    return rot, ok


def _body_frame_one(xyz: Array, topo: Topology) -> tuple[Array, Mask]:
    """``body_frame`` for one body in plain floats: the same maths, a tenth of the overhead."""
    o, u, left, right = (xyz[j].tolist() for j in topo.frame_joints)
    y0, y1, y2 = u[0] - o[0], u[1] - o[1], u[2] - o[2]
    ny = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    s = 1.0 / max(ny, 1e-9)
    y0, y1, y2 = y0 * s, y1 * s, y2 * s
    x0, x1, x2 = right[0] - left[0], right[1] - left[1], right[2] - left[2]
    d = x0 * y0 + x1 * y1 + x2 * y2
    x0, x1, x2 = x0 - d * y0, x1 - d * y1, x2 - d * y2  # Gram–Schmidt: x ⟂ y
    nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    s = 1.0 / max(nx, 1e-9)
    x0, x1, x2 = x0 * s, x1 * s, x2 * s
    rot = np.array([[[x0, y0, x1 * y2 - x2 * y1],
                     [x1, y1, x2 * y0 - x0 * y2],
                     [x2, y2, x0 * y1 - x1 * y0]]])  # columns x, y, z = x × y
    return rot, np.array([ny > 0.05 and nx > 0.02])


def frame_ok(state: npt.NDArray[np.int8], topo: Topology, tracked: int) -> Mask:
    """(K,) True where all four body-frame joints have state ≥ ``tracked``."""
    if len(state) == 1:
        row = state[0]
        return np.array([min(int(row[j]) for j in topo.frame_joints) >= tracked])
    return np.all(np.take(state, topo.frame_joints, axis=1) >= tracked, axis=-1)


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


def estimate_paper(bones: Array, hidden: Mask, mean_len: Array, last_dir: Array,
                   topo: Topology) -> Array:
    """The paper's estimate (Algorithm 2) of hidden bones, root to leaves.

    A hidden limb bone takes its parent bone's current direction; any other hidden bone keeps
    its own last direction; either at the average length. ``hidden (K,B)``, ``mean_len (K,B)``,
    ``last_dir (K,B,3)`` unit vectors. Returns new bone vectors (K,B,3).
    """
    out = bones.copy()
    limb = limb_bones(topo)
    pb = parent_bone(topo)
    for level in depth_levels(topo):
        h = hidden[:, level]
        if not h.any():
            continue
        own = last_dir[:, level]
        par = pb[level]
        has_par = limb[level] & (par >= 0)
        along = np.where(has_par[None, :, None], unit(out[:, np.maximum(par, 0)]), own)
        est = along * mean_len[:, level, None]
        out[:, level] = np.where(h[..., None], est, out[:, level])
    return out


def estimate_edge(bones: Array, hidden: Mask, length: Array, body_dir: Array, rot: Array,
                  known: Mask) -> Array:
    """edge's estimate of hidden bones: keep each bone's last observed direction in the body frame.

    ``body_dir (K,B,3)`` is the unit direction last observed, expressed in body axes; ``rot
    (K,3,3)`` maps body axes to camera axes now, so a turning torso carries hidden limbs with it
    and a hidden forearm keeps its last angle. ``known (K,B)`` marks bones ever observed; hidden
    bones never observed are left as measured. Returns new bone vectors (K,B,3).
    """
    d = np.matmul(body_dir, np.swapaxes(rot, -1, -2))  # d = R · u, row-vector form
    est = d * length[..., None]
    use = hidden & known
    return np.where(use[..., None], est, bones)
