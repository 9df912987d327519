"""The Kalman bank agrees with its procedural form and with a plain per-joint 6-state filter."""

from __future__ import annotations

import numpy as np

from edge.core import smooth


def reference_filter(zs: np.ndarray, dts: np.ndarray, r2: np.ndarray, q: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """One joint, textbook matrices: state [x y z vx vy vz], H = [I 0]."""
    x = np.concatenate([zs[0], np.zeros(3)])
    P = np.diag([r2[0]] * 3 + [1.0] * 3)
    H = np.hstack([np.eye(3), np.zeros((3, 3))])
    out_x, out_P = [x.copy()], [P.copy()]
    for z, dt, r in zip(zs[1:], dts[1:], r2[1:], strict=True):
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        Q1 = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        Q = np.kron(Q1, np.eye(3))
        x = F @ x
        P = F @ P @ F.T + Q
        S = H @ P @ H.T + r * np.eye(3)
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        P = (np.eye(6) - K @ H) @ P
        out_x.append(x.copy())
        out_P.append(P.copy())
    return np.array(out_x), np.array(out_P)


def test_bank_matches_per_joint_reference() -> None:
    rng = np.random.default_rng(7)
    J, n, q = 25, 40, 3.0
    zs = rng.normal(0, 1, (n, J, 3)).cumsum(axis=0) * 0.01
    dts = rng.uniform(0.02, 0.06, n)  # irregular steps
    r2 = rng.uniform(1e-5, 1e-3, (n, J))
    bank = smooth.KalmanBank(1, J)
    rows = np.array([0])
    bank.start(rows, zs[:1], r2[:1])
    xs = [bank.x[0].copy()]
    for k in range(1, n):
        bank.predict(rows, dts[k:k + 1], np.full((1, J), q))
        y, S, _ = bank.innovation(rows, zs[k:k + 1], r2[k:k + 1])
        bank.update(rows, y, S, np.ones((1, J), dtype=bool))
        xs.append(bank.x[0].copy())
    for j in (0, 7, 24):
        ref_x, ref_P = reference_filter(zs[:, j], dts, r2[:, j], q)
        np.testing.assert_allclose(np.array(xs)[:, j], ref_x[:, :3], atol=1e-10)
        np.testing.assert_allclose(bank.v[0, j], ref_x[-1, 3:], atol=1e-9)
        np.testing.assert_allclose(bank.P[0, j], [ref_P[-1, 0, 0], ref_P[-1, 0, 3],
                                                  ref_P[-1, 3, 3]], rtol=1e-9)


def test_class_matches_procedural_form() -> None:
    rng = np.random.default_rng(3)
    z = rng.normal(size=(4, 25, 3))
    r2 = np.full((4, 25), 1e-4)
    x, v, P = smooth.initial(z, r2)
    bank = smooth.KalmanBank(6, 25)
    rows = np.array([5, 0, 2, 3])
    bank.start(rows, z, r2)
    dt = np.array([0.03, 0.05, 0.01, 0.2])
    q = np.full((4, 25), 2.0)
    x, v, P = smooth.predict(x, v, P, dt, q)
    bank.predict(rows, dt, q)
    z2 = z + 0.01
    use = rng.random((4, 25)) > 0.3
    y, S, d2 = smooth.innovation(x, P, z2, r2)
    x, v, P = smooth.update(x, v, P, y, S, use)
    y2, S2, d22 = bank.innovation(rows, z2, r2)
    bank.update(rows, y2, S2, use)
    np.testing.assert_allclose(d2, d22, rtol=1e-12)
    np.testing.assert_allclose(bank.x[rows], x, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(bank.v[rows], v, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(bank.P[rows], P, rtol=1e-12, atol=1e-15)
    assert not bank.x[[1, 4]].any()  # untouched slots stay untouched
    # a masked-out joint keeps its prediction exactly
    np.testing.assert_array_equal(x[~use], (z + 0.0)[~use])


def test_prediction_follows_constant_velocity() -> None:
    bank = smooth.KalmanBank(1, 1)
    rows = np.array([0])
    r2 = np.full((1, 1), 1e-6)
    t = np.arange(30) / 30.0
    bank.start(rows, np.zeros((1, 1, 3)), r2)
    for k in range(1, 30):
        bank.predict(rows, np.array([1 / 30]), np.full((1, 1), 1.0))
        z = np.array([[[t[k], 0.0, 0.0]]])  # 1 m/s along x
        y, S, _ = bank.innovation(rows, z, r2)
        bank.update(rows, y, S, np.ones((1, 1), dtype=bool))
    ahead = bank.extrapolate(rows, np.array([0.05]))
    assert abs(ahead[0, 0, 0] - (t[-1] + 0.05)) < 2e-3
