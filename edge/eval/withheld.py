"""The judge on real data: thin a real recording, score every method against the frames withheld.

A real Kinect v2 recording (30 Hz capture) has no ground truth, but it has more frames than the
paper's link sends. ``thin`` sends it as the link does: at each instant of a ``rate`` Hz clock
the newest captured frame (at 20 Hz one captured frame in three is never sent; at 15 Hz every
other one), each arriving 10–25 ms after its capture (seeded). Every method runs on the sent
frames only, ticking at 60 Hz (``edge.eval.runners``). At each *withheld* frame's capture
time τ (arrival clock = capture clock) the method's output is read, interpolated linearly
between its two outputs around τ, and compared with the withheld frame over the joints that
frame has Tracked. Scoring against the sent frames would reward copying their noise.

Per recording and method (``score``):

* ``err_mm``: mean Euclidean error at display time over withheld frames and tracked joints, and
  the same per joint group (``<group>_mm``);
* ``shift_mm``, ``shift_ms``: the smallest mean error when the output is read at τ + s for
  s in ±``SHIFT`` (what remains is shape, not lag), and that s;
* ``bias_mm``, ``bias_max_mm``: the mean offset vector of each joint from the withheld frames
  where they track it, over the recording (joints tracked in at least half of them), its norm
  averaged over joints and its worst joint;
* ``jitter_mm``: mean norm of the second difference of the 60 Hz output (``metrics.jitter``).

The withheld frame carries its own sensor noise, the same for every method, so no method reaches
zero; ``interp`` (linear interpolation of the sent frames at τ, which sees the future) marks how
much room a method has, and ``oracle`` how much a causal linear one has: the best fixed linear
predictor of the withheld frame from the ``LAGS`` + 1 newest sent frames that had arrived by τ,
its weights fitted by least squares on that recording's own withheld frames (``oracle``). It has
seen the answers, so it is a bound, not a method: on a recording where it barely beats hold, no
causal linear filter with fixed weights does better. Notes: /work/shared/notes/accuracy.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from edge import config, importers
from edge.core import frame, topology
from edge.core.frame import T
from edge.core.recording import Record
from edge.eval import metrics
from edge.eval.methods import runners

Array = npt.NDArray[np.float64]

TOPIC = "skeleton/raw/kinect"
DELAY = (0.010, 0.025)  # s: arrival after capture, uniform
SHIFT = 0.15  # s: the best-shift diagnostic looks this far either way
SHIFT_STEP = 0.005  # s
RATES = (20.0, 15.0)
REFERENCES = ("interp", "oracle")
LAGS = 8  # the oracle's predictor: the newest arrived sent frame and this many before it

ORACLE_STEPS = 30  # the oracle's reweighting passes, at most
ORACLE_FLOOR = 1e-4  # m: in its fit an error below this weighs as much as this


@dataclass(frozen=True)
class Capture:
    """A recording as captured: frames in capture order (``Frame.t`` is the capture time)."""

    name: str
    frames: list[frame.Frame]


@dataclass(frozen=True)
class Thinned:
    """What the link sent (raw records at arrival time) and what it withheld."""

    sent: list[Record]
    sent_frames: list[frame.Frame]
    withheld: list[frame.Frame]
    rate: float


def captures(data: Path | None, bundled: bool = True) -> list[Capture]:
    """Every real Kinect v2 recording: the Labanotation CSVs bundled with edge (edge/data,
    tests/data) and under ``data``'s ``kinect_v2/msr_labanotation``, and NTU RGB+D ``.skeleton``
    files under ``kinect_v2/ntu_rgbd``; a recording found twice is taken once (by file name)."""
    root = Path(__file__).resolve().parents[2]
    paths: dict[str, Path] = {}
    if bundled:
        for d in (root / "edge" / "data", root / "tests" / "data"):
            for p in sorted(d.glob("*.csv")):
                paths.setdefault(p.stem, p)
    if data is not None:
        for p in sorted((data / "kinect_v2" / "msr_labanotation").glob("*.csv")):
            paths.setdefault(p.stem, p)
        for p in sorted((data / "kinect_v2" / "ntu_rgbd").glob("*.skeleton")):
            paths.setdefault(p.stem, p)
    return [load(p) for _, p in sorted(paths.items())]


def load(path: Path) -> Capture:
    """One recording file (Labanotation ``.csv`` or NTU ``.skeleton``) as captured frames."""
    recs: Iterable[Record] = importers.ntu(path) if path.suffix == ".skeleton" \
        else importers.laban(path)
    frames = [frame.parse(r.payload) for r in recs]
    frames = [f for f in frames if any(not b.lost for b in f.bodies)]
    return Capture(path.stem, frames)


def thin(cap: Capture, rate: float, seed: int = 0) -> Thinned:
    """At each instant ``t0 + m/rate`` send the newest captured frame (once), arriving
    ``DELAY`` after its capture; the frames never sent are withheld."""
    rng = np.random.default_rng(seed)
    t = np.array([f.t for f in cap.frames])
    sent_idx: list[int] = []
    m = 0
    while True:
        s = t[0] + m / rate
        if s > t[-1] + 1e-9:
            break
        k = int(np.searchsorted(t, s + 1e-9, side="right")) - 1
        if not sent_idx or k != sent_idx[-1]:
            sent_idx.append(k)
        m += 1
    chosen = set(sent_idx)
    sent, sent_frames = [], []
    for k in sent_idx:
        f = cap.frames[k]
        delay = float(rng.uniform(*DELAY))
        sent.append(Record(f.t + delay, TOPIC, frame.serialize(f).decode("ascii")))
        sent_frames.append(f)
    withheld = [f for k, f in enumerate(cap.frames) if k not in chosen]
    return Thinned(sent, sent_frames, withheld, rate)


@dataclass
class Output:
    """One body's output from one method: display times (n,) and positions (n,J,3)."""

    tau: Array
    xyz: Array

    def at(self, when: Array) -> tuple[Array, npt.NDArray[np.bool_]]:
        """Positions at times ``when`` (m,), linear between the two outputs around each, and
        which times lie inside the output (with a neighbour no more than 0.1 s away)."""
        if len(self.tau) < 2:
            return np.zeros((len(when), *self.xyz.shape[1:])), np.zeros(len(when), bool)
        i = np.clip(np.searchsorted(self.tau, when, side="right") - 1, 0, len(self.tau) - 2)
        t0, t1 = self.tau[i], self.tau[i + 1]
        ok = (when >= t0) & (when <= t1) & (t1 - t0 < 0.1)
        w = np.clip((when - t0) / np.maximum(t1 - t0, 1e-12), 0.0, 1.0)[:, None, None]
        return self.xyz[i] * (1.0 - w) + self.xyz[i + 1] * w, ok


def outputs(records: list[Record], bodies: Iterable[str]) -> dict[str, Output]:
    """Each body's output track from a method's corrected records."""
    out = {}
    for b in bodies:
        tr = metrics.track(records, body=b)
        out[b] = Output(tr.tau, tr.xyz)
    return out


def interp_outputs(th: Thinned, bodies: Iterable[str]) -> dict[str, Output]:
    """The reference that sees the future: the sent frames themselves, at their capture times
    (read between them, that is linear interpolation of the sent frames)."""
    out = {}
    for b in bodies:
        tau, xyz = [], []
        for f in th.sent_frames:
            body = next((x for x in f.bodies if x.id == b and x.xyz is not None), None)
            if body is not None and body.xyz is not None:
                tau.append(f.t)
                xyz.append(body.xyz)
        J = topology.get().n_joints
        out[b] = Output(np.array(tau), np.stack(xyz) if xyz else np.zeros((0, J, 3)))
    return out


@dataclass
class _Refs:
    """The withheld frames as arrays per body: times (m,), positions (m,J,3), tracked (m,J)."""

    t: dict[str, Array] = field(default_factory=dict)
    xyz: dict[str, Array] = field(default_factory=dict)
    tracked: dict[str, npt.NDArray[np.bool_]] = field(default_factory=dict)


def _refs(withheld: list[frame.Frame]) -> _Refs:
    per: dict[str, tuple[list[float], list[Array], list[npt.NDArray[np.bool_]]]] = {}
    for f in withheld:
        for b in f.bodies:
            if b.xyz is None or b.state is None:
                continue
            ts, xs, ss = per.setdefault(b.id, ([], [], []))
            ts.append(f.t)
            xs.append(b.xyz)
            ss.append(b.state == T)
    r = _Refs()
    for key, (ts, xs, ss) in per.items():
        r.t[key], r.xyz[key], r.tracked[key] = np.array(ts), np.stack(xs), np.stack(ss)
    return r


def _errors(out: dict[str, Output], refs: _Refs, shift: float = 0.0
            ) -> tuple[Array, Array, npt.NDArray[np.bool_], list[tuple[str, int]]]:
    """Stacked over bodies: error vectors (m,J,3), |error| (m,J), mask (m,J) of scored joints,
    and the (body, m) each row belongs to."""
    vecs, masks, rows = [], [], []
    for b, t in refs.t.items():
        o = out.get(b)
        if o is None:
            continue
        pos, ok = o.at(t + shift)
        vecs.append(pos - refs.xyz[b])
        masks.append(refs.tracked[b] & ok[:, None])
        rows += [(b, i) for i in range(len(t))]
    if not vecs:
        return np.zeros((0, 0, 3)), np.zeros((0, 0)), np.zeros((0, 0), bool), []
    v = np.concatenate(vecs)
    return v, np.linalg.norm(v, axis=-1), np.concatenate(masks), rows


def score(out: dict[str, Output], refs: _Refs, jitter: float = math.nan
          ) -> dict[str, float]:
    """The judge's numbers for one method on one thinned recording (see the module doc)."""
    topo = topology.get()
    v, err, mask, rows = _errors(out, refs)
    res: dict[str, float] = {"err_mm": 1e3 * float(err[mask].mean()) if mask.any() else math.nan}
    group = np.array(topo.group)
    for g in topology.GROUPS:
        m = mask & (group == g)[None, :]
        res[f"{g}_mm"] = 1e3 * float(err[m].mean()) if m.any() else math.nan
    best, best_s = math.inf, 0.0
    for s in np.arange(-SHIFT, SHIFT + 1e-9, SHIFT_STEP):
        _, e, m, _ = _errors(out, refs, float(s))
        if m.any() and float(e[m].mean()) < best:
            best, best_s = float(e[m].mean()), float(s)
    res["shift_mm"], res["shift_ms"] = 1e3 * best, 1e3 * best_s
    # bias: the mean offset vector of each (body, tracked joint) over the recording
    offs = []
    bodies = np.array([r[0] for r in rows])
    for b in refs.t:
        sel = bodies == b
        if not sel.any():
            continue
        mb = mask[sel]
        n = mb.sum(axis=0)
        good = n >= max(5, len(mb) // 2)  # joints tracked in at least half the frames
        if good.any():
            mean = (v[sel] * mb[..., None]).sum(axis=0) / np.maximum(n, 1)[:, None]
            offs.append(np.linalg.norm(mean[good], axis=-1))
    if offs:
        o = np.concatenate(offs)
        res["bias_mm"], res["bias_max_mm"] = 1e3 * float(o.mean()), 1e3 * float(o.max())
    else:
        res["bias_mm"] = res["bias_max_mm"] = math.nan
    res["jitter_mm"] = jitter
    return res


Runner = Callable[[list[Record]], list[Record]]


def judge(cap: Capture, rate: float, run: dict[str, Runner], seed: int = 0,
          references: bool = True) -> dict[str, dict[str, float]]:
    """Every method in ``run`` (and ``interp``) on one recording thinned to ``rate`` Hz."""
    th = thin(cap, rate, seed)
    refs = _refs(th.withheld)
    bodies = list(refs.t)
    res = {}
    for name, fn in run.items():
        recs = fn(th.sent)
        out = outputs(recs, bodies)
        jit = [metrics.jitter(metrics.track(recs, body=b)) for b in bodies]
        jit = [j for j in jit if math.isfinite(j)]
        res[name] = score(out, refs, 1e3 * float(np.mean(jit)) if jit else math.nan)
    if references:
        res["interp"] = score(interp_outputs(th, bodies), refs)
        res["oracle"] = oracle(th, refs)
    return res


def oracle(th: Thinned, refs: _Refs, lags: int = LAGS) -> dict[str, float]:
    """The bound of the module doc: each withheld frame of a body, at its tracked joints,
    predicted as x = s₀ + Σ_q w_q (s_q − s₀) from that body's newest sent frames s₀, s₁, …
    (capture order) that had arrived by τ, one weight per lag for every joint and axis, fitted
    on this recording's withheld frames; ``err_mm`` and the per-group errors as ``score``'s (the
    diagnostics it has none of are NaN)."""
    arrival = np.array([r.t for r in th.sent])
    group = np.array(topology.get().group)
    feats, target, which = [], [], []
    for b, times in refs.t.items():
        own = [(a, x.xyz) for a, f in zip(arrival, th.sent_frames, strict=True)
               for x in f.bodies if x.id == b and x.xyz is not None]
        if not own:
            continue
        arr = np.array([a for a, _ in own])
        xyz = np.stack([x for _, x in own])  # (n,J,3), capture order = arrival order here
        for k, tau in enumerate(times.tolist()):
            j = int(np.searchsorted(arr, tau, side="right")) - 1
            if j < 0:
                continue  # nothing has arrived yet: no method shows this body
            m = refs.tracked[b][k]
            s0 = xyz[j][m]  # (n,3)
            # s_q − s₀, q = 1…lags (lags,n,3); before the first frame, the first stands in
            past = xyz[np.maximum(j - np.arange(1, lags + 1), 0)][:, m] - s0
            feats.append(past.reshape(lags, -1).T)
            target.append((refs.xyz[b][k][m] - s0).reshape(-1))
            which.append(np.repeat(group[m], 3))
    nan = dict.fromkeys(("shift_mm", "shift_ms", "bias_mm", "bias_max_mm", "jitter_mm"),
                        math.nan)
    if not feats or sum(len(t) for t in target) < 10 * lags:
        return {"err_mm": math.nan, **dict.fromkeys(
            (f"{g}_mm" for g in topology.GROUPS), math.nan), **nan}
    A, y, g = np.concatenate(feats), np.concatenate(target), np.concatenate(which)
    # the judge's error is the mean |error| per joint, not its square: iteratively reweighted
    # least squares (weights 1/|e| per joint) fits that, from w = 0 (sample-and-hold), and
    # stops when a pass does not lower it
    err = np.linalg.norm(y.reshape(-1, 3), axis=-1)
    for _ in range(ORACLE_STEPS):
        sw = np.sqrt(np.repeat(1.0 / np.maximum(err, ORACLE_FLOOR), 3))
        w_new, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
        e_new = np.linalg.norm((y - A @ w_new).reshape(-1, 3), axis=-1)
        if e_new.mean() >= err.mean():
            break
        err = e_new
    gj = g[::3]
    res = {"err_mm": 1e3 * float(err.mean())}
    for name in topology.GROUPS:
        res[f"{name}_mm"] = 1e3 * float(err[gj == name].mean()) if (gj == name).any() \
            else math.nan
    return {**res, **nan}


@dataclass
class RealResult:
    """Per rate, per recording, per method: the judge's numbers."""

    table: dict[float, dict[str, dict[str, dict[str, float]]]] = field(default_factory=dict)

    def methods(self) -> list[str]:
        for per_rec in self.table.values():
            for per_m in per_rec.values():
                return list(per_m)
        return []


def evaluate(caps: list[Capture], cfg: config.Config, rates: Iterable[float] = RATES,
             log: Callable[[str], None] = lambda _m: None,
             methods: Iterable[str] | None = None) -> RealResult:
    """The judge over every recording and rate."""
    run = runners(cfg)
    if methods is not None:
        run = {m: run[m] for m in methods}
    res = RealResult()
    for rate in rates:
        per: dict[str, dict[str, dict[str, float]]] = {}
        for i, cap in enumerate(caps):
            log(f"  withheld frames, {rate:.0f} Hz: {cap.name}")
            per[cap.name] = judge(cap, rate, run, seed=i)
        res.table[rate] = per
    return res


def _f(x: float, nd: int = 1) -> str:
    return "–" if not math.isfinite(x) else f"{x:.{nd}f}"


def render(res: RealResult) -> str:
    """Markdown: per rate, a table per recording (error, ratio to hold and to the best baseline,
    shift, bias, jitter), then the error per joint group averaged over recordings."""
    parts = []
    baselines = [m for m in ("hold", "holt", "1euro", "paper") if m in res.methods()]
    for rate, per in res.table.items():
        lines = [f"#### Real recordings thinned to {rate:.0f} Hz, scored on the withheld frames "
                 f"({len(per)} recordings)", "",
                 "error at display time, mm (÷ hold; ÷ best baseline for edge)", "",
                 "| recording | " + " | ".join(res.methods()) + " |",
                 "|---|" + "---:|" * len(res.methods())]
        ratios: dict[str, list[float]] = {m: [] for m in res.methods()}
        best_ratio: list[float] = []
        for name, row in per.items():
            hold = row["hold"]["err_mm"] if "hold" in row else math.nan
            best = min(row[m]["err_mm"] for m in baselines) if baselines else math.nan
            cells = []
            for m, r in row.items():
                ratios[m].append(r["err_mm"] / hold)
                cell = f"{_f(r['err_mm'])} ({_f(r['err_mm'] / hold, 2)})"
                if m.startswith("edge"):
                    cell += f" [{_f(r['err_mm'] / best, 2)}]"
                    if m == "edge":
                        best_ratio.append(r["err_mm"] / best)
                cells.append(cell)
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("| **mean ratio to hold** | " + " | ".join(
            _f(float(np.mean(v)), 2) for v in ratios.values()) + " |")
        if best_ratio:
            lines += ["", f"edge ÷ best baseline: mean {np.mean(best_ratio):.2f}, worst "
                      f"{np.max(best_ratio):.2f}."]
        lines += ["", "diagnostics per method, mean over recordings (worst): best-shift error "
                  "mm, its shift ms, tracked-joint bias mm (worst joint), jitter mm", "",
                  "| method | error mm | best-shift mm | shift ms | bias mm | worst bias mm "
                  "| jitter mm | jitter ÷ holt |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for m in res.methods():
            rows = [per[n][m] for n in per]
            holt = [per[n]["holt"]["jitter_mm"] for n in per] if "holt" in res.methods() else []

            def mean(key: str, rows: list[dict[str, float]] = rows) -> float:
                vals = [r[key] for r in rows if math.isfinite(r[key])]
                return float(np.mean(vals)) if vals else math.nan

            worst_bias = max((r["bias_max_mm"] for r in rows), default=math.nan)
            jr = [r["jitter_mm"] / h for r, h in zip(rows, holt, strict=False)
                  if math.isfinite(r["jitter_mm"])]
            jr_s = f"{np.mean(jr):.2f} (worst {np.max(jr):.2f})" if jr else "–"
            lines.append(f"| {m} | {_f(mean('err_mm'))} | {_f(mean('shift_mm'))} | "
                         f"{_f(mean('shift_ms'), 0)} | {_f(mean('bias_mm'))} | "
                         f"{_f(worst_bias)} | {_f(mean('jitter_mm'))} | {jr_s} |")
        lines += ["", "error per joint group, mm, mean over recordings", "",
                  "| method | " + " | ".join(topology.GROUPS) + " |",
                  "|---|" + "---:|" * len(topology.GROUPS)]
        for m in res.methods():
            vals = []
            for g in topology.GROUPS:
                v = [per[n][m][f"{g}_mm"] for n in per if math.isfinite(per[n][m][f"{g}_mm"])]
                vals.append(_f(float(np.mean(v))) if v else "–")
            lines.append(f"| {m} | " + " | ".join(vals) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts) + "\n"
