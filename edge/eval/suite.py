"""Every method over the simulator family: per setting, the family's mean and its worst case.

For each setting of ``edge.eval.family`` every method of ``edge.eval.METHODS`` runs on the
same raw records on the same 60 Hz grid, and its output is scored against the truth at display
time (``metrics.with_truth``): error over all joints, over the joints the sensor tracked and over
the hidden ones (inferred or not tracked in its newest capture), jitter (mm/frame² at 60 Hz),
bone-length variation. Per setting, each method's error is also divided by the *best baseline's*
(the lowest of hold, Holt, 1€ and the paper's method on that setting), edge's jitter by Holt's and
its hidden-joint error by the paper method's — the targets of issue 12 (edge ≤ 0.8 × the best
baseline, ≤ 0.3 × Holt's jitter, bones ≤ 1.5 %, hidden ≤ 0.5 × the paper's).

Public API (stable): ``evaluate(settings, cfg, methods=METHODS, log, jobs=1) -> Result``,
``score(scene, cfg, methods) -> dict[method, dict[str, float]]`` for one scene,
``summary(result) -> dict[method, dict[key, (mean, worst)]]``, ``render(result) -> str``
(Markdown), ``render_detail(result)`` (every method on every setting),
``Result.rows[setting][method] -> dict[str, float]`` (``metrics.with_truth`` keys plus
``ratio_best``, ``ratio_holt_jitter``, ``ratio_paper_hidden``). For the multi-sensor
scenes of ``edge.eval.multi``: ``evaluate_multi(settings, cfg, …) -> Result`` fills
``Result.multi[scene][sensor][method]`` with each sensor's own output scored against the truth
in its camera space (what fusion must beat), ``render_multi(result)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from edge import config
from edge.eval import family, metrics, multi
from edge.eval.methods import METHODS, mean_rows, runners

_R = TypeVar("_R")
BASELINES = ("hold", "holt", "1euro", "paper")
KEYS = ("err_mm", "tracked_mm", "hidden_mm", "jitter_mm", "bone_pct", "ratio_best",
        "ratio_holt_jitter", "ratio_paper_hidden")
TARGETS = {"ratio_best": 0.8, "ratio_holt_jitter": 0.3, "bone_pct": 1.5,
           "ratio_paper_hidden": 0.5}


@dataclass
class Result:
    """Per setting name (in order), per method, the metrics; and each setting's description.
    ``multi``: per multi-sensor scene and sensor, per method, the metrics of that sensor's own
    output against the truth in its own camera space (mean over the people)."""

    rows: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    settings: dict[str, family.Setting] = field(default_factory=dict)
    multi: dict[str, dict[str, dict[str, dict[str, float]]]] = field(default_factory=dict)


def _quiet(_message: str) -> None:
    """A log that says nothing."""


def _ratio(a: float, b: float) -> float:
    return a / b if math.isfinite(a) and math.isfinite(b) and b > 0 else float("nan")


def add_ratios(row: dict[str, dict[str, float]]) -> None:
    """Add each method's ratios to the setting's best baseline, Holt's jitter, the paper's
    hidden-joint error (in place)."""
    best = min((row[m]["err_mm"] for m in BASELINES if m in row), default=float("nan"))
    for r in row.values():
        r["ratio_best"] = _ratio(r["err_mm"], best)
        r["ratio_holt_jitter"] = _ratio(r["jitter_mm"], row.get("holt", {}).get("jitter_mm",
                                                                                float("nan")))
        r["ratio_paper_hidden"] = _ratio(r["hidden_mm"], row.get("paper", {}).get("hidden_mm",
                                                                                  float("nan")))


def score(scene: family.Scene, cfg: config.Config, methods: Sequence[str] = METHODS
          ) -> dict[str, dict[str, float]]:
    """Run ``methods`` on one scene and score them against its truth, with the ratios."""
    run = runners(cfg)
    row = {m: metrics.with_truth(metrics.track(run[m](scene.records)), scene.truth,
                                 cfg.pipeline.rate) for m in methods}
    add_ratios(row)
    return row


def _one(s: family.Setting, cfg: config.Config, methods: Sequence[str]
         ) -> dict[str, dict[str, float]]:
    return score(family.make(s), cfg, methods)


def _map(fn: Callable[..., _R], items: Sequence[Any], cfg: config.Config,
         methods: Sequence[str], jobs: int, log: Callable[[str], None], what: str) -> list[_R]:
    """``fn(item, cfg, methods)`` for every item, in order, on ``jobs`` processes."""
    if jobs <= 1 or len(items) < 2:
        out = []
        for item in items:
            log(f"  {what}: {item.name}")
            out.append(fn(item, cfg, methods))
        return out
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(fn, item, cfg, methods) for item in items]
        results = []
        for item, fut in zip(items, futures, strict=True):
            results.append(fut.result())
            log(f"  {what}: {item.name}")
        return results


def evaluate(settings: Sequence[family.Setting], cfg: config.Config | None = None,
             methods: Sequence[str] = METHODS,
             log: Callable[[str], None] = _quiet, jobs: int = 1) -> Result:
    """Simulate every setting and score every method on it (on ``jobs`` processes; the
    results do not depend on it)."""
    cfg = cfg or config.Config()
    res = Result()
    rows = _map(_one, settings, cfg, methods, jobs, log, "family")
    for s, row in zip(settings, rows, strict=True):
        res.rows[s.name] = row
        res.settings[s.name] = s
    return res


def score_multi(scene: multi.MultiScene, cfg: config.Config,
                methods: Sequence[str] = METHODS) -> dict[str, dict[str, dict[str, float]]]:
    """Each sensor's single-sensor output (``skeleton/corrected/<sensor>``) of every method
    on a multi-sensor scene, scored per person against the truth in that sensor's own camera
    space (``multi.person_track``), averaged over the people: what fusion has to beat."""
    run = runners(cfg)
    outs = {m: run[m](scene.records) for m in methods}
    table: dict[str, dict[str, dict[str, float]]] = {}
    for sensor in scene.sensors:
        table[sensor] = {}
        for m in methods:
            rows = []
            for p in range(scene.xyz.shape[0]):
                truth = scene.truth(p, sensor)
                tr, switches = multi.person_track(outs[m], truth,
                                                  f"{cfg.daemon.corrected_prefix}/{sensor}")
                if len(tr.tau) > 2:
                    r = metrics.with_truth(tr, truth, cfg.pipeline.rate)
                    r["id_switches"] = float(switches)
                    r["coverage"] = len(tr.tau) / (cfg.pipeline.rate * scene.setting.duration)
                    rows.append(r)
            table[sensor][m] = mean_rows(rows) if rows else {}
    return table


def _one_multi(s: multi.MultiSetting, cfg: config.Config, methods: Sequence[str]
               ) -> dict[str, dict[str, dict[str, float]]]:
    return score_multi(multi.make(s), cfg, methods)


def evaluate_multi(scenes: Sequence[multi.MultiSetting], cfg: config.Config | None = None,
                   res: Result | None = None, methods: Sequence[str] = METHODS,
                   log: Callable[[str], None] = _quiet, jobs: int = 1) -> Result:
    """``score_multi`` over multi-sensor scenes, into ``res`` (a new Result by default)."""
    cfg = cfg or config.Config()
    res = res or Result()
    tables = _map(_one_multi, scenes, cfg, methods, jobs, log, "multi-sensor")
    for s, table in zip(scenes, tables, strict=True):
        res.multi[s.name] = table
    return res


def render_multi(res: Result) -> str:
    """The per-sensor table of the multi-sensor scenes: error at display time (mm) of each
    method on each sensor alone, and edge's hidden-joint error and jitter."""
    if not res.multi:
        return ""
    methods = list(next(iter(next(iter(res.multi.values())).values())))
    lines = ["| scene | sensor | " + " | ".join(methods) + " | edge hidden mm | edge jitter "
             "| seen % |", "|---|---|" + "---:|" * (len(methods) + 3)]
    for name, per_sensor in res.multi.items():
        for sensor, row in per_sensor.items():
            e = row.get("edge", {})
            lines.append(f"| {name} | {sensor} | " + " | ".join(
                _f(row[m].get("err_mm", float("nan"))) for m in methods)
                + f" | {_f(e.get('hidden_mm', float('nan')))}"
                f" | {_f(e.get('jitter_mm', float('nan')))}"
                f" | {_f(100 * e.get('coverage', float('nan')), 0)} |")
    return "\n".join(lines) + "\n"


def summary(res: Result) -> dict[str, dict[str, tuple[float, float]]]:
    """Per method and key: (mean over the settings, worst setting) — worst is the largest."""
    out: dict[str, dict[str, tuple[float, float]]] = {}
    methods = next(iter(res.rows.values())).keys() if res.rows else []
    for m in methods:
        out[m] = {}
        for key in KEYS:
            vals = [row[m][key] for row in res.rows.values() if math.isfinite(row[m][key])]
            out[m][key] = ((float(np.mean(vals)), float(np.max(vals))) if vals
                           else (float("nan"), float("nan")))
    return out


def _f(v: float, digits: int = 1) -> str:
    if not math.isfinite(v):
        return "–"
    return f"{v:.{digits}f}" if abs(v) < 100 else f"{v:.0f}"


def describe(s: family.Setting) -> str:
    """One line: what the setting's sensor and viewpoint are."""
    m, v = s.model, s.view
    parts = [f"σ {1e3 * m.across:.0f}×{m.ratio:.1f} mm", f"{m.send_rate:.0f} Hz",
             f"az {v.azimuth:+.0f}° {v.distance:.1f} m h {v.height:.1f} m"]
    if m.corr:
        parts.append(f"corr {1e3 * m.corr:.0f} mm/{m.corr_tau:.1f} s")
    if m.tail_df:
        parts.append(f"Student-t ν {m.tail_df:g}")
    if m.extremity != 1.0:
        parts.append(f"hands/feet ×{m.extremity:.1f}")
    if m.depth_power:
        parts.append(f"noise ∝ depth^{m.depth_power:g}")
    parts.append(f"bias {1e3 * m.bias:.0f} mm")
    if m.scale:
        parts.append(f"scale {100 * m.scale:.0f} %")
    if m.jump_rate or m.snap_rate or m.swap_rate:
        parts.append(f"outliers {m.jump_rate:.1f}/{m.snap_rate:.2f}/{m.swap_rate:.2f} /s")
    if m.clock_offset:
        parts.append(f"clock +{m.clock_offset:.0f} s")
    return ", ".join(parts)


def render_detail(res: Result) -> str:
    """Every method on every setting: error, tracked and hidden-joint error, jitter, bone
    variation and the ratio to the setting's best baseline."""
    lines = ["| setting | method | error mm | tracked mm | hidden mm | jitter mm/frame² "
             "| bone var % | ÷ best baseline |", "|---|---|" + "---:|" * 6]
    for name, row in res.rows.items():
        for m, r in row.items():
            lines.append(f"| {name} | {m} | " + " | ".join(
                _f(r[k], 2 if k == "ratio_best" else 1)
                for k in ("err_mm", "tracked_mm", "hidden_mm", "jitter_mm", "bone_pct",
                          "ratio_best")) + " |")
    return "\n".join(lines) + "\n"


def render(res: Result) -> str:
    """The family's tables in Markdown: over the family (mean / worst per method) and per
    setting (each method's error, edge's ratios)."""
    if not res.rows:
        return ""
    summ = summary(res)
    n = len(res.rows)
    head = ("| method | error mm | worst | hidden mm | worst | jitter mm/frame² | worst "
            "| bone var % | worst | ÷ best baseline | worst |")
    lines = [f"#### Over the family ({n} settings): mean and worst case", "", head,
             "|---|" + "---:|" * 10]
    for m, s in summ.items():
        cells = [s[k] for k in ("err_mm", "hidden_mm", "jitter_mm", "bone_pct", "ratio_best")]
        lines.append(f"| {m} | " + " | ".join(f"{_f(a)} | {_f(b)}" for a, b in cells) + " |")
    methods = list(summ)
    lines += ["", "#### Per setting: error at display time, mm (edge's ratios to the targets)", "",
              "| setting | " + " | ".join(methods) + " | edge ÷ best | edge jitter ÷ Holt "
              "| edge bone % | edge hidden ÷ paper |",
              "|---|" + "---:|" * (len(methods) + 4)]
    for name, row in res.rows.items():
        e = row.get("edge", {})

        def mark(key: str, e: dict[str, float] = e, digits: int = 2) -> str:
            v = e.get(key, float("nan"))
            ok = math.isfinite(v) and v <= TARGETS[key]
            return _f(v, digits) + ("" if ok or not math.isfinite(v) else " ✗")

        lines.append(f"| {name} | " + " | ".join(_f(row[m]["err_mm"]) for m in methods)
                     + f" | {mark('ratio_best')} | {mark('ratio_holt_jitter')} "
                     f"| {mark('bone_pct', digits=1)} | {mark('ratio_paper_hidden')} |")
    lines += ["", "Settings:", ""]
    lines += [f"* **{name}** ({s.take.name}): {describe(s)}" for name, s in res.settings.items()]
    return "\n".join(lines) + "\n"
