"""The ``edge`` command: thin click commands, each loading config and calling one function."""

from __future__ import annotations

import logging
import sys
import threading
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

def mqtt_options(fn: Any) -> Any:
    """--host/--port/--user/--password, also from EDGE_HOST, EDGE_PORT, EDGE_USER, EDGE_PASSWORD."""
    fn = click.option("--password", envvar="EDGE_PASSWORD", default=None,
                      help="Password [EDGE_PASSWORD].")(fn)
    fn = click.option("--user", envvar="EDGE_USER", default=None, help="User [EDGE_USER].")(fn)
    fn = click.option("--port", "mqtt_port", envvar="EDGE_PORT", type=int, default=None,
                      help="Broker port [EDGE_PORT] (default: mqtt.port, 1883).")(fn)
    return click.option("--host", "mqtt_host", envvar="EDGE_HOST", default=None,
                        help="Broker host [EDGE_HOST] (default: mqtt.host).")(fn)


def mqtt_overrides(mqtt_host: str | None, mqtt_port: int | None, user: str | None,
                   password: str | None) -> dict[str, Any]:
    """The mqtt.* overrides for the connection options."""
    return {"mqtt.host": mqtt_host, "mqtt.port": mqtt_port, "mqtt.username": user,
            "mqtt.password": password}


def setup_logging(name: str, verbose: bool = False) -> None:
    """Journal under systemd, stderr otherwise (edge.service decides)."""
    from edge import service

    service.setup_logging(name, logging.DEBUG if verbose else logging.INFO)


@cli.command()
@mqtt_options
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
@click.pass_context
def correct(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
            password: str | None, verbose: bool) -> None:
    """Run the correction daemon against a broker (default localhost:1883)."""
    from edge import daemon, supervise

    cfg = load_config(ctx, mqtt_overrides(mqtt_host, mqtt_port, user, password))
    setup_logging("edge-correct", verbose)
    path = config.resolve_path(ctx.find_root().params.get("config_path"))
    d = daemon.Daemon(cfg, path)
    stop = threading.Event()
    supervise.install_signals(stop)
    threading.Thread(target=lambda: (stop.wait(), d.stop()), daemon=True,
                     name="signal-watch").start()
    sys.exit(d.run())


def _listen_options(fn: Any) -> Any:
    fn = click.option("--http-port", type=int, default=None, help="Viewer HTTP port.")(fn)
    fn = click.option("--ws-port", type=int, default=None,
                      help="MQTT-over-WebSockets port (0: off).")(fn)
    fn = click.option("--port", type=int, default=None, help="MQTT TCP port (default 1883).")(fn)
    fn = click.option("--host", default=None, help="Listen address (default 0.0.0.0).")(fn)
    return click.option("--backend", type=click.Choice(["amqtt", "mosquitto"]), default=None,
                        help="Broker implementation.")(fn)


def _appliance(ctx: click.Context, backend: str | None, host: str | None, port: int | None,
               ws_port: int | None, http_port: int | None) -> tuple[config.Config, list[Any]]:
    from edge import supervise

    cfg = load_config(ctx, {"broker.backend": backend, "broker.host": host, "broker.port": port,
                            "broker.ws_port": ws_port, "http.port": http_port})
    b = cfg.broker
    cpath = ctx.find_root().params.get("config_path")
    broker_args = ["broker", "--backend", b.backend, "--host", b.host, "--port", str(b.port),
                   "--ws-port", str(b.ws_port)]
    local = "127.0.0.1" if b.host in ("0.0.0.0", "::", "") else b.host
    children = [
        supervise.Child("broker", supervise.edge_argv(cpath, *broker_args)),
        supervise.Child("correct", supervise.edge_argv(cpath, "correct", "--host", local,
                                                       "--port", str(b.port))),
    ]
    return cfg, children


@cli.command()
@_listen_options
@click.pass_context
def run(ctx: click.Context, backend: str | None, host: str | None, port: int | None,
        ws_port: int | None, http_port: int | None) -> None:
    """The appliance: the broker and the correction daemon, supervised."""
    from edge import supervise

    setup_logging("edge-run")
    cfg, children = _appliance(ctx, backend, host, port, ws_port, http_port)
    stop = threading.Event()
    supervise.install_signals(stop)
    local = children[1].argv[-3]
    sys.exit(supervise.supervise(children, stop, (local, cfg.broker.port)))


@cli.command()
@_listen_options
@click.option("--bodies", type=click.IntRange(1, 6), default=2, show_default=True,
              help="People the sensor stand-in shows.")
@click.option("--sensor", default="demo", show_default=True, help="Stand-in sensor name.")
@click.option("--sensor-rate", type=click.FloatRange(1, 120), default=30.0, show_default=True,
              help="Raw frames per second from the stand-in.")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds.")
@click.pass_context
def demo(ctx: click.Context, backend: str | None, host: str | None, port: int | None,
         ws_port: int | None, http_port: int | None, bodies: int, sensor: str,
         sensor_rate: float, duration: float | None) -> None:
    """The appliance plus a built-in sensor stand-in: no hardware needed."""
    from edge import mqtt, supervise
    from edge import sensor as standin

    setup_logging("edge-demo")
    cfg, children = _appliance(ctx, backend, host, port, ws_port, http_port)
    local = children[1].argv[-3]
    stop = threading.Event()
    supervise.install_signals(stop)
    topic = f"{cfg.daemon.raw_prefix}/{sensor}"

    def sensor_loop() -> None:
        if not supervise.wait_port(local, cfg.broker.port, 20.0):
            return
        client = mqtt.client(config.Mqtt(host=local, port=cfg.broker.port), "standin")
        client.connect(local, cfg.broker.port)
        client.loop_start()
        supervise.wait_port(local, cfg.broker.port, 1.0)
        standin.run(client, topic, bodies=bodies, rate=sensor_rate, duration=duration,
                    stop=stop)
        client.loop_stop()
        client.disconnect()
        if duration is not None:
            stop.set()

    addr = supervise.lan_address()
    click.echo(f"edge demo: {bodies} bodies at {sensor_rate:g} Hz on {topic}; corrected at "
               f"{cfg.pipeline.rate:g} Hz on {cfg.daemon.corrected_prefix}/{sensor}")
    click.echo("subscribe from another terminal with:")
    click.echo(f"  mosquitto_sub -h {addr} -p {cfg.broker.port} "
               f"-t '{cfg.daemon.corrected_prefix}/{sensor}' -v")
    click.echo(f"  edge watch --host {addr} --port {cfg.broker.port}")
    if cfg.http.enabled:
        click.echo(f"  viewer: http://{addr}:{cfg.http.port}/")
    threading.Thread(target=sensor_loop, name="stand-in", daemon=True).start()
    sys.exit(supervise.supervise(children, stop, (local, cfg.broker.port)))


@cli.command()
@mqtt_options
@click.option("--topic", default=None, help="Topic filter (default: every corrected sensor).")
@click.option("--once", is_flag=True, help="Print one summary after --duration and exit.")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds.")
@click.pass_context
def watch(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
          password: str | None, topic: str | None, once: bool, duration: float | None) -> None:
    """Show each corrected stream's rate, bodies and joint states, updating in place."""
    from edge import watch as watching

    cfg = load_config(ctx, mqtt_overrides(mqtt_host, mqtt_port, user, password))
    code = watching.watch(cfg, topic or f"{cfg.daemon.corrected_prefix}/+", once=once,
                          duration=duration)
    sys.exit(code)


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


