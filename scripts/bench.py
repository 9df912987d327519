"""Per-frame cost of the core, side by side in one run (see docs/performance.md).

parse / push (correct + filter) / tick (predict + hold lengths) / serialize, for 1 and 6
bodies, for today's pipeline and, beside it, the pipeline as it was at commit ``BEFORE`` (loaded
from git into a temporary package, so both are measured in the same run), and the same Kalman
filter written as a plain per-joint loop beside the bank.
"""

from __future__ import annotations

import argparse
import importlib
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from edge import config, importers
from edge.core import frame, topology
from edge.core.pipeline import SensorPipeline

ROOT = Path(__file__).resolve().parents[1]
BEFORE = "2464c1e"  # the per-body pipeline, before the per-sensor rewrite


CORE = ("pipeline", "correct", "smooth", "estimate", "fit", "paper", "track")


def load_before(tmp: Path, commit: str = BEFORE) -> type[SensorPipeline] | None:
    """``SensorPipeline`` as it was at ``commit`` (its core modules that existed then, in a
    temporary package ``edge_before``; frame and topology stay today's), or None outside a git
    checkout."""
    pkg = tmp / "edge_before"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in CORE:
        try:
            src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:edge/core/{name}.py"],
                                 check=True, capture_output=True, text=True).stdout
        except (OSError, subprocess.CalledProcessError):
            if name == "pipeline":
                return None
            continue  # not there yet at that commit
        src = re.sub(r"from edge\.core import ([\w, ]+)", _local, src)
        for mod in CORE:
            src = src.replace(f"from edge.core.{mod} import", f"from edge_before.{mod} import")
        (pkg / f"{name}.py").write_text(src)
    sys.path.insert(0, str(tmp))
    module = importlib.import_module("edge_before.pipeline")
    cls: type[SensorPipeline] = module.SensorPipeline
    return cls


def _local(m: re.Match[str]) -> str:
    """``from edge.core import a, b`` → the core modules from ``edge_before``, the rest as is."""
    names = m.group(1).split(", ")
    mine = [n for n in names if n in CORE]
    rest = [n for n in names if n not in CORE]
    lines = [f"from edge.core import {', '.join(rest)}"] if rest else []
    if mine:
        lines.append(f"from edge_before import {', '.join(mine)}")
    return "\n".join(lines)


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


def measure(impl: type[SensorPipeline], frames: list[frame.Frame], nb: int, n: int,
            label: str, topo: topology.Topology) -> float:
    """Print one row (parse, push, tick, serialize µs) and return push + tick µs."""
    bodies = [tuple(frame.Body(str(i), f.bodies[0].xyz, f.bodies[0].state)
                    for i in range(nb)) for f in frames]
    seq = [frame.Frame(k, f.t, b) for k, (f, b) in enumerate(zip(frames, bodies, strict=True))]
    payloads = [frame.serialize(f) for f in seq]
    pipe = impl(config.Pipeline(), topo)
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
    t_parse = best(lambda: frame.parse(payloads[5]), n)
    t_push = best(push, n)
    t_tick = best(lambda: pipe.tick(state["t"] + 0.01), n)
    t_ser = best(lambda: frame.serialize(out), n)
    print(f"{label:>18} {nb:>6} {t_parse:>9.1f} {t_push:>9.1f} {t_tick:>9.1f} {t_ser:>10.1f}")
    return t_push + t_tick


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=2000, help="calls per measurement")
    ap.add_argument("--before", default=BEFORE, help="the commit to compare with")
    args = ap.parse_args()
    topo = topology.get()
    recs = list(importers.laban(ROOT / "tests/data/Ges01_wavehand.csv"))
    frames = [frame.parse(r.payload) for r in recs]
    with tempfile.TemporaryDirectory() as tmp:
        before = load_before(Path(tmp), args.before)
        impls: list[tuple[str, type[SensorPipeline]]] = [("after", SensorPipeline)]
        if before is not None:
            impls.insert(0, (f"before ({args.before})", before))
        print(f"{'pipeline':>18} {'bodies':>6} {'parse':>9} {'push':>9} {'tick':>9} "
              f"{'serialize':>10}  (µs per frame)")
        cost: dict[tuple[str, int], float] = {}
        for label, impl in impls:
            for nb in (1, 6):
                cost[label, nb] = measure(impl, frames, nb, args.n, label, topo)
        print("\npush + tick of a 6-body frame ÷ a 1-body frame: " + ", ".join(
            f"{label} {cost[label, 6] / cost[label, 1]:.2f}×" for label, _ in impls))
        if before is not None:
            b = f"before ({args.before})"
            print("after ÷ before, push + tick: " + ", ".join(
                f"{nb} bodies {cost['after', nb] / cost[b, nb]:.2f}×" for nb in (1, 6)))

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


if __name__ == "__main__":
    main()
