"""``edge osc``: VRChat OSC trackers from a corrected or fused stream (docs/osc.md)."""

from __future__ import annotations

import sys
import threading

import click

from edge.cli.base import EXIT_USAGE, cli, client_config, mqtt_options, setup_logging
from edge.errors import EdgeError


@cli.command()
@mqtt_options
@click.option("--target", envvar="EDGE_OSC_TARGET", default=None, metavar="HOST:PORT",
              help="VRChat's OSC input [EDGE_OSC_TARGET] (default: found by OSCQuery, else "
                   "127.0.0.1:9000).")
@click.option("--stream", envvar="EDGE_OSC_STREAM", default=None, metavar="NAME",
              help="skeleton/corrected/NAME, or a whole topic (default: the first stream seen).")
@click.option("--trackers", "kinds", envvar="EDGE_OSC_TRACKERS",
              default="hip,chest,feet,knees,elbows", show_default=True,
              help="Which trackers: some of hip,chest,feet,knees,elbows.")
@click.option("--body", default="nearest", show_default=True,
              help="The body to follow: nearest (to the sensor), or a body id.")
@click.option("--yaw", type=float, default=None,
              help="Turn the play space by this many degrees (default: face the way the body "
                   "faced in its first seconds).")
@click.option("--height", type=float, default=None,
              help="The sensor's height above the floor, m (default: from the feet).")
@click.option("--rate", type=click.FloatRange(1, 500), default=60.0, show_default=True,
              help="OSC messages per tracker per second.")
@click.option("--no-status", is_flag=True, help="Do not publish the edge/bridges/<id> entry.")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds.")
@click.option("-v", "--verbose", is_flag=True, help="Debug logging.")
@click.pass_context
def osc(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
        password: str | None, target: str | None, stream: str | None, kinds: str, body: str,
        yaw: float | None, height: float | None, rate: float, no_status: bool,
        duration: float | None, verbose: bool) -> None:
    """Send VRChat full-body trackers over OSC (runs on the box or on the VR PC)."""
    from edge import osc as bridge
    from edge import supervise

    setup_logging("edge-osc", verbose)
    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    try:
        where = bridge.parse_target(target) if target else None
        opts = bridge.Options(target=where, stream=stream, kinds=bridge.parse_kinds(kinds),
                              body=body, yaw=yaw, height=height, rate=rate,
                              status=not no_status,
                              corrected_prefix=cfg.daemon.corrected_prefix)
    except EdgeError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)
    if where is None:
        where = bridge.find_vrchat() or bridge.DEFAULT_TARGET
    try:
        import pythonosc  # noqa: F401
    except ImportError:
        click.echo("error: edge osc needs python-osc: pip install 'edge[osc]'", err=True)
        sys.exit(EXIT_USAGE)
    stop = threading.Event()
    supervise.install_signals(stop)
    sys.exit(bridge.Bridge(cfg.mqtt, opts, where).run(stop, duration))
