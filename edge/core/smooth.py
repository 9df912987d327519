"""A bank of constant-velocity Kalman filters, one per joint coordinate, over all joints at once.

State per joint: position ``x (…,J,3)`` m and velocity ``v (…,J,3)`` m/s. The three axes share
one 2×2 covariance per joint, stored as ``P (…,J,3) = (P_pp, P_pv, P_vv)``, because they share
the motion model and an isotropic measurement noise: the 6-state filter splits exactly into
three identical 2-state filters (Bar-Shalom, *Estimation with Applications to Tracking*, §6.3).

Motion model over a step dt with white acceleration of density q (m²/s³):
    F = [[1, dt], [0, 1]],  Q = q [[dt³/3, dt²/2], [dt²/2, dt]].
The procedural form ``predict``/``innovation``/``update`` is the reference; ``KalmanBank`` is a
thin class over it (a test checks both agree, and that both agree with a per-joint 6-state
filter written with plain matrices). ``rts`` is the Rauch–Tung–Striebel backward step for the
offline smoother (``edge.core.offline``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
Rows = slice | npt.NDArray[np.intp]


if hasattr(np, "vecdot"):  # numpy ≥ 2: a third of einsum's call overhead
    def dot(a: Array, b: Array) -> Array:
        """a · b over the last axis."""
        out: Array = np.vecdot(a, b)
        return out
else:  # pragma: no cover - numpy 1.x
    def dot(a: Array, b: Array) -> Array:
        """a · b over the last axis."""
        out: Array = np.einsum("...d,...d->...", a, b)
        return out


def as_rows(rows: list[int]) -> Rows:
    """Slot rows as a slice when they are contiguous and ascending (a slice reads and writes
    views; an index array gathers copies), else as an index array."""
    if rows and rows[-1] - rows[0] == len(rows) - 1 and rows == list(range(rows[0], rows[-1] + 1)):
        return slice(rows[0], rows[-1] + 1)
    return np.array(rows, dtype=np.intp)


def index(rows: Rows) -> npt.NDArray[np.intp]:
    """Slot rows as an index array (for masking)."""
    if isinstance(rows, slice):
        return np.arange(rows.start, rows.stop, dtype=np.intp)
    return rows


def predict(x: Array, v: Array, P: Array, dt: Array | float, q: Array
            ) -> tuple[Array, Array, Array]:
    """Propagate by ``dt`` (s, scalar or (…,)) under process noise ``q`` (…,J).

    x = x + v dt;  P = F P Fᵀ + Q.
    """
    dt = np.asarray(dt, dtype=np.float64)[..., None]  # (…,1) against (…,J)
    pp, pv, vv = P[..., 0], P[..., 1], P[..., 2]
    x = x + v * dt[..., None]
    dt2 = dt * dt
    out = np.empty_like(P)
    out[..., 0] = pp + 2.0 * dt * pv + dt2 * vv + q * dt2 * dt / 3.0
    out[..., 1] = pv + dt * vv + q * dt2 / 2.0
    out[..., 2] = vv + q * dt
    return x, v, out


def innovation(x: Array, P: Array, z: Array, r2: Array) -> tuple[Array, Array, Array]:
    """Residual ``y = z - x`` (…,J,3), its variance ``S = P_pp + r²`` (…,J) per axis, and the
    squared Mahalanobis distance ``d² = |y|² / S`` (…,J), χ² with 3 degrees of freedom."""
    y = z - x
    S = P[..., 0] + r2
    d2 = dot(y, y) / S
    return y, S, d2


def update(x: Array, v: Array, P: Array, y: Array, S: Array, use: Mask
           ) -> tuple[Array, Array, Array]:
    """Measurement update where ``use`` (…,J); elsewhere the prediction stands.

    K = P Hᵀ S⁻¹ with H = [1, 0];  x = x + K y;  P = (I − K H) P.
    """
    k0 = np.where(use, P[..., 0] / S, 0.0)
    k1 = np.where(use, P[..., 1] / S, 0.0)
    x = x + k0[..., None] * y
    v = v + k1[..., None] * y
    out = np.empty_like(P)
    out[..., 0] = (1.0 - k0) * P[..., 0]
    out[..., 1] = (1.0 - k0) * P[..., 1]
    out[..., 2] = P[..., 2] - k1 * P[..., 1]
    return x, v, out


def rts(xf: Array, vf: Array, Pf: Array, xp: Array, vp: Array, Pp: Array, dt: float,
        xs: Array, vs: Array, Ps: Array) -> tuple[Array, Array, Array]:
    """One Rauch–Tung–Striebel step back in time (Rauch, Tung, Striebel 1965).

    From the filtered state at k (``xf, vf, Pf``), the prediction from k to k+1 over ``dt``
    (``xp, vp, Pp``) and the smoothed state at k+1 (``xs, vs, Ps``), the smoothed state at k:
        C = P_f Fᵀ P_p⁻¹;  x_s(k) = x_f + C (x_s(k+1) − x_p);  P_s(k) = P_f + C (P_s − P_p) Cᵀ,
    with 2×2 covariances per joint (``P (…,J,3)`` as everywhere here).
    """
    a, b, c = Pf[..., 0], Pf[..., 1], Pf[..., 2]
    p, r, s = Pp[..., 0], Pp[..., 1], Pp[..., 2]
    inv = 1.0 / np.maximum(p * s - r * r, 1e-30)
    m00, m01, m10, m11 = a + b * dt, b, b + c * dt, c  # P_f Fᵀ
    c00 = (m00 * s - m01 * r) * inv  # C = (P_f Fᵀ) P_p⁻¹
    c01 = (m01 * p - m00 * r) * inv
    c10 = (m10 * s - m11 * r) * inv
    c11 = (m11 * p - m10 * r) * inv
    dx, dv = xs - xp, vs - vp
    x = xf + c00[..., None] * dx + c01[..., None] * dv
    v = vf + c10[..., None] * dx + c11[..., None] * dv
    e0, e1, e2 = Ps[..., 0] - p, Ps[..., 1] - r, Ps[..., 2] - s  # D = P_s − P_p
    t00, t01 = c00 * e0 + c01 * e1, c00 * e1 + c01 * e2  # C D
    t10, t11 = c10 * e0 + c11 * e1, c10 * e1 + c11 * e2
    out = np.empty_like(Pf)
    out[..., 0] = a + t00 * c00 + t01 * c01  # + C D Cᵀ
    out[..., 1] = b + t00 * c10 + t01 * c11
    out[..., 2] = c + t10 * c10 + t11 * c11
    return x, v, out


def initial(z: Array, r2: Array, vel_var: float = 1.0) -> tuple[Array, Array, Array]:
    """A filter started at measurement ``z`` (…,J,3): P = diag(r², vel_var), zero velocity."""
    P = np.zeros((*z.shape[:-1], 3))
    P[..., 0] = r2
    P[..., 2] = vel_var
    return z.copy(), np.zeros_like(z), P


class KalmanBank:
    """Filters for S slots × J joints; rows are addressed by a slice (fast: views) or an index
    array. The arithmetic is ``predict``/``innovation``/``update`` above, done in place; the
    covariance is kept as three contiguous (S,J) arrays ``pp, pv, vv`` (``P`` stacks them)."""

    def __init__(self, slots: int, joints: int) -> None:
        self.x = np.zeros((slots, joints, 3))
        self.v = np.zeros((slots, joints, 3))
        self.pp = np.zeros((slots, joints))
        self.pv = np.zeros((slots, joints))
        self.vv = np.zeros((slots, joints))

    @property
    def P(self) -> Array:  # noqa: N802 - the covariance is P in the literature
        """(S,J,3) covariance entries (P_pp, P_pv, P_vv), as the procedural form keeps them."""
        return np.stack([self.pp, self.pv, self.vv], axis=-1)

    def start(self, rows: Rows, z: Array, r2: Array, vel_var: float = 1.0) -> None:
        """Start the filters of ``rows`` at measurements ``z`` (K,J,3)."""
        self.x[rows] = z
        self.v[rows] = 0.0
        self.pp[rows] = r2
        self.pv[rows] = 0.0
        self.vv[rows] = vel_var

    def predict(self, rows: Rows, dt: Array | float, q: Array) -> None:
        """x = x + v dt;  P = F P Fᵀ + Q, for ``dt`` (K,) or one float, ``q`` (K,J) or (J,)."""
        pp, pv, vv = self.pp[rows], self.pv[rows], self.vv[rows]
        if isinstance(dt, float):  # one step for every row: scalar coefficients, fewer calls
            d = dt
            a = pv * (2.0 * d)
            a += vv * (d * d)
            a += q * (d * d * d / 3.0)
            pp += a  # + 2dt·P_pv + dt²·P_vv + q dt³/3
            b = vv * d
            b += q * (0.5 * d * d)
            pv += b  # + dt·P_vv + q dt²/2
            vv += q * d  # + q dt
            x = self.x[rows]
            x += self.v[rows] * d
        else:
            e = dt[:, None]
            qd = q * e
            pp += e * (2.0 * pv + e * (vv + qd * (1.0 / 3.0)))
            pv += e * (vv + 0.5 * qd)
            vv += qd
            x = self.x[rows]
            x += self.v[rows] * e[..., None]
        if not isinstance(rows, slice):  # an index array gathered copies: write them back
            self.pp[rows], self.pv[rows], self.vv[rows], self.x[rows] = pp, pv, vv, x

    def innovation(self, rows: Rows, z: Array, r2: Array) -> tuple[Array, Array, Array]:
        """``y = z − x``, ``S = P_pp + r²`` and ``d² = |y|²/S`` for ``rows``."""
        y = z - self.x[rows]
        S = self.pp[rows] + r2
        return y, S, dot(y, y) / S

    def update(self, rows: Rows, y: Array, S: Array, use: Mask | None
               ) -> tuple[Array, Array]:
        """x = x + K y;  P = (I − K H) P, where ``use`` (all when None).

        Returns the gains ``(k0, k1)`` (K,J) applied to position and velocity (0 where unused).
        """
        pp, pv, vv = self.pp[rows], self.pv[rows], self.vv[rows]
        inv = 1.0 / S if use is None else use / S
        k0 = pp * inv
        k1 = pv * inv
        self.x[rows] += k0[..., None] * y
        self.v[rows] += k1[..., None] * y
        vv -= k1 * pv
        keep = 1.0 - k0
        pv *= keep
        pp *= keep
        if not isinstance(rows, slice):
            self.pp[rows], self.pv[rows], self.vv[rows] = pp, pv, vv
        return k0, k1

    def extrapolate(self, rows: Rows, h: Array) -> Array:
        """Positions ``h`` (K,) seconds ahead, without changing the filters: x + v h."""
        return self.x[rows] + self.v[rows] * h[:, None, None]
