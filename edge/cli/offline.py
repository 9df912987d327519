"""``edge clean``, ``edge import`` and ``edge eval``: recordings in, recordings and reports out."""

from __future__ import annotations

from typing import Any

import click

from edge.cli.base import (
    cli,
    load_config,
)
from edge.errors import EdgeError


@cli.command()
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.argument("dst", type=click.Path(dir_okay=False))
@click.option("--rate", type=float, default=None, help="Output rate, Hz (pipeline.rate).")
@click.option("--method", type=click.Choice(["edge", "paper"]), default=None,
              help="Correction method (pipeline.method).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Any pipeline key, e.g. --set process_noise=3.")
@click.option("--smooth", is_flag=True, help="Non-causal RTS smoothing for offline cleanup.")
@click.option("--rig", "with_rig", is_flag=True,
              help="Also write each frame's bone rotations (RIG/1 on skeleton/rig/<sensor>).")
@click.pass_context
def clean(ctx: click.Context, src: str, dst: str, rate: float | None, method: str | None,
          sets: tuple[str, ...], smooth: bool, with_rig: bool) -> None:
    """Correct a recording offline, exactly as the live daemon would."""
    from edge.core import clean as cleaning
    from edge.core import recording

    pairs: dict[str, Any] = {"pipeline.rate": rate, "pipeline.method": method}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise click.BadParameter(f"{item!r} is not KEY=VALUE", param_hint="--set")
        pairs[key if "." in key else f"pipeline.{key}"] = value
    cfg = load_config(ctx, pairs)
    stats = cleaning.Stats()
    errors: list[str] = []
    try:
        # a recording in time order (edge record writes them so) streams through, in constant
        # memory; another is read whole and sorted first
        ordered = recording.in_order(src)
        records = recording.read(src, errors=errors)
        out = cleaning.run(records if ordered else list(records), cfg, stats, ordered=ordered)
        if smooth:
            from edge.core import offline

            out = iter(offline.smooth_records(list(out), cfg))
        if with_rig:
            from edge.core import rigframe

            out = rigframe.with_rig(out, cfg)
        with recording.atomic_writer(dst) as writer:
            writer.write_all(out)
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    for line in errors[:5] + stats.errors[:5]:
        click.echo(f"warning: {line}", err=True)
    drops = ", ".join(f"{k} {v}" for k, v in sorted(stats.dropped.items())) or "none"
    click.echo(f"{src}: {stats.frames_in} raw frames in, {stats.frames_out} corrected out "
               f"at {cfg.pipeline.rate:g} Hz; dropped: {drops}; bad lines: {len(errors)}")


@cli.group("import")
def import_() -> None:
    """Convert real Kinect v2 data sets into edge recordings."""


def _import(kind: str, src: str, dst: str, sensor: str, delay: float) -> None:
    from edge import importers
    from edge.core import recording

    reader = importers.laban if kind == "laban" else importers.ntu
    try:
        with recording.atomic_writer(dst) as writer:
            n = writer.write_all(reader(src, topic=f"skeleton/raw/{sensor}", delay=delay))
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{src}: {n} frames → {dst}")


_sensor_opt = click.option("--sensor", default="kinect", show_default=True,
                           help="Sensor name: the topic is skeleton/raw/<sensor>.")
_delay_opt = click.option("--delay", type=float, default=0.02, show_default=True,
                          help="Arrival = capture + delay, s.")


@import_.command("laban")
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.argument("dst", type=click.Path(dir_okay=False))
@_sensor_opt
@_delay_opt
def import_laban(src: str, dst: str, sensor: str, delay: float) -> None:
    """An MSR Labanotation Kinect v2 CSV (its own timestamps)."""
    _import("laban", src, dst, sensor, delay)


@import_.command("ntu")
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.argument("dst", type=click.Path(dir_okay=False))
@_sensor_opt
@_delay_opt
def import_ntu(src: str, dst: str, sensor: str, delay: float) -> None:
    """An NTU RGB+D .skeleton file (30 Hz)."""
    _import("ntu", src, dst, sensor, delay)


@cli.command("eval")
@click.option("--bvh", "bvh_files", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="More mocap (BVH) to evaluate on, beside the bundled sets; repeatable.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="out/eval",
              show_default=True, help="Where report.md and the PNGs go.")
@click.option("--quick", is_flag=True, help="One short clip per set (for a fast look).")
@click.option("--data", "data_dir", type=click.Path(file_okay=False), default=None,
              help="Shared data (mocap, real recordings); default $EDGE_SHARED_DATA or "
                   "../shared/data beside the repository.")
@click.option("--no-plots", is_flag=True, help="Only the tables.")
@click.option("--no-family", is_flag=True,
              help="Skip the simulator family and the multi-sensor scenes.")
@click.option("--jobs", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Processes for the family and the multi-sensor scenes.")
@click.option("--write-scenes", "scenes_dir", type=click.Path(file_okay=False), default=None,
              help="Only write the simulated scenes (family and multi-sensor) into this "
                   "directory: scene.jsonl, truth.npz, scene.json each.")
@click.pass_context
def eval_(ctx: click.Context, bvh_files: tuple[str, ...], out_dir: str, quick: bool,
          data_dir: str | None, no_plots: bool, no_family: bool, jobs: int,
          scenes_dir: str | None) -> None:
    """Measure edge against the baselines on simulated Kinect data and real recordings."""
    from pathlib import Path

    from edge.eval import report

    cfg = load_config(ctx)
    data = Path(data_dir) if data_dir else report.shared_data()
    if scenes_dir is not None:
        from edge.eval import scenes

        try:
            written = scenes.write_all(Path(scenes_dir), quick=quick, data=data)
        except (EdgeError, OSError) as exc:
            raise click.ClickException(str(exc)) from None
        click.echo(f"wrote {len(written)} scenes under {scenes_dir}")
        return
    if data is None:
        click.echo("no shared data found: only --bvh files and the bundled recordings",
                   err=True)
    try:
        ev = report.run_report(Path(out_dir), [Path(p) for p in bvh_files], quick=quick,
                               cfg=cfg, data=data, log=lambda s: click.echo(s, err=True),
                               family=not no_family, jobs=jobs)
        if not no_plots and ev.example is not None:
            from edge.eval import plots

            plots.write_all(ev, Path(out_dir))
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    if not ev.sets and not ev.real:
        raise click.ClickException("nothing to evaluate: no mocap and no recordings found")
    click.echo(report.render(ev))
    click.echo(f"wrote {out_dir}/report.md" + ("" if no_plots else " and the figures"),
               err=True)
