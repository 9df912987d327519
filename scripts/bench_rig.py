"""The rig's cost per corrected frame (solve + RIG/1 text), today's code against the code at
BASE (the ``rig`` branch as it was first finished), side by side in one run, 1 and 6 bodies.

BASE's ``edge/core`` is loaded from git (``git archive BASE edge/core``) as the package
``edge_at_<commit>.core``, so both run in the same process on the same frames. Each cost is the best
of 5 runs; the ratio's range is over those runs, paired.
"""

from __future__ import annotations

import importlib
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

from edge import config, importers
from edge.core import frame, pipeline, rig, rigframe, topology

ROOT = Path(__file__).resolve().parents[1]
BASE = "886f530"  # the rig branch finished: rig.py, rigone.py (floats up to 4 bodies)


def runs(fn: Callable[[], object], n: int, repeats: int = 5) -> list[float]:
    """Mean time per call of each of ``repeats`` runs of ``n`` calls, µs."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n * 1e6)
    return out


def base_core(base: str, into: Path, modules: tuple[str, ...] = ("rig", "rigframe")
              ) -> types.SimpleNamespace:
    """``base``'s ``edge.core`` as the package ``edge_at_<base>.core`` (imports rewritten),
    ``modules`` loaded; scripts/bench.py loads its frame, topology and pipeline the same way.
    One package name per commit, so two commits' cores can be loaded in one process."""
    name = "edge_at_" + "".join(c if c.isalnum() else "_" for c in base)
    tar = subprocess.run(["git", "archive", base, "edge/core"], cwd=ROOT, capture_output=True,
                         check=True).stdout
    with tarfile.open(fileobj=BytesIO(tar)) as t:
        t.extractall(into, filter="data")
    pkg = into / name
    (into / "edge").rename(pkg)
    (pkg / "__init__.py").write_text("")
    for f in pkg.rglob("*.py"):
        f.write_text(f.read_text().replace("edge.core", f"{name}.core"))
    sys.path.insert(0, str(into))
    return types.SimpleNamespace(**{m: importlib.import_module(f"{name}.core.{m}")
                                    for m in modules})


def corrected(nb: int) -> frame.Frame:
    """A corrected frame of ``nb`` copies of a real body (MSR Labanotation, through the
    pipeline)."""
    recs = list(importers.laban(ROOT / "tests/data/Ges01_wavehand.csv"))
    raw = [frame.parse(r.payload) for r in recs]
    pipe = pipeline.SensorPipeline(config.Pipeline(), topology.get())
    t = 0.0
    for k, f in enumerate(raw[:60]):
        t += 1 / 30
        body = f.bodies[0]
        pipe.push(frame.Frame(k, t, tuple(frame.Body(str(i), body.xyz, body.state)
                                          for i in range(nb))), t)
    out = pipe.tick(t)
    assert out is not None and len(out.bodies) == nb
    return out


def same(a: bytes, b: bytes) -> None:
    """Two RIG/1 texts carry the same lines and numbers (up to the last digit's rounding, and
    a zero's sign)."""
    la, lb = a.decode().split(), b.decode().split()
    assert len(la) == len(lb), "RIG/1 text differs from BASE's"
    for x, y in zip(la, lb, strict=True):
        try:
            assert abs(float(x) - float(y)) <= 1.5e-6, (x, y)
        except ValueError:
            assert x == y, (x, y)


def workload(rig_mod: Any, text_mod: Any, out: frame.Frame) -> tuple[Callable[[], object], ...]:
    """solve, text and both as callables; each solve a new frame time (the hold path, live)."""
    rigger = rig_mod.Rig()
    clock = {"t": out.t}

    def solve() -> Any:
        clock["t"] += 1 / 60
        return rigger.update(frame.Frame(out.seq, clock["t"], out.bodies))

    solve()
    rf = solve()

    def both() -> object:
        return text_mod.serialize(solve())

    return solve, lambda: text_mod.serialize(rf), both


def main(n: int = 400) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        then = base_core(BASE, Path(tmp))
        print(f"\nrig per corrected frame, {BASE} (before) against this checkout (after), µs "
              "(best of 5; ratio range over the runs)")
        print(f"{'bodies':>6} {'':>7} {'solve':>9} {'text':>9} {'both':>9}")
        res: dict[int, list[float]] = {}
        for nb in (1, 6):
            out = corrected(nb)
            for name, mods in (("before", (then.rig, then.rigframe)), ("after", (rig, rigframe))):
                fns = workload(*mods, out)
                if name == "after":  # the same numbers as before, to the wire's precision
                    same(workload(then.rig, then.rigframe, out)[2](), fns[2]())
                times = [runs(f, max(1, n // (10 if name == "before" else 1))) for f in fns]
                res.setdefault(nb, []).append(min(times[2]))
                res[(nb, name)] = times[2]  # type: ignore[index]
                print(f"{nb:>6} {name:>7} " + " ".join(f"{min(x):>9.1f}" for x in times))
            before, after = res[(nb, "before")], res[(nb, "after")]  # type: ignore[index]
            ratios = sorted(x / y for x, y in zip(before, after, strict=True))
            print(f"{nb:>6} {'':>7} after is {min(before) / min(after):.1f}× faster "
                  f"(runs {ratios[0]:.1f}–{ratios[-1]:.1f}×)")
        print(f"6 bodies cost {res[6][1] / res[1][1]:.2f}× one body after "
              f"({res[6][0] / res[1][0]:.2f}× before)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 400)
