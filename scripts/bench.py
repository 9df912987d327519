"""The core's cost, today's code against the code at BASE, side by side in one run.

1. Per frame: parse / push (correct + filter) / tick (predict + hold lengths) / serialize, for 1
   and 6 bodies, by this checkout's ``edge.core`` and by BASE's, loaded from git into a temporary
   package (``git show BASE:edge/core/...``) so both are measured in the same process.
2. Whole process: ``edge clean`` on a 6-person recording (the sensor stand-in, 30 Hz in, 60 Hz
   out), as a subprocess, for this checkout, for BASE (its tree from ``git archive``) and for a
   plain numpy implementation of the paper's method (``scripts/paper_numpy.py``): CPU seconds
   (user + sys) minus the same program's start-up on a one-frame recording, per raw body-frame.
3. The Kalman bank against the same filter written as a per-joint loop.
4. The rig (solve + RIG/1 text) against its first version (scripts/bench_rig.py).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import subprocess
import sys
import tarfile
import tempfile
import time
import types
from collections.abc import Callable
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

from edge import config, importers
from edge.core import frame, pipeline, topology
from edge.sensors import standin

ROOT = Path(__file__).resolve().parents[1]
BASE = "2464c1e"  # the code issue 14 started from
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


def workloads(core: types.SimpleNamespace) -> dict[int, tuple[Callable[[], object], ...]]:
    """parse / push / tick / serialize with ``core``, for 1 and 6 bodies, as callables."""
    fr, topo = core.frame, core.topology.get()
    recs = list(importers.laban(ROOT / "tests/data/Ges01_wavehand.csv"))
    frames = [fr.parse(r.payload) for r in recs]
    out: dict[int, tuple[Callable[[], object], ...]] = {}
    for nb in (1, 6):
        seq = [fr.Frame(k, f.t, tuple(fr.Body(str(i), f.bodies[0].xyz, f.bodies[0].state)
                                      for i in range(nb))) for k, f in enumerate(frames)]
        payloads = [fr.serialize(f) for f in seq]
        pipe = core.pipeline.SensorPipeline(config.Pipeline(), topo)
        state = {"k": 0, "t": 0.0}

        def push(pipe: Any = pipe, seq: list[Any] = seq, state: dict[str, float] = state
                 ) -> None:
            k = state["k"] = state["k"] + 1
            state["t"] += 1 / 30
            f = seq[int(k) % len(seq)]
            pipe.push(fr.Frame(int(k), state["t"], f.bodies), state["t"])

        for _ in range(50):
            push()
        result = pipe.tick(state["t"])
        assert result is not None
        out[nb] = (lambda p=payloads[5]: fr.parse(p), push,
                   lambda pipe=pipe, state=state: pipe.tick(state["t"] + 0.01),
                   lambda r=result: fr.serialize(r))
    return out


def side_by_side(then: dict[int, tuple[Callable[[], object], ...]],
                 now: dict[int, tuple[Callable[[], object], ...]], n: int, repeats: int
                 ) -> tuple[dict[int, list[float]], dict[int, list[float]]]:
    """Best µs per call of each workload, the two codes' runs interleaved (one run of BASE's,
    one of today's, ``repeats`` times) so that the machine's load hits both alike."""
    t_then: dict[int, list[float]] = {nb: [] for nb in then}
    t_now: dict[int, list[float]] = {nb: [] for nb in now}
    for nb, fns in then.items():
        for a, b in zip(fns, now[nb], strict=True):
            ra, rb = [], []
            for _ in range(repeats):
                ra.append(best(a, n, 1))
                rb.append(best(b, n, 1))
            t_then[nb].append(min(ra))
            t_now[nb].append(min(rb))
    return t_then, t_now


def recording(path: Path, bodies: int, seconds: float) -> int:
    """A stand-in recording: ``bodies`` people at 30 Hz, arrivals 20–30 ms after capture."""
    stand_in, rng = standin.StandIn(bodies), random.Random(0)
    n = int(seconds * 30)
    with path.open("w") as f:
        for k in range(n):
            payload = frame.serialize(stand_in.frame_at(k / 30)).decode()
            f.write(json.dumps({"t": round(k / 30 + 0.02 + rng.uniform(0, 0.01), 6),
                                "topic": "skeleton/raw/bench", "payload": payload}) + "\n")
    return n


def cpu_of(argv: list[str], env: dict[str, str] | None = None) -> float:
    """CPU seconds (user + sys) of one run of ``argv`` as a child process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(argv, check=True, env=env, stdout=subprocess.DEVNULL, cwd=tempfile.gettempdir())
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def whole_process(work: Path, seconds: float, repeats: int, base: str = BASE
                  ) -> dict[str, tuple[float, float]]:
    """µs of CPU per raw body-frame, start-up subtracted (best and worst of ``repeats``)."""
    rec, one = work / "six.jsonl", work / "one.jsonl"
    n = recording(rec, 6, seconds) * 6
    one.write_text(rec.read_text().splitlines()[0] + "\n")
    tree = work / "tree"
    tar = subprocess.run(["git", "archive", base, "edge"], cwd=ROOT, capture_output=True,
                         check=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(tree, filter="data")
    py = sys.executable
    env_base = {**os.environ, "PYTHONPATH": str(tree)}
    env_now = {**os.environ, "PYTHONPATH": str(ROOT)}
    runs: dict[str, tuple[list[str], dict[str, str]]] = {
        "paper (numpy)": ([py, str(ROOT / "scripts/paper_numpy.py")], env_now),
        f"edge clean at {base}": ([py, "-m", "edge", "clean"], env_base),
        "edge clean now": ([py, "-m", "edge", "clean"], env_now),
    }
    got: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(repeats):  # interleaved, so machine load hits each alike
        for name, (argv, env) in runs.items():
            start = cpu_of([*argv, str(one), str(work / "o1.jsonl")], env)
            full = cpu_of([*argv, str(rec), str(work / "o.jsonl")], env)
            got[name].append((full - start) / n * 1e6)
    return {k: (min(v), max(v)) for k, v in got.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=2000, help="calls per measurement")
    ap.add_argument("--base", default=BASE, help="the commit to compare with (its whole core)")
    ap.add_argument("--seconds", type=float, default=60.0,
                    help="length of the 6-person recording for the whole-process run")
    ap.add_argument("--repeats", type=int, default=3, help="whole-process runs of each")
    ap.add_argument("--repeats-per-frame", type=int, default=7,
                    help="interleaved runs of each per-frame measurement")
    args = ap.parse_args()
    topo = topology.get()
    with tempfile.TemporaryDirectory(prefix="edge-bench-") as tmp:
        then, now = side_by_side(
            workloads(bench_rig.base_core(args.base, Path(tmp), ("frame", "topology", "pipeline"))),
            workloads(types.SimpleNamespace(frame=frame, topology=topology, pipeline=pipeline)),
            args.n, args.repeats_per_frame)
        cols = ("parse", "push", "tick", "serialize")
        print(f"µs per frame, best of {args.repeats_per_frame} × {args.n} calls, interleaved: "
              f"{args.base} → now (speed-up)", flush=True)
        print(f"{'bodies':>6} " + " ".join(f"{c:>22}" for c in cols))
        for nb in (1, 6):
            cells = [f"{a:7.1f} → {b:6.1f} ({a / b:4.1f}×)" for a, b in
                     zip(then[nb], now[nb], strict=True)]
            print(f"{nb:>6} " + " ".join(f"{c:>22}" for c in cells))
        print(f"{'6 / 1':>6} " + " ".join(
            f"{then[6][i] / then[1][i]:11.1f}× → {now[6][i] / now[1][i]:4.1f}×" for i in range(4)))
        frame_then, frame_now = (sum(then[6]) + sum(then[6][2:])) / 6, (
            sum(now[6]) + sum(now[6][2:])) / 6
        print(f"per raw body-frame, 6 bodies (parse + push + 2 × (tick + serialize)) / 6: "
              f"{frame_then:.1f} → {frame_now:.1f} µs", flush=True)

        print(f"\nedge clean as a whole process, 6 people × {args.seconds:g} s at 30 Hz in, "
              f"60 Hz out: CPU µs per raw body-frame, start-up subtracted "
              f"(best–worst of {args.repeats})")
        res = whole_process(Path(tmp), args.seconds, args.repeats, args.base)
        paper = res["paper (numpy)"][0]
        for name, (lo, hi) in res.items():
            print(f"  {name:<24} {lo:7.1f}–{hi:<7.1f} paper/this {paper / lo:4.1f}×", flush=True)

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
