"""The long-running processes: ``edge run``, ``edge demo``, ``edge broker``, ``edge correct``
and ``edge viewer``."""

from __future__ import annotations

import sys
import threading
from typing import Any

import click

from edge import config
from edge.cli.base import (
    cli,
    listen_options,
    load_config,
    mqtt_options,
    mqtt_overrides,
    setup_logging,
)
from edge.errors import EdgeError


@cli.command()
@mqtt_options
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
@click.pass_context
def correct(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
            password: str | None, verbose: bool) -> None:
    """Run the correction daemon against a broker (default localhost:1883)."""
    from edge import accounts, daemon, supervise

    cfg = load_config(ctx, mqtt_overrides(mqtt_host, mqtt_port, user, password))
    setup_logging("edge-correct", verbose)
    cfg = accounts.daemon_config(cfg)  # edge's own account, made by the broker's first start
    path = config.resolve_path(ctx.find_root().params.get("config_path"))
    d = daemon.Daemon(cfg, path)
    stop = threading.Event()
    supervise.install_signals(stop)
    def relay() -> None:
        stop.wait()
        d.stop()

    threading.Thread(target=relay, daemon=True, name="signal-watch").start()
    sys.exit(d.run())


def _appliance(ctx: click.Context, backend: str | None, host: str | None, port: int | None,
               ws_port: int | None, http_port: int | None) -> tuple[config.Config, list[Any]]:
    from edge import accounts, supervise

    cfg = load_config(ctx, {"broker.backend": backend, "broker.host": host, "broker.port": port,
                            "broker.ws_port": ws_port, "http.port": http_port})
    b = cfg.broker
    try:
        accounts.ensure(b)  # before the children: the broker reads the accounts at start
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    cpath = ctx.find_root().params.get("config_path")
    broker_args = ["broker", "--backend", b.backend, "--host", b.host, "--port", str(b.port),
                   "--ws-port", str(b.ws_port), "--http-port", str(cfg.http.port)]
    local = "127.0.0.1" if b.host in ("0.0.0.0", "::", "") else b.host
    children = [
        supervise.Child("broker", supervise.edge_argv(cpath, *broker_args)),
        supervise.Child("correct", supervise.edge_argv(cpath, "correct", "--host", local,
                                                       "--port", str(b.port))),
    ]
    return cfg, children


@cli.command()
@listen_options
@click.option("--separate", is_flag=True,
              help="The broker and the daemon as two supervised child processes (as the "
                   "two-service layout's units run them) instead of one process.")
@click.pass_context
def run(ctx: click.Context, backend: str | None, host: str | None, port: int | None,
        ws_port: int | None, http_port: int | None, separate: bool) -> None:
    """The appliance: the broker and the correction daemon, in one process."""
    from edge import supervise

    setup_logging("edge-run")
    cfg, children = _appliance(ctx, backend, host, port, ws_port, http_port)
    if not separate:
        from edge import appliance

        path = config.resolve_path(ctx.find_root().params.get("config_path"))
        try:
            sys.exit(appliance.run(cfg, path))
        except EdgeError as exc:
            raise click.ClickException(str(exc)) from None
    supervise.exec_supervisor(children, (children[1].argv[-3], cfg.broker.port))


@cli.command()
@listen_options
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
    from edge import accounts, mqtt, supervise
    from edge.sensors import standin

    setup_logging("edge-demo")
    cfg, children = _appliance(ctx, backend, host, port, ws_port, http_port)
    try:
        login = accounts.standin(cfg.broker, sensor)  # the stand-in sensor's own account
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    local = children[1].argv[-3]
    stop = threading.Event()
    supervise.install_signals(stop)
    topic = f"{cfg.daemon.raw_prefix}/{sensor}"

    def sensor_loop() -> None:
        if not supervise.wait_port(local, cfg.broker.port, 20.0):
            return
        client = mqtt.client(config.Mqtt(host=local, port=cfg.broker.port,
                                         username=login[0] if login else "",
                                         password=login[1] if login else ""), "standin")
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


@cli.command("broker")
@listen_options
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
@click.pass_context
def broker_(ctx: click.Context, backend: str | None, host: str | None, port: int | None,
            ws_port: int | None, http_port: int | None, verbose: bool) -> None:
    """The MQTT broker (TCP and WebSockets), and the viewer's HTTP listener if http.enabled."""
    from edge import broker, service

    cfg = load_config(ctx, {"broker.backend": backend, "broker.host": host, "broker.port": port,
                            "broker.ws_port": ws_port, "http.port": http_port})
    setup_logging("edge-broker", verbose)
    try:
        code = broker.serve(cfg, on_ready=service.ready)
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    sys.exit(code)


@cli.command()
@click.option("--host", default=None, help="Listen address (http.host, default 0.0.0.0).")
@click.option("--port", type=int, default=None, help="HTTP port (http.port, default 8080).")
@click.option("--ws-port", type=int, default=None,
              help="The broker's MQTT-over-WebSockets port the page connects to "
                   "(broker.ws_port, default 9001).")
@click.pass_context
def viewer(ctx: click.Context, host: str | None, port: int | None, ws_port: int | None) -> None:
    """Serve the web viewer on its own (the broker serves it too unless http.enabled = false)."""
    from edge import http

    cfg = load_config(ctx, {"http.host": host, "http.port": port, "broker.ws_port": ws_port})
    click.echo(f"edge viewer: http://{cfg.http.host}:{cfg.http.port}/ "
               f"(MQTT over WebSockets on port {cfg.broker.ws_port} of the page's host)")
    try:
        http.run(cfg)
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
