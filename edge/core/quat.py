"""Unit quaternions as arrays: ``(..., 4)`` float64 in ``(w, x, y, z)`` order, Hamilton product.

Every function broadcasts over leading axes, so a whole skeleton (bodies × bones) is one call.
A quaternion ``q`` rotates a vector ``v`` as ``q v q*``; ``mul(a, b)`` applies ``b`` first.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Arr = npt.NDArray[np.float64]

EPS = 1e-12


# ε_ijk (Levi-Civita) and the Hamilton product's structure constants H_ijk, so that one einsum
# call does a whole product: an elementwise formula costs ~30 small numpy calls, 5-7× slower on
# the (bodies × bones) arrays the rig uses.
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_HAM = np.zeros((4, 4, 4))  # (a ⊗ b)_i = Σ_jk H_ijk a_j b_k
for _j, _k, _i, _sign in (
        (0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1),
        (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1), (3, 2, 1, -1),
        (0, 2, 2, 1), (2, 0, 2, 1), (3, 1, 2, 1), (1, 3, 2, -1),
        (0, 3, 3, 1), (3, 0, 3, 1), (1, 2, 3, 1), (2, 1, 3, -1)):
    _HAM[_i, _j, _k] = _sign


def cross(a: Arr, b: Arr) -> Arr:
    """``a × b`` over the last axis: ``(a × b)_i = Σ_jk ε_ijk a_j b_k``."""
    out: Arr = np.einsum("ijk,...j,...k->...i", _EPS, a, b)
    return out


def mul(a: Arr, b: Arr) -> Arr:
    """Hamilton product ``a ⊗ b`` (rotate by b, then by a):
    ``(aw bw − a·b, aw b + bw a + a × b)``."""
    out: Arr = np.einsum("ijk,...j,...k->...i", _HAM, a, b)
    return out


def conj(q: Arr) -> Arr:
    """The inverse of a unit quaternion: ``(w, -x, -y, -z)``."""
    out: Arr = q * np.array([1.0, -1.0, -1.0, -1.0])
    return out


def rotate(q: Arr, v: Arr) -> Arr:
    """``q v q*`` for vectors ``v (..., 3)``: ``v + 2w (u×v) + 2 u×(u×v)`` with ``u = q.xyz``."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def normalize(q: Arr) -> Arr:
    """``q / |q|`` (a zero quaternion becomes the identity)."""
    n2 = np.einsum("...i,...i->...", q, q)[..., None]
    if (n2 > EPS * EPS).all():
        out: Arr = q / np.sqrt(n2)
        return out
    ident = np.zeros_like(q)
    ident[..., 0] = 1.0
    return np.where(n2 > EPS * EPS, q / np.sqrt(np.maximum(n2, EPS * EPS)), ident)


def from_matrix(m: Arr) -> Arr:
    """Rotation matrices ``(..., 3, 3)`` → unit quaternions with ``w >= 0`` (Shepperd: the
    largest of ``w², x², y², z²`` picks the branch, so no division by a small number)."""
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    cand = np.stack((
        np.stack((1 + m00 + m11 + m22, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                  m[..., 1, 0] - m[..., 0, 1]), -1),
        np.stack((m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                  m[..., 0, 2] + m[..., 2, 0]), -1),
        np.stack((m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                  m[..., 1, 2] + m[..., 2, 1]), -1),
        np.stack((m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                  m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22), -1),
    ), axis=-2)  # (..., 4, 4): row k is 4·q·q_k, largest when |q_k| is
    diag = np.stack((1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                     1 - m00 - m11 + m22), -1)
    k = np.argmax(diag, axis=-1)
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = normalize(q)
    return np.where(q[..., :1] < 0, -q, q)


def to_matrix(q: Arr) -> Arr:
    """Unit quaternions → rotation matrices ``(..., 3, 3)``."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack((
        np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
        np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
        np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
    ), axis=-2)


def arc(a: Arr, b: Arr) -> Arr:
    """The shortest rotation taking unit vector ``a`` to unit vector ``b``:
    ``normalize(1 + a·b, a×b)``; for ``b = -a`` a half turn about an axis ⊥ a."""
    dot = np.einsum("...i,...i->...", a, b)[..., None]
    q = np.concatenate((1.0 + dot, cross(a, b)), axis=-1)
    flat = 1.0 + dot <= 1e-9
    if flat.any():  # opposite vectors: any axis ⊥ a; take a × x̂, or a × ŷ when a is along x
        alt = cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
        q = np.where(flat, np.concatenate((np.zeros_like(dot), alt), axis=-1), q)
    return normalize(q)


def about(axis: Arr, angle: Arr) -> Arr:
    """Rotation by ``angle`` (rad, ``(...)``) about unit ``axis (..., 3)``."""
    h = 0.5 * angle[..., None]
    return np.concatenate((np.cos(h), np.sin(h) * axis), axis=-1)


def twist_angle(q: Arr, axis: Arr) -> Arr:
    """The signed angle (rad, in (-π, π]) of ``q``'s twist about unit ``axis``:
    ``2 atan2(q.xyz·axis, q.w)`` after putting ``q`` in the ``w >= 0`` hemisphere."""
    q = np.where(q[..., :1] < 0, -q, q)
    return np.asarray(2.0 * np.arctan2(np.sum(q[..., 1:] * axis, axis=-1), q[..., 0]))


def align(q: Arr, ref: Arr) -> Arr:
    """``q`` or ``-q`` (the same rotation), whichever is nearer ``ref`` (``q·ref >= 0``)."""
    return np.where(np.sum(q * ref, axis=-1, keepdims=True) < 0, -q, q)


def angle(a: Arr, b: Arr) -> Arr:
    """The rotation angle (rad) between unit quaternions ``a`` and ``b``: ``2 acos|a·b|``."""
    d = np.abs(np.sum(a * b, axis=-1))
    return np.asarray(2.0 * np.arccos(np.clip(d, 0.0, 1.0)))
