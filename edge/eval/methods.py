"""The methods ``edge eval`` sets side by side, each as records in → corrected records out.

Every method runs on the same raw records and ticks on the same 60 Hz grid: edge and the
paper's method through ``edge.core.clean.run``, the baselines through ``baselines.run``, and
``edge --smooth`` through the offline smoother. The report, the simulator family's suite and the
withheld-frame judge all take them from here.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from edge import config
from edge.core import clean, offline
from edge.core.recording import Record
from edge.eval import baselines

METHODS = ("hold", "holt", "1euro", "paper", "edge", "edge --smooth")


def runners(cfg: config.Config) -> dict[str, Callable[[list[Record]], list[Record]]]:
    """Each method as records in → corrected records out, on the 60 Hz grid."""
    paper = config.with_overrides(cfg, {"pipeline.method": "paper"})
    edge = config.with_overrides(cfg, {"pipeline.method": "edge"})
    make = baselines.makers(cfg)

    def base(name: str) -> Callable[[list[Record]], list[Record]]:
        return lambda recs: list(baselines.run(recs, cfg, make[name]))

    return {
        "hold": base("hold"),
        "holt": base("holt"),
        "1euro": base("1euro"),
        "paper": lambda recs: list(clean.run(recs, paper)),
        "edge": lambda recs: list(clean.run(recs, edge)),
        "edge --smooth": lambda recs: offline.smooth_records(list(clean.run(recs, edge)), edge),
    }


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    """Average metric dictionaries (max for the worst-case columns)."""
    out = {}
    for key in rows[0]:
        vals = [r[key] for r in rows if math.isfinite(r[key])]
        if not vals:
            out[key] = float("nan")
        elif key in ("max_gap_ms", "bad", "bone_worst_pct"):
            out[key] = float(np.max(vals)) if key != "bone_worst_pct" else float(np.mean(vals))
        else:
            out[key] = float(np.mean(vals))
    return out
