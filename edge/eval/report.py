"""The quality report of ``edge eval``: clips, methods side by side, tables and plots.

A *clip* is one mocap take seen by the simulated Kinect from one viewpoint with one seed. The
tuning set is CMU 01_01 from three viewpoints; the held-out set is CMU 131_01 (another subject,
another skeleton file) from three other viewpoints with other seeds; ``--bvh`` adds any other
files. Every method runs on the same raw records and ticks on the same 60 Hz grid
(``edge.core.clean.run`` or ``baselines.run``). Real Kinect v2 recordings, which have no truth, get
the truth-free metrics. Everything is deterministic: seeds are fixed, clocks are the records'.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from edge import config, importers
from edge.core import frame, topology
from edge.core.pipeline import SensorPipeline
from edge.core.recording import Record
from edge.eval import bvh, metrics, simulate
from edge.eval.methods import METHODS, mean_rows, runners

if TYPE_CHECKING:
    from edge.eval import suite
    from edge.eval.withheld import RealResult

Array = npt.NDArray[np.float64]

TRUTH_COLUMNS = (
    ("err_mm", "error mm"), ("p95_mm", "p95 mm"), ("tracked_mm", "tracked mm"),
    ("hidden_mm", "hidden mm"), ("inferred_mm", "inferred mm"),
    ("untracked_mm", "not tracked mm"),
    ("jitter_mm", "jitter mm"), ("bone_pct", "bone var %"), ("bone_worst_pct", "worst bone %"),
    ("age_ms", "age ms"), ("rate_hz", "rate Hz"), ("max_gap_ms", "max gap ms"), ("bad", "bad"),
)
FREE_COLUMNS = (
    ("jitter_mm", "jitter mm"), ("bone_pct", "bone var %"), ("bone_worst_pct", "worst bone %"),
    ("jumps_per_min", "jumps /min"), ("rate_hz", "rate Hz"), ("max_gap_ms", "max gap ms"),
    ("bad", "bad"),
)


@dataclass(frozen=True)
class ClipSpec:
    """Which mocap, from where, with which seed, and how much of it (s; None: all)."""

    bvh: Path
    seed: int
    scene: simulate.Scene
    start: float = 0.0
    duration: float | None = None

    @property
    def name(self) -> str:
        return f"{self.bvh.stem} az {self.scene.azimuth:+.0f}° seed {self.seed}"


@dataclass(frozen=True)
class Clip:
    """A simulated clip: the raw records and the truth kept aside."""

    spec: ClipSpec
    records: list[Record]
    truth: simulate.Truth


def shared_data() -> Path | None:
    """The shared data directory: ``$EDGE_SHARED_DATA``, else ``../shared/data`` beside the repo."""
    env = os.environ.get("EDGE_SHARED_DATA")
    path = Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"
    return path if path.is_dir() else None


def default_specs(quick: bool = False, data: Path | None = None) -> dict[str, list[ClipSpec]]:
    """The tuning and held-out sets (empty when the mocap files are not there)."""
    root = (data or shared_data() or Path("/nonexistent")) / "mocap" / "cmu_bvh"
    tune, held = root / "cmu_01_01.bvh", root / "cmu_scaled_131_01.bvh"
    dur = 8.0 if quick else None
    out: dict[str, list[ClipSpec]] = {"tuning": [], "held-out": []}
    if tune.exists():
        views = [(1, 0.0), (2, 60.0), (5, -40.0)][: 1 if quick else 3]
        out["tuning"] = [ClipSpec(tune, s, simulate.Scene(azimuth=a), 0.0, dur) for s, a in views]
    if held.exists():
        views = [(3, 30.0), (4, -60.0), (6, 150.0)][: 1 if quick else 3]
        out["held-out"] = [ClipSpec(held, s, simulate.Scene(azimuth=a), 0.0, dur)
                           for s, a in views]
    return out


def extra_specs(paths: Iterable[Path], quick: bool = False) -> list[ClipSpec]:
    """Clips for user-given BVH files: three viewpoints each, seeds 101…, other turning."""
    specs = []
    dur = 8.0 if quick else None
    for i, path in enumerate(paths):
        for j, az in enumerate((20.0, -75.0, 120.0)[: 1 if quick else 3]):
            scene = simulate.Scene(azimuth=az, turn=55.0 + 10.0 * j, turn_period=7.0 + 2.0 * j,
                                   turn_phase=1.0 + j)
            specs.append(ClipSpec(Path(path), 101 + 10 * i + j, scene, 0.0, dur))
    return specs


def simulate_clip(spec: ClipSpec) -> Clip:
    """Load the mocap, cut it, and run the simulated Kinect."""
    motion = bvh.load(spec.bvh)
    world = bvh.kinect_joints(motion)
    a = round(spec.start / motion.dt)
    b = len(world) if spec.duration is None else min(len(world),
                                                     a + round(spec.duration / motion.dt))
    records, truth = simulate.simulate(world[a:b], motion.dt, spec.seed, spec.scene)
    return Clip(spec, records, truth)


@dataclass
class Evaluation:
    """Results: per set, per method, the mean over its clips (and per clip)."""

    sets: dict[str, dict[str, dict[str, float]]] = dataclasses.field(default_factory=dict)
    clips: dict[str, dict[str, dict[str, float]]] = dataclasses.field(default_factory=dict)
    real: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    real_names: list[str] = dataclasses.field(default_factory=list)
    outputs: dict[str, list[Record]] = dataclasses.field(default_factory=dict)
    example: Clip | None = None
    cost: dict[str, float] = dataclasses.field(default_factory=dict)
    withheld: RealResult | None = None  # the judge on real data (edge.eval.withheld)
    family: suite.Result | None = None
    multi: str = ""  # the several-sensors section (edge.eval.fusion), Markdown


def _quiet(_message: str) -> None:
    """A log that says nothing."""


def evaluate(specs: dict[str, list[ClipSpec]], cfg: config.Config,
             log: Callable[[str], None] = _quiet) -> Evaluation:
    """Run every method on every clip; keep the first clip's outputs for the plots."""
    ev = Evaluation()
    run = runners(cfg)
    for set_name, clip_specs in specs.items():
        per_method: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
        for spec in clip_specs:
            clip = simulate_clip(spec)
            log(f"  {set_name}: {spec.name} ({clip.truth.t[-1]:.1f} s, "
                f"{len(clip.records)} raw frames)")
            for m in METHODS:
                out = run[m](clip.records)
                res = metrics.with_truth(metrics.track(out), clip.truth, cfg.pipeline.rate)
                per_method[m].append(res)
                ev.clips.setdefault(f"{set_name}: {spec.name}", {})[m] = res
                if ev.example is None or ev.example is clip:
                    ev.example = clip
                    ev.outputs[m] = out
        if clip_specs:
            ev.sets[set_name] = {m: mean_rows(rows) for m, rows in per_method.items()}
    return ev


def real_recordings(data: Path | None) -> list[tuple[str, list[Record]]]:
    """Real Kinect v2 recordings: the shared MSR Labanotation and NTU RGB+D files, else the
    Labanotation clips bundled with edge."""
    found: list[tuple[str, list[Record]]] = []
    if data is not None:
        for path in sorted((data / "kinect_v2" / "msr_labanotation").glob("*.csv")):
            found.append((path.stem, list(importers.laban(path))))
        for path in sorted((data / "kinect_v2" / "ntu_rgbd").glob("*.skeleton")):
            found.append((path.stem, list(importers.ntu(path))))
    if not found:
        bundled = Path(__file__).resolve().parents[1] / "data"
        for path in sorted(bundled.glob("*.csv")):
            found.append((path.stem, list(importers.laban(path))))
    return found


def evaluate_real(ev: Evaluation, recordings: list[tuple[str, list[Record]]],
                  cfg: config.Config) -> None:
    """Truth-free metrics of every method on real recordings (first body of each frame)."""
    run = runners(cfg)
    per_method: dict[str, list[dict[str, float]]] = {m: [] for m in METHODS}
    for name, recs in recordings:
        first = next((b.id for r in recs for b in frame.parse(r.payload).bodies), None)
        if first is None:
            continue
        ev.real_names.append(name)
        for m in METHODS:
            tr = metrics.track(run[m](recs), body=first)
            if len(tr.tau) > 2:
                per_method[m].append(metrics.stream(tr, cfg.pipeline.rate))
    if ev.real_names:
        ev.real = {m: mean_rows(rows) for m, rows in per_method.items() if rows}


def measure_cost(clip: Clip, cfg: config.Config, repeats: int = 3) -> dict[str, float]:
    """Mean CPU time of push and tick for one body on a clip, µs (best of ``repeats``)."""
    frames = [(frame.parse(r.payload), r.t) for r in clip.records]
    best_push = best_tick = math.inf
    for _ in range(repeats):
        pipe = SensorPipeline(cfg.pipeline, topology.get())
        push = tick = 0.0
        for fr, arrival in frames:
            t0 = time.thread_time()
            pipe.push(fr, arrival)
            t1 = time.thread_time()
            pipe.tick(arrival + 0.005)
            pipe.tick(arrival + 0.02)
            t2 = time.thread_time()
            push, tick = push + (t1 - t0), tick + (t2 - t1) / 2
        best_push = min(best_push, push / len(frames) * 1e6)
        best_tick = min(best_tick, tick / len(frames) * 1e6)
    return {"push_us": best_push, "tick_us": best_tick}


def _fmt(value: float) -> str:
    if not math.isfinite(value):
        return "–"
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.1f}"


def table(rows: dict[str, dict[str, float]], columns: tuple[tuple[str, str], ...]) -> str:
    """A Markdown table: one row per method, one column per metric."""
    head = "| method | " + " | ".join(c[1] for c in columns) + " |"
    rule = "|---|" + "---:|" * len(columns)
    body = [f"| {m} | " + " | ".join(_fmt(r[c[0]]) for c in columns) + " |"
            for m, r in rows.items()]
    return "\n".join([head, rule, *body])


def render(ev: Evaluation) -> str:
    """The whole report as Markdown text."""
    parts = []
    if ev.withheld is not None and ev.withheld.table:
        from edge.eval import withheld

        parts.append("### Real Kinect v2 recordings: error at display time on the withheld "
                     "frames\n\n" + withheld.render(ev.withheld))
    for set_name, rows in ev.sets.items():
        names = [c.split(": ", 1)[1] for c in ev.clips if c.startswith(set_name + ":")]
        parts.append(f"### Simulated Kinect, {set_name} set ({'; '.join(names)})\n\n"
                     + table(rows, TRUTH_COLUMNS))
    if ev.real:
        parts.append(f"### Real Kinect v2 recordings, no truth ({len(ev.real_names)}: "
                     f"{', '.join(ev.real_names)})\n\n" + table(ev.real, FREE_COLUMNS))
    if ev.family is not None and ev.family.rows:
        from edge.eval import suite

        parts.append("### The simulator family\n\n" + suite.render(ev.family)
                     + "\n#### Every method on every setting\n\n"
                     + suite.render_detail(ev.family))
        if ev.family.multi:
            parts.append("### Multi-sensor scenes, each sensor alone (error at display time, "
                         "mm, against the truth in that sensor's camera space)\n\n"
                         + suite.render_multi(ev.family))
    if ev.cost:
        parts.append(f"Per-frame cost, one body, 25 joints: push {ev.cost['push_us']:.0f} µs, "
                     f"tick {ev.cost['tick_us']:.0f} µs (CPU time, best of 3).")
    if ev.multi:
        parts.append(ev.multi.strip())
    return "\n\n".join(parts) + "\n"


def run_report(out: Path, bvh_files: list[Path], quick: bool = False,
               cfg: config.Config | None = None, data: Path | None = None,
               log: Callable[[str], None] = _quiet,
               real: bool = True, family: bool = True, jobs: int = 1) -> Evaluation:
    """Evaluate, write ``report.md`` into ``out``, and return the results (the PNGs are
    ``edge.eval.plots.write_all``'s, which reads these results).
    ``family``: also score every method over the simulator family (``edge.eval.suite``) and,
    unless ``quick``, each sensor of the multi-sensor scenes; on ``jobs`` processes."""
    cfg = cfg or config.Config()
    data = data or shared_data()
    specs = default_specs(quick, data)
    if bvh_files:
        specs["extra"] = extra_specs(bvh_files, quick)
    specs = {k: v for k, v in specs.items() if v}
    ev = evaluate(specs, cfg, log)
    if real:
        from edge.eval import withheld

        caps = withheld.captures(data)
        if caps:
            log(f"  withheld frames of {len(caps)} real recordings")
            ev.withheld = withheld.evaluate(caps, cfg, log=log)
        recordings = real_recordings(data)
        if recordings:
            log(f"  real recordings: {len(recordings)}")
            evaluate_real(ev, recordings, cfg)
    if family:
        from edge.eval import family as fam
        from edge.eval import suite

        ev.family = suite.evaluate(fam.family(quick, data), cfg, log=log, jobs=jobs)
        if not quick:
            from edge.eval import multi

            suite.evaluate_multi(multi.settings(), cfg, ev.family, log=log, jobs=jobs)
    if ev.example is not None:
        ev.cost = measure_cost(ev.example, cfg)
    from edge.eval import fusion as fusion_eval

    ev.multi = fusion_eval.run(data, cfg, quick, log)  # several sensors (docs/fusion.md)
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(render(ev))
    return ev
