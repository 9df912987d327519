"""The ``edge`` command: thin click commands, each loading config and calling one function."""

from __future__ import annotations

import sys
from typing import Any

import click

from edge import __version__, config
from edge.errors import EdgeError

EXIT_UNHEALTHY = 1
EXIT_UNREACHABLE = 2
EXIT_USAGE = 3


def load_config(ctx: click.Context, overrides: dict[str, Any] | None = None) -> config.Config:
    """The validated config for this run: file (``--config``/``EDGE_CONFIG``), then options."""
    path = ctx.find_root().params.get("config_path")
    try:
        cfg = config.load(path)
        return config.with_overrides(cfg, {k: v for k, v in (overrides or {}).items()
                                           if v is not None})
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="edge")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), default=None,
              help="Config file (default: $EDGE_CONFIG, else /etc/edge/edge.toml if present).")
def cli(config_path: str | None) -> None:
    """edge: corrected, 60 Hz body tracking for VR over MQTT."""


@cli.command()
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.argument("dst", type=click.Path(dir_okay=False))
@click.option("--rate", type=float, default=None, help="Output rate, Hz (pipeline.rate).")
@click.option("--method", type=click.Choice(["edge", "paper"]), default=None,
              help="Correction method (pipeline.method).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Any pipeline key, e.g. --set process_noise=3.")
@click.option("--smooth", is_flag=True, help="Non-causal RTS smoothing for offline cleanup.")
@click.pass_context
def clean(ctx: click.Context, src: str, dst: str, rate: float | None, method: str | None,
          sets: tuple[str, ...], smooth: bool) -> None:
    """Correct a recording offline, exactly as the live daemon would."""
    from edge import clean as cleaning
    from edge import recording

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
        records = list(recording.read(src, errors=errors))
        out = cleaning.run(records, cfg, stats)
        if smooth:
            from edge import offline

            out = offline.smooth_records(list(out), cfg)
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
    from edge import importers, recording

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


def main() -> None:
    """Console entry point."""
    try:
        cli(standalone_mode=True)
    except EdgeError as exc:  # pragma: no cover - commands convert their own errors
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)


