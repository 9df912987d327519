"""Hold bone lengths by a weighted least-squares fit that moves each joint by its uncertainty.

Walking down the chain and scaling each bone to its learned length (``correct.hold_lengths``)
carries every descendant with each parent's correction: a 1 cm error at the hip moves the knee,
the ankle and the foot by 1 cm each, and the errors add up along the chain. Here every joint is
moved on its own, as little as its uncertainty allows, so that the bones come out at their
learned lengths (Lagrange multipliers on the linearised length constraints, Gauss–Newton):

    minimise  Σ_j |δ_j|² / w_j  +  Σ_b (ℓ_b + u_bᵀ (δ_c(b) − δ_p(b)) − L_b)² / σ_b²

with ``w_j`` the variance of joint j's position (m²), ``ℓ_b`` and ``u_b`` the length and unit
direction of bone b now, ``L_b`` its learned length and ``σ_b`` how tightly it is held. With A
the (B, 3J) Jacobian of the lengths (``+u_b`` at the child, ``−u_b`` at the parent),

    (A W Aᵀ + Σ) λ = ℓ − L,   δ = −W Aᵀ λ,

where A W Aᵀ = (N W Nᵀ) ⊙ (U Uᵀ) for the ±1 bone–joint incidence N. A joint the sensor tracks
has a small w and moves little; an estimated one has a large w and takes up the correction, so
an estimated joint never drags a tracked one. ``cap`` bounds how far any joint may move (a
tracked joint by its measurement noise). Shapes: K bodies, J joints, B = J − 1 bones.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import numpy.typing as npt

from edge.core import smooth
from edge.core.correct import Tables

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

LOOSE = 1e6  # σ_b (m) of a bone not held (no length learned yet)

try:  # the gufunc np.linalg.solve calls for one right-hand side per matrix, without its
    # checks and wrapping: half the cost of a (6,24,24) solve. For symmetric positive definite
    # stacks only — the fit's (Σ > 0 on its diagonal) and the fusion's information matrices
    # (a ridge on theirs) — where the check for a singular matrix is never needed.
    from numpy.linalg._umath_linalg import solve1 as _solve1

    def solve(M: Array, r: Array) -> Array:
        """x with M x = r, for stacks M (K,B,B) and r (K,B)."""
        x: Array = _solve1(M, r, signature="dd->d")
        return x
except ImportError:  # pragma: no cover - a numpy without it
    def solve(M: Array, r: Array) -> Array:
        """x with M x = r, for stacks M (K,B,B) and r (K,B)."""
        x = np.linalg.solve(M, r[..., None])[..., 0]
        return np.asarray(x, dtype=np.float64)


@cache
def _incidence(tb: Tables) -> Array:
    """(B,J) +1 at each bone's child, −1 at its parent."""
    n = np.zeros((tb.n_bones, tb.n_bones + 1))
    b = np.arange(tb.n_bones)
    n[b, tb.child] = 1.0
    n[b, tb.parent] = -1.0
    return n


@cache
def _pairs(tb: Tables) -> Array:
    """(J, B·B) N W Nᵀ as a linear map of the joint variances: entry (b,b′) of N W Nᵀ is
    Σ_j N[b,j] N[b′,j] w_j, so ``w @ _pairs(tb)`` gives all of them in one product."""
    inc = _incidence(tb)
    return (inc.T[:, :, None] * inc.T[:, None, :]).reshape(len(inc.T), -1)


def fit_lengths(pos: Array, w: Array, L: Array, sigma: Array, tb: Tables,
                cap: Array | None = None, iters: int = 2, pinned: Mask | None = None) -> Array:
    """Positions (K,J,3) moved so each bone comes near its length ``L`` (K,B), m.

    ``w`` (K,J) joint variances m², ``sigma`` (K,B) length tolerances m (``LOOSE``: free),
    ``cap`` (K,J) the most each joint may move, m (None: unbounded); ``pinned`` (K,J) joints
    that keep their place whatever the fit (``cap`` 0, in one step). ``iters`` Gauss–Newton
    steps (the constraint is linearised around the current bones)."""
    inc = _incidence(tb)
    B = tb.n_bones
    nwn = np.matmul(w, _pairs(tb)).reshape(len(w), B, B)  # N W Nᵀ (K,B,B)
    stiff = sigma * sigma
    out = pos
    for _ in range(iters):
        bones = out[:, tb.child_sel] - np.take(out, tb.parent, axis=1)
        ln = np.sqrt(smooth.dot(bones, bones))
        u = bones / np.maximum(ln, 1e-9)[..., None]
        M = nwn * np.matmul(u, np.swapaxes(u, -1, -2))  # (N W Nᵀ) ⊙ (U Uᵀ)
        M.reshape(len(M), B * B)[:, ::B + 1] += stiff  # the diagonal, as a view
        lam = solve(M, ln - L)  # (A W Aᵀ + Σ) λ = ℓ − L
        out = out - w[..., None] * np.matmul(inc.T, lam[..., None] * u)  # δ = −W Aᵀ λ
    if pinned is not None:
        out = np.where(pinned[..., None], pos, out)
    if cap is not None:
        d = out - pos
        n = np.sqrt(smooth.dot(d, d))
        scale = np.minimum(cap / np.maximum(n, 1e-12), 1.0)
        out = pos + d * scale[..., None]
    return out
