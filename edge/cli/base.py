"""The ``edge`` command's root: the click group, config loading and the shared client options.

Each command lives in the module of its area (``offline``, ``appliance``, ``client``, ``admin``)
and registers itself on ``cli``; ``edge.cli`` imports them all."""

from __future__ import annotations

import logging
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


def client_config(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None,
                  user: str | None, password: str | None) -> config.Config:
    """The config of a client command. With no host given anywhere (option, EDGE_HOST, the
    file) and no broker on this machine, the appliance is looked for by mDNS (1.5 s). Run on
    the appliance itself with no user given, it logs in as the local admin when this process
    may read that password (``edge.accounts``)."""
    from edge import accounts

    cfg = load_config(ctx, mqtt_overrides(mqtt_host, mqtt_port, user, password))
    if mqtt_host is not None or cfg.mqtt.host != config.Mqtt().host:
        return accounts.admin_config(cfg)
    from edge import supervise

    if supervise.wait_port(cfg.mqtt.host, cfg.mqtt.port, 0.3):
        return accounts.admin_config(cfg)
    try:
        from edge import discovery

        found = discovery.discover(timeout=1.5)
    except EdgeError:
        return cfg
    for a in found:
        if a.addresses and "mqtt" in a.ports:
            click.echo(f"found {a.name} at {a.addresses[0]}:{a.ports['mqtt']} by mDNS", err=True)
            return config.with_overrides(cfg, {"mqtt.host": a.addresses[0],
                                               "mqtt.port": a.ports["mqtt"]})
    return cfg


def setup_logging(name: str, verbose: bool = False) -> None:
    """Journal under systemd, stderr otherwise (edge.service decides)."""
    from edge import service

    service.setup_logging(name, logging.DEBUG if verbose else logging.INFO)


def listen_options(fn: Any) -> Any:
    fn = click.option("--http-port", type=int, default=None, help="Viewer HTTP port.")(fn)
    fn = click.option("--ws-port", type=int, default=None,
                      help="MQTT-over-WebSockets port (0: off).")(fn)
    fn = click.option("--port", type=int, default=None, help="MQTT TCP port (default 1883).")(fn)
    fn = click.option("--host", default=None, help="Listen address (default 0.0.0.0).")(fn)
    return click.option("--backend", type=click.Choice(["amqtt", "mosquitto"]), default=None,
                        help="Broker implementation.")(fn)


def main() -> None:
    """Console entry point."""
    try:
        cli(standalone_mode=True)
    except EdgeError as exc:  # pragma: no cover - commands convert their own errors
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)
