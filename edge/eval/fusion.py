"""``edge eval``'s multi-sensor part: calibration and fused accuracy on simulated scenes.

Each scene (``edge.eval.views``) is the same mocap seen by two or three simulated Kinects 60–120°
apart, with independent noise, their own clocks and latencies, one mounted upside-down in one
scene and one knocked mid-recording in another. Reported per scene:

* calibration: rotation (°) and translation (mm) error of every non-reference sensor 10 s after
  its first frame, the time until it stays within 2° and 30 mm, and after a bump the time until
  it is back within them;
* accuracy at display time, hidden-joint error and jitter of the fused stream (against the truth
  in the reference sensor's space) beside each sensor's own edge output (against its own truth)
  and the baselines run on the reference sensor.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import clean, frame, fuse
from edge.core.calibrate import Pose
from edge.core.recording import Record
from edge.eval import baselines, bvh, metrics
from edge.eval import views as multi

ROT_OK, MM_OK = 2.0, 30.0


@dataclass(frozen=True)
class MultiSpec:
    """One multi-sensor scene."""

    name: str
    bvh: Path
    views: tuple[multi.View, ...]
    seed: int
    duration: float | None = None


def default_specs(data: Path | None, quick: bool = False) -> list[MultiSpec]:
    root = (data or Path("/nonexistent")) / "mocap" / "cmu_bvh"
    walk, held = root / "cmu_01_01.bvh", root / "cmu_scaled_131_01.bvh"
    dur = 14.0 if quick else None
    specs = []
    if walk.exists():
        specs += [
            MultiSpec("2 sensors 90° apart", walk, (multi.View("a"), multi.View(
                "b", azimuth=90.0, latency=0.04, clock=321.0)), 11, dur),
            MultiSpec("2 sensors 60°, b upside-down", walk, (multi.View("a"), multi.View(
                "b", azimuth=-60.0, latency=0.03, clock=-50.0, upside_down=True)), 12, dur),
        ]
        if not quick:
            specs += [
                MultiSpec("3 sensors 0/120/-120°", walk, (multi.View("a"), multi.View(
                    "b", azimuth=120.0, latency=0.035, clock=9.0), multi.View(
                    "c", azimuth=-120.0, distance=3.5, latency=0.025, clock=77.0)), 13),
                MultiSpec("2 sensors 100°, b bumped at 12 s", walk, (multi.View("a"), multi.View(
                    "b", azimuth=100.0, latency=0.03, clock=5.0, bump_at=12.0)), 14),
            ]
    if held.exists() and not quick:
        specs.append(MultiSpec("held-out mocap, 2 sensors 75°", held, (multi.View("a"), multi.View(
            "b", azimuth=75.0, latency=0.04, clock=1000.0)), 15))
    return specs


def build(spec: MultiSpec) -> multi.Scene:
    motion = bvh.load(spec.bvh)
    world = bvh.kinect_joints(motion)
    if spec.duration is not None:
        world = world[: round(spec.duration / motion.dt)]
    return multi.scene(world, motion.dt, list(spec.views), seed=spec.seed)


def _settle(times: list[float], ok: list[bool], start: float) -> float:
    """Seconds from ``start`` until ``ok`` holds for good (NaN: never)."""
    last_bad = None
    for t, good in zip(times, ok, strict=True):
        if t >= start and not good:
            last_bad = t
    after = [t for t in times if t >= start and (last_bad is None or t > last_bad)]
    return after[0] - start if after else math.nan


def calibration_rows(sc: multi.Scene, spec: MultiSpec, cfg: config.Config
                     ) -> dict[str, dict[str, float]]:
    """Per non-reference sensor: error at 10 s, time to converge, time to recover a bump."""
    fu = fuse.Fusion(cfg)
    first: dict[str, float] = {}
    track: dict[str, list[tuple[float, float, float]]] = {}
    for rec in sc.records:
        name = rec.topic.rsplit("/", 1)[1]
        first.setdefault(name, rec.t)
        fu.push(name, frame.parse(rec.payload), rec.t)
        s = fu.streams[name]
        if s.calib is None:
            continue
        view = next(v for v in spec.views if v.name == name)
        true = (sc.bumped[name] if view.bump_at is not None and rec.t >= view.bump_at
                else sc.extrinsic[name])
        if s.calib.pose is not None and s.calib.usable:
            deg, mm = multi.calibration_error(s.calib.pose, true)
        else:
            deg, mm = math.inf, math.inf
        track.setdefault(name, []).append((rec.t, deg, mm))
    rows: dict[str, dict[str, float]] = {}
    for name, points in track.items():
        t0 = first[name]
        times = [p[0] for p in points]
        ok = [p[1] < ROT_OK and p[2] < MM_OK for p in points]
        at10 = next((p for p in points if p[0] >= t0 + 10.0), points[-1])
        view = next(v for v in spec.views if v.name == name)
        bump = view.bump_at
        end = bump if bump is not None else math.inf
        pre = [(t, g) for t, g in zip(times, ok, strict=True) if t < end]
        row = {"deg_10s": at10[1], "mm_10s": at10[2],
               "converge_s": _settle([t for t, _ in pre], [g for _, g in pre], t0),
               "deg_end": points[-1][1], "mm_end": points[-1][2], "recover_s": math.nan}
        if bump is not None:
            post = [(t, g) for t, g in zip(times, ok, strict=True) if t >= bump]
            row["recover_s"] = _settle([t for t, _ in post], [g for _, g in post], bump)
        rows[name] = row
    return rows


def accuracy_rows(sc: multi.Scene, spec: MultiSpec, cfg: config.Config
                  ) -> dict[str, dict[str, float]]:
    """Errors at display time of the fused stream, each sensor's own edge output, and the
    baselines on the reference sensor."""
    ref = spec.views[0].name
    fcfg = config.with_overrides(cfg, {"fusion.reference": ref})
    out = list(clean.run(sc.records, fcfg))
    rows: dict[str, dict[str, float]] = {}

    def score(records: list[Record], truth_name: str | None) -> dict[str, float]:
        truth = sc.truth if truth_name is None else sc.truths[truth_name]
        return metrics.with_truth(metrics.track(records), truth, cfg.pipeline.rate)

    prefix = cfg.daemon.corrected_prefix
    rows["edge fused"] = score([r for r in out if r.topic == f"{prefix}/{fcfg.fusion.name}"],
                               None)
    for v in spec.views:
        if v.bump_at is not None:
            continue  # its own truth moves with it: not scored on its own
        rows[f"edge {v.name} alone"] = score(
            [r for r in out if r.topic == f"{prefix}/{v.name}"], v.name)
    raw_ref = [r for r in sc.records if r.topic.endswith(f"/{ref}")]
    make = baselines.makers(cfg)
    for m in ("hold", "holt", "1euro"):
        rows[f"{m} {ref}"] = score(list(baselines.run(raw_ref, cfg, make[m])), ref)
    return rows


def _fmt(v: float) -> str:
    return "–" if not math.isfinite(v) else (f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}")


def render(results: list[tuple[MultiSpec, dict[str, dict[str, float]],
                               dict[str, dict[str, float]]]]) -> str:
    """Markdown: one calibration table and one accuracy table per scene, and the ratios."""
    parts = ["### Several sensors: calibration and fusion (simulated, docs/fusion.md)"]
    for spec, cal, acc in results:
        lines = [f"#### {spec.name} ({spec.bvh.stem}, seed {spec.seed})", "",
                 "| sensor | rot err 10 s ° | trans err 10 s mm | converged s | rot err end ° "
                 "| trans err end mm | back after bump s |", "|---|---:|---:|---:|---:|---:|---:|"]
        for name, r in cal.items():
            lines.append(f"| {name} | {_fmt(r['deg_10s'])} | {_fmt(r['mm_10s'])} | "
                         f"{_fmt(r['converge_s'])} | {_fmt(r['deg_end'])} | "
                         f"{_fmt(r['mm_end'])} | {_fmt(r['recover_s'])} |")
        lines += ["", "| stream | err mm | tracked mm | hidden mm | jitter mm | rate Hz "
                  "| max gap ms |", "|---|---:|---:|---:|---:|---:|---:|"]
        for name, r in acc.items():
            lines.append(f"| {name} | {_fmt(r['err_mm'])} | {_fmt(r['tracked_mm'])} | "
                         f"{_fmt(r['hidden_mm'])} | {_fmt(r['jitter_mm'])} | "
                         f"{_fmt(r['rate_hz'])} | {_fmt(r['max_gap_ms'])} |")
        if any(n.endswith(" alone") for n in acc):
            err, hidden = ratios(acc, spec.views[0].name)
            lines += ["", f"fused / better single sensor: error {err:.2f}; hidden-joint error "
                      f"(joints the reference did not track) / the reference alone's: "
                      f"{hidden:.2f}"]
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"


def run(data: Path | None, cfg: config.Config, quick: bool = False,
        log: Callable[[str], None] | None = None) -> str:
    """Evaluate the standard multi-sensor scenes (``edge.eval.multi``) and the walking scenes
    on the shared mocap; the Markdown section."""
    from edge.eval import multi as scenes

    text = ""
    for mirror in (True, False) if not quick else (True,):
        rows = []
        for setting in scenes.settings(quick, mirror=mirror):
            scene = scenes.make(setting)
            if log is not None:
                log(f"  multi-sensor: {setting.name}{'' if mirror else ', no mirroring'} "
                    f"({len(scene.records)} raw frames)")
            rows.append((setting.name, standard_calibration(scene, cfg),
                         standard_accuracy(scene, cfg)))
        text += render_standard(rows, mirror) + ("\n" if mirror and not quick else "")
    results = []
    for spec in default_specs(data, quick):
        sc = build(spec)
        if log is not None:
            log(f"  multi-sensor: {spec.name} ({len(sc.records)} raw frames)")
        results.append((spec, calibration_rows(sc, spec, cfg), accuracy_rows(sc, spec, cfg)))
    return text + ("\n" + render(results) if results else "")


def render_standard(rows: list[tuple[str, dict[str, dict[str, float]],
                                     dict[str, dict[str, float]]]], mirror: bool = True) -> str:
    """One line per standard scene: calibration, fused error beside each sensor alone."""
    title = ("### Several sensors: the standard scenes (edge.eval.multi; docs/fusion.md)"
             if mirror else "### The same scenes, no sensor mirroring a body seen from behind")
    lines = [title, "",
             "Errors at display time, person 0, mm; each sensor alone against the truth in its "
             "own space; hidden: the joints a did not track; calibration of each other sensor "
             "10 s after its first frame (°, mm of its position) and the time until it stays "
             "within 2° and 30 mm (after a bump: until it is back).", "",
             "| scene | calibration | fused err | hidden | jitter | id switches | each alone | "
             "fused / best alone | hidden / a's |", "|---|---|---:|---:|---:|---:|---|---:|---:|"]
    for name, cal, acc in rows:
        c = "; ".join(f"{s} {_fmt(r['deg_10s'])}° {_fmt(r['mm_10s'])} mm in "
                      f"{_fmt(r['converge_s'])} s" + (f", back {_fmt(r['recover_s'])} s"
                                                       if math.isfinite(r["recover_s"]) else "")
                      for s, r in sorted(cal.items()))
        f = acc["edge fused"]
        alone = {n.split()[1]: r for n, r in acc.items() if n.endswith(" alone")}
        each = ", ".join(f"{n} {_fmt(r['err_mm'])}" for n, r in sorted(alone.items()))
        best = min((r["err_mm"] for r in alone.values()), default=math.nan)
        ref = alone.get("a")
        hid = f["hidden_mm"] / ref["hidden_mm"] if ref is not None else math.nan
        lines.append(f"| {name} | {c} | {_fmt(f['err_mm'])} | {_fmt(f['hidden_mm'])} | "
                     f"{_fmt(f['jitter_mm'])} | {f['switches']:.0f} | {each} | "
                     f"{f['err_mm'] / best:.2f} | {hid:.2f} |")
    return "\n".join(lines) + "\n"


def ratios(acc: dict[str, dict[str, float]], reference: str = "a") -> tuple[float, float]:
    """(fused error / the better single sensor's, fused hidden-joint error / the reference
    alone's on the same joints: those the reference did not track)."""
    singles = [r for n, r in acc.items() if n.endswith(" alone")]
    f = acc["edge fused"]
    ref = acc.get(f"edge {reference} alone")
    hidden = f["hidden_mm"] / ref["hidden_mm"] if ref is not None else math.nan
    return f["err_mm"] / min(r["err_mm"] for r in singles), hidden


# -- the sim branch's standard scenes (edge.eval.multi) ---------------------------------------
def _pose4(pose: Pose) -> npt.NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = pose.rotation, pose.translation
    return out


def standard_calibration(scene: Any, cfg: config.Config) -> dict[str, dict[str, float]]:
    """Calibration of every non-reference sensor of an ``edge.eval.multi`` scene: error 10 s
    after its first frame, time until it stays within 2° and 30 mm, and back after a bump."""
    fu = fuse.Fusion(config.with_overrides(cfg, {"fusion.reference": scene.reference}))
    first: dict[str, float] = {}
    track: dict[str, list[tuple[float, float, float]]] = {}
    for rec in scene.records:
        name = rec.topic.rsplit("/", 1)[1]
        first.setdefault(name, rec.t)
        fu.push(name, frame.parse(rec.payload), rec.t)
        s = fu.streams.get(name)
        if s is None or s.calib is None:
            continue
        if s.calib.pose is not None and s.calib.usable:
            deg, mm = scene.calibration_error(name, _pose4(s.calib.pose), rec.t)
        else:
            deg, mm = math.inf, math.inf
        track.setdefault(name, []).append((rec.t, deg, mm))
    rows: dict[str, dict[str, float]] = {}
    for name, points in track.items():
        t0 = first[name]
        times = [p[0] for p in points]
        ok = [p[1] < ROT_OK and p[2] < MM_OK for p in points]
        at10 = next((p for p in points if p[0] >= t0 + 10.0), points[-1])
        bump = scene.rig(name).bump
        end = bump.t if bump is not None else math.inf
        pre = [(t, g) for t, g in zip(times, ok, strict=True) if t < end]
        row = {"deg_10s": at10[1], "mm_10s": at10[2],
               "converge_s": _settle([t for t, _ in pre], [g for _, g in pre], t0),
               "deg_end": points[-1][1], "mm_end": points[-1][2], "recover_s": math.nan}
        if bump is not None:
            post = [(t, g) for t, g in zip(times, ok, strict=True) if t >= bump.t]
            row["recover_s"] = _settle([t for t, _ in post], [g for _, g in post], bump.t)
        rows[name] = row
    return rows


def standard_accuracy(scene: Any, cfg: config.Config) -> dict[str, dict[str, float]]:
    """Person 0 through the fused stream (a's space) and each sensor's own stream (its own
    space), at display time; ``switches``: how often the fused body id changed."""
    from edge.eval import multi as scenes

    fcfg = config.with_overrides(cfg, {"fusion.reference": scene.reference})
    out = list(clean.run(scene.records, fcfg))
    prefix = cfg.daemon.corrected_prefix
    rows: dict[str, dict[str, float]] = {}
    truth = scene.truth(0)
    tr, switches = scenes.person_track(out, scene.truth(0, any_sensor=True),
                                       f"{prefix}/{fcfg.fusion.name}")
    rows["edge fused"] = {**metrics.with_truth(tr, truth, cfg.pipeline.rate),
                          "switches": float(switches)}
    for name in scene.sensors:
        own = scene.truth(0, sensor=name)
        tr, switches = scenes.person_track(out, own, f"{prefix}/{name}")
        if len(tr.tau):
            rows[f"edge {name} alone"] = {**metrics.with_truth(tr, own, cfg.pipeline.rate),
                                          "switches": float(switches)}
    return rows
