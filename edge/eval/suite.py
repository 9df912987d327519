"""Every method over the simulator family: per setting, the family's mean and its worst case.

For each setting of ``edge.eval.family`` every method of ``edge.eval.report.METHODS`` runs on the
same raw records on the same 60 Hz grid, and its output is scored against the truth at display
time (``metrics.with_truth``): error over all joints, over the joints the sensor tracked and over
the hidden ones (inferred or not tracked in its newest capture), jitter (mm/frame² at 60 Hz),
bone-length variation. Per setting, each method's error is also divided by the *best baseline's*
(the lowest of hold, Holt, 1€ and the paper's method on that setting), edge's jitter by Holt's and
its hidden-joint error by the paper method's — the targets of issue 12 (edge ≤ 0.8 × the best
baseline, ≤ 0.3 × Holt's jitter, bones ≤ 1.5 %, hidden ≤ 0.5 × the paper's).

Public API (stable): ``evaluate(settings, cfg, methods=METHODS, log) -> Result``,
``summary(result) -> dict[method, dict[key, (mean, worst)]]``, ``render(result) -> str``
(Markdown), ``Result.rows[setting][method] -> dict[str, float]`` (``metrics.with_truth`` keys
plus ``ratio_best``, ``ratio_holt_jitter``, ``ratio_paper_hidden``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from edge import config
from edge.eval import family, metrics, report

BASELINES = ("hold", "holt", "1euro", "paper")
KEYS = ("err_mm", "tracked_mm", "hidden_mm", "jitter_mm", "bone_pct", "ratio_best",
        "ratio_holt_jitter", "ratio_paper_hidden")
TARGETS = {"ratio_best": 0.8, "ratio_holt_jitter": 0.3, "bone_pct": 1.5,
           "ratio_paper_hidden": 0.5}


@dataclass
class Result:
    """Per setting name (in order), per method, the metrics; and each setting's description."""

    rows: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    settings: dict[str, family.Setting] = field(default_factory=dict)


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


def score(scene: family.Scene, cfg: config.Config, methods: Sequence[str] = report.METHODS
          ) -> dict[str, dict[str, float]]:
    """Run ``methods`` on one scene and score them against its truth, with the ratios."""
    run = report.runners(cfg)
    row = {m: metrics.with_truth(metrics.track(run[m](scene.records)), scene.truth,
                                 cfg.pipeline.rate) for m in methods}
    add_ratios(row)
    return row


def evaluate(settings: Sequence[family.Setting], cfg: config.Config | None = None,
             methods: Sequence[str] = report.METHODS,
             log: Callable[[str], None] = _quiet) -> Result:
    """Simulate every setting and score every method on it."""
    cfg = cfg or config.Config()
    res = Result()
    for s in settings:
        scene = family.make(s)
        log(f"  family: {s.name} ({s.take.name}, {len(scene.records)} raw frames)")
        res.rows[s.name] = score(scene, cfg, methods)
        res.settings[s.name] = s
    return res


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
    parts.append(f"bias {1e3 * m.bias:.0f} mm")
    if m.scale:
        parts.append(f"scale {100 * m.scale:.0f} %")
    if m.jump_rate or m.snap_rate or m.swap_rate:
        parts.append(f"outliers {m.jump_rate:.1f}/{m.snap_rate:.2f}/{m.swap_rate:.2f} /s")
    if m.clock_offset:
        parts.append(f"clock +{m.clock_offset:.0f} s")
    return ", ".join(parts)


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
