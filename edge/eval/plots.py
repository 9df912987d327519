"""The figures of ``edge eval`` (matplotlib, Agg): error over time per method, one joint's
trajectory raw against corrected, and a before/after skeleton pair like the paper's figures
(joints coloured by their state: fitted blue, estimated red)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from edge.core import frame, topology
from edge.core.frame import E, F, I, N, T
from edge.eval import metrics
from edge.eval.methods import METHODS
from edge.eval.report import Clip, Evaluation

Array = npt.NDArray[np.float64]

COLOURS = {"hold": "#999999", "holt": "#e69f00", "1euro": "#56b4e9", "paper": "#cc79a7",
           "edge": "#0072b2", "edge --smooth": "#009e73", "truth": "#000000", "raw": "#d55e00"}
STATE_COLOURS = {N: "#000000", I: "#888888", T: "#ffffff", F: "#1f5fd6", E: "#d62728"}
STATE_NAMES = {N: "not tracked", I: "inferred", T: "tracked", F: "fitted", E: "estimated"}


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _raw(clip: Clip) -> tuple[Array, Array, npt.NDArray[np.int8], Array]:
    """Raw frames of body 1: capture times, positions, states, arrival times."""
    t, xyz, st, arr = [], [], [], []
    for rec in clip.records:
        fr = frame.parse(rec.payload)
        body = fr.bodies[0]
        if body.xyz is None or body.state is None:
            continue
        t.append(fr.t)
        xyz.append(body.xyz)
        st.append(body.state)
        arr.append(rec.t)
    return np.array(t), np.stack(xyz), np.stack(st), np.array(arr)


def error_over_time(ev: Evaluation, path: Path) -> None:
    """Mean joint error at display time against time, each method, 0.5 s running mean."""
    plt = _pyplot()
    clip = ev.example
    assert clip is not None
    fig, ax = plt.subplots(figsize=(8.0, 3.0), dpi=90)
    for m in METHODS:
        tr = metrics.track(ev.outputs[m])
        err, _ = metrics.errors(tr, clip.truth)
        ok = np.isfinite(err).all(axis=1)
        e = np.zeros(len(err))
        e[ok] = err[ok].mean(axis=1) * 1e3
        k = 30  # 0.5 s at 60 Hz
        smooth = np.convolve(np.where(ok, e, 0.0), np.ones(k) / k, mode="same")
        ax.plot(tr.tau[ok], smooth[ok], lw=1.2, color=COLOURS[m], label=m)
    ax.set_xlabel("time, s")
    ax.set_ylabel("mean joint error, mm")
    ax.set_ylim(bottom=0)
    ax.set_title(f"Error at display time: {clip.spec.name}", fontsize=9)
    ax.legend(fontsize=7, ncol=6, loc="upper center", frameon=False)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _spell(clip: Clip, joints: list[int], width: float) -> tuple[int, float, float]:
    """The joint and time window (``width`` s) holding the longest not-tracked spell."""
    st = clip.truth.state
    best = (joints[0], 0.0, -1)
    for j in joints:
        run = 0
        for k in range(len(st)):
            run = run + 1 if st[k, j] == N else 0
            if run > best[2]:
                best = (j, float(clip.truth.tc[k]), run)
    j, end, run = best
    mid = end - 0.5 * run / 30.0
    lo = max(float(clip.truth.t[0]), mid - 0.5 * width)
    return j, lo, lo + width


def trajectory(ev: Evaluation, path: Path) -> None:
    """One joint's height over a few seconds: truth, raw samples by state, and the methods."""
    plt = _pyplot()
    clip = ev.example
    assert clip is not None
    topo = topology.get()
    arm = [topo.index[n] for n in ("WristRight", "WristLeft", "ElbowRight", "ElbowLeft",
                                   "KneeRight", "KneeLeft")]
    j, lo, hi = _spell(clip, arm, 4.0)
    fig, ax = plt.subplots(figsize=(8.0, 3.2), dpi=90)
    tt = np.linspace(lo, hi, 400)
    ax.plot(tt, clip.truth.at(tt)[:, j, 1], color=COLOURS["truth"], lw=2.0, alpha=0.35,
            label="truth")
    t, xyz, st, _ = _raw(clip)
    w = (t >= lo) & (t <= hi)
    for s, marker in ((T, "o"), (I, "x"), (N, "v")):
        m = w & (st[:, j] == s)
        ax.scatter(t[m], xyz[m, j, 1], s=10, color=COLOURS["raw"], marker=marker,
                   alpha=1.0 if s == T else 0.7, label=f"raw, {STATE_NAMES[s]}", zorder=3)
    for m in ("holt", "paper", "edge", "edge --smooth"):
        tr = metrics.track(ev.outputs[m])
        k = (tr.tau >= lo) & (tr.tau <= hi)
        ax.plot(tr.tau[k], tr.xyz[k, j, 1], color=COLOURS[m], lw=1.1, label=m)
    ax.set_xlim(lo, hi)
    ax.set_xlabel("time, s (display time for the methods, capture time for raw)")
    ax.set_ylabel(f"{topo.joints[j]} height y, m")
    ax.set_title(f"{topo.joints[j]}: raw against corrected (60 Hz), {clip.spec.name}",
                 fontsize=9)
    ax.legend(fontsize=7, ncol=4, frameon=False)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _draw(ax: Any, xyz: Array, state: npt.NDArray[np.int8], truth: Array) -> None:
    topo = topology.get()
    for c, p in zip(topo.bone_child.tolist(), topo.bone_parent.tolist(), strict=True):
        ax.plot([-truth[c, 0], -truth[p, 0]], [truth[c, 1], truth[p, 1]], color="#000000",
                lw=3.0, alpha=0.12, solid_capstyle="round")
        ax.plot([-xyz[c, 0], -xyz[p, 0]], [xyz[c, 1], xyz[p, 1]], color="#444444", lw=1.2)
    for s, colour in STATE_COLOURS.items():
        m = state == s
        if m.any():
            ax.scatter(-xyz[m, 0], xyz[m, 1], s=28, color=colour, edgecolors="#222222",
                       linewidths=0.7, zorder=3, label=STATE_NAMES[s])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def skeletons(ev: Evaluation, path: Path) -> None:
    """Before/after: the raw frame (tracked white, inferred grey, not tracked black) and edge's
    corrected frame shown at the same instant (fitted blue, estimated red), over the truth."""
    plt = _pyplot()
    clip = ev.example
    assert clip is not None
    t, xyz, st, arrival = _raw(clip)
    hidden = (st == N).sum(axis=1) + 0.3 * (st == I).sum(axis=1)
    k = int(np.argmax(hidden[len(hidden) // 10:])) + len(hidden) // 10
    tr = metrics.track(ev.outputs["edge"])
    i = int(np.searchsorted(tr.tau, arrival[k] + 1e-9))
    i = min(i, len(tr.tau) - 1)
    fig, axes = plt.subplots(1, 2, figsize=(6.4, 4.0), dpi=90, sharey=True)
    _draw(axes[0], xyz[k], st[k], clip.truth.at(np.array([t[k]]))[0])
    axes[0].set_title(f"raw, captured at {t[k]:.2f} s", fontsize=9)
    _draw(axes[1], tr.xyz[i], tr.state[i], clip.truth.at(tr.tau[i:i + 1])[0])
    axes[1].set_title(f"edge, shown at {tr.tau[i]:.2f} s", fontsize=9)
    handles = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles[lab] = h
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=5, fontsize=7,
               frameon=False)
    fig.suptitle("Before and after (faint: the truth)", fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path)
    plt.close(fig)


def write_all(ev: Evaluation, out: Path) -> list[Path]:
    """Write the three figures into ``out``; returns their paths."""
    paths = [out / "error_over_time.png", out / "trajectory.png", out / "skeletons.png"]
    error_over_time(ev, paths[0])
    trajectory(ev, paths[1])
    skeletons(ev, paths[2])
    return paths
