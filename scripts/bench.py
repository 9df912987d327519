"""Per-frame cost of the core, side by side in one run (see docs/performance.md).

parse / push (correct + filter) / tick (predict + hold lengths) / serialize, for 1 and 6
bodies, and the same Kalman filter written as a plain per-joint loop beside the bank; then the
rig (solve + RIG/1 text) against its first version (scripts/bench_rig.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from edge import config, importers
from edge.core import frame, topology
from edge.core.pipeline import SensorPipeline

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import bench_rig  # noqa: E402


def best(fn: Callable[[], object], n: int, repeats: int = 5) -> float:
    """Best mean time per call over ``repeats`` runs of ``n`` calls, µs."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return min(out)


class JointFilter:
    """One joint's constant-velocity Kalman filter with textbook 6-state matrices."""

    H = np.hstack([np.eye(3), np.zeros((3, 3))])

    def __init__(self, z: np.ndarray, r2: float) -> None:
        self.x = np.concatenate([z, np.zeros(3)])
        self.P = np.diag([r2] * 3 + [1.0] * 3)

    def step(self, z: np.ndarray, dt: float, q: float, r2: float) -> None:
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        Q = np.kron(q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), np.eye(3))
        self.x = F @ self.x  # x = F x
        self.P = F @ self.P @ F.T + Q  # P = F P Fᵀ + Q
        S = self.H @ self.P @ self.H.T + r2 * np.eye(3)
        K = self.P @ self.H.T @ np.linalg.inv(S)
        self.x = self.x + K @ (z - self.H @ self.x)
        self.P = (np.eye(6) - K @ self.H) @ self.P


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=2000, help="calls per measurement")
    args = ap.parse_args()
    topo = topology.get()
    recs = list(importers.laban(ROOT / "tests/data/Ges01_wavehand.csv"))
    frames = [frame.parse(r.payload) for r in recs]
    print(f"{'bodies':>6} {'parse':>9} {'push':>9} {'tick':>9} {'serialize':>10}  (µs per frame)")
    for nb in (1, 6):
        bodies = [tuple(frame.Body(str(i), f.bodies[0].xyz, f.bodies[0].state)
                        for i in range(nb)) for f in frames]
        seq = [frame.Frame(k, f.t, b) for k, (f, b) in enumerate(zip(frames, bodies,
                                                                     strict=True))]
        payloads = [frame.serialize(f) for f in seq]
        pipe = SensorPipeline(config.Pipeline(), topo)
        state = {"k": 0, "t": 0.0}

        def push() -> None:
            k = state["k"] = state["k"] + 1
            state["t"] += 1 / 30
            f = seq[int(k) % len(seq)]
            pipe.push(frame.Frame(int(k), state["t"], f.bodies), state["t"])

        for _ in range(50):
            push()
        out = pipe.tick(state["t"])
        assert out is not None
        t_parse = best(lambda: frame.parse(payloads[5]), args.n)
        t_push = best(push, args.n)
        t_tick = best(lambda: pipe.tick(state["t"] + 0.01), args.n)
        t_ser = best(lambda: frame.serialize(out), args.n)
        print(f"{nb:>6} {t_parse:>9.1f} {t_push:>9.1f} {t_tick:>9.1f} {t_ser:>10.1f}")

    # the same filter: one bank over 25 joints against 25 per-joint filter objects
    rng = np.random.default_rng(0)
    z = rng.normal(size=(topo.n_joints, 3))
    r2 = np.full(topo.n_joints, 1e-4)
    joints = [JointFilter(z[j], 1e-4) for j in range(topo.n_joints)]
    from edge.core import smooth

    bank = smooth.KalmanBank(1, topo.n_joints)
    rows = slice(0, 1)  # as the pipeline addresses one body's slot
    bank.start(rows, z[None], r2[None])
    q = np.full((1, topo.n_joints), 3.0)
    use = np.ones((1, topo.n_joints), dtype=bool)
    dt = np.array([1 / 30])

    def bank_step() -> None:
        bank.predict(rows, dt, q)
        y, S, _ = bank.innovation(rows, z[None], r2[None])
        bank.update(rows, y, S, use)

    def loop_step() -> None:
        for j, f in enumerate(joints):
            f.step(z[j], 1 / 30, 3.0, 1e-4)

    t_bank = best(bank_step, args.n)
    t_loop = best(loop_step, max(args.n // 20, 20))
    print(f"\nKalman step, 25 joints: bank {t_bank:.1f} µs, per-joint loop {t_loop:.1f} µs, "
          f"bank is {t_loop / t_bank:.1f}× faster")
    bench_rig.main(max(args.n // 5, 20))  # the rig against its first version


if __name__ == "__main__":
    main()
