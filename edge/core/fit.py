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

LOOSE = 1e6  # σ_b (m) of a bone not held (no length learned yet)


@cache
def _incidence(tb: Tables) -> Array:
    """(B,J) +1 at each bone's child, −1 at its parent."""
    n = np.zeros((tb.n_bones, tb.n_bones + 1))
    b = np.arange(tb.n_bones)
    n[b, tb.child] = 1.0
    n[b, tb.parent] = -1.0
    return n


def fit_lengths(pos: Array, w: Array, L: Array, sigma: Array, tb: Tables,
                cap: Array | None = None, iters: int = 2) -> Array:
    """Positions (K,J,3) moved so each bone comes near its length ``L`` (K,B), m.

    ``w`` (K,J) joint variances m², ``sigma`` (K,B) length tolerances m (``LOOSE``: free),
    ``cap`` (K,J) the most each joint may move, m (None: unbounded). ``iters`` Gauss–Newton
    steps (the constraint is linearised around the current bones)."""
    inc = _incidence(tb)
    nwn = np.matmul(inc * w[:, None, :], inc.T)  # N W Nᵀ (K,B,B)
    B = tb.n_bones
    out = pos
    for _ in range(iters):
        bones = out[:, tb.child_sel] - np.take(out, tb.parent, axis=1)
        ln = np.sqrt(smooth.dot(bones, bones))
        u = bones / np.maximum(ln, 1e-9)[..., None]
        M = nwn * np.matmul(u, np.swapaxes(u, -1, -2))  # (N W Nᵀ) ⊙ (U Uᵀ)
        M.reshape(len(M), B * B)[:, ::B + 1] += sigma * sigma  # the diagonal, as a view
        lam = np.linalg.solve(M, (ln - L)[..., None])  # (A W Aᵀ + Σ) λ = ℓ − L
        delta = -w[..., None] * np.matmul(inc.T, lam * u)  # δ = −W Aᵀ λ
        out = out + delta
    if cap is not None:
        d = out - pos
        n = np.sqrt(smooth.dot(d, d))
        scale = np.minimum(cap / np.maximum(n, 1e-12), 1.0)
        out = pos + d * scale[..., None]
    return out
