"""``edge sensor kinect`` and ``edge sensor webcam``: the publishers for the camera machines."""

from __future__ import annotations

import socket
import sys
import threading
from typing import Any

import click

from edge.cli.base import EXIT_UNREACHABLE, cli, client_config, mqtt_options, setup_logging
from edge.errors import EdgeError


def _default_sensor() -> str:
    """This machine's host name as a sensor name (the part before any dot, [A-Za-z0-9_-])."""
    name = socket.gethostname().split(".")[0]
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in name) or "sensor"


def sensor_options(fn: Any) -> Any:
    """--sensor, --rate, --duration, -v: what both publishers take besides the client options."""
    fn = click.option("-v", "--verbose", is_flag=True, help="Debug logging.")(fn)
    fn = click.option("--duration", type=click.FloatRange(0, None), default=None,
                      help="Stop after this many seconds.")(fn)
    fn = click.option("--rate", type=click.FloatRange(1, 120), default=None,
                      help="Publish at most this many frames a second (default: every frame).")(fn)
    return click.option("--sensor", default=_default_sensor, show_default="this host's name",
                        help="Sensor name: frames go to skeleton/raw/<sensor>.")(fn)


@cli.group("sensor")
def sensor_group() -> None:
    """Publish a camera's skeletons to the appliance (run these on the camera machine)."""


def _finish(stats: Any) -> None:
    click.echo(stats.summary(), err=True)


@sensor_group.command("kinect")
@mqtt_options
@sensor_options
@click.option("--replay", "replay", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Play a recorded Kinect v2 CSV (MSR Labanotation format) through a stand-in "
                   "for the SDK instead of a sensor (repeatable: one body each).")
@click.option("--loop", is_flag=True, help="With --replay: start again at the end.")
@click.pass_context
def kinect(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
           password: str | None, sensor: str, rate: float | None, duration: float | None,
           verbose: bool, replay: tuple[str, ...], loop: bool) -> None:
    """A Kinect v2 (Windows, Kinect for Windows SDK 2.0; pip install 'edge[kinect]')."""
    from edge import supervise
    from edge.sensors import kinect as kin

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    setup_logging("edge-sensor", verbose)
    topic = f"{cfg.daemon.raw_prefix}/{sensor}"
    stop = threading.Event()
    supervise.install_signals(stop)
    try:
        runtime = kin.Replay(replay, loop=loop) if replay else kin.load()
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"edge sensor kinect: publishing on {topic} to {cfg.mqtt.host}:{cfg.mqtt.port}",
               err=True)
    if replay:
        def end_with_replay() -> None:
            runtime.done.wait()
            stop.set()

        threading.Thread(target=end_with_replay, daemon=True, name="replay-end").start()
    try:
        stats = kin.run(cfg.mqtt, topic, runtime, rate, duration, stop,
                        wait=10.0 if replay else 0.0)
    except EdgeError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_UNREACHABLE)
    finally:
        runtime.close()
    _finish(stats)


@sensor_group.command("webcam")
@mqtt_options
@sensor_options
@click.option("--device", type=click.IntRange(0, None), default=None,
              help="Camera number (OpenCV; default 0 unless --video).")
@click.option("--video", type=click.Path(exists=True, dir_okay=False), default=None,
              help="A video file instead of a camera, played in real time.")
@click.option("--loop", is_flag=True, help="With --video: start again at the end.")
@click.option("--fov", type=click.FloatRange(20, 170), default=None,
              help="The camera's horizontal field of view, degrees (default 65).")
@click.option("--smooth", is_flag=True,
              help="MediaPipe's own landmark smoothing (off: edge smooths, with less delay).")
@click.pass_context
def webcam(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
           password: str | None, sensor: str, rate: float | None, duration: float | None,
           verbose: bool, device: int | None, video: str | None, loop: bool,
           fov: float | None, smooth: bool) -> None:
    """A webcam or a video through MediaPipe Pose, one person (pip install 'edge[webcam]')."""
    from edge import supervise
    from edge.sensors import webcam as cam

    if device is not None and video is not None:
        raise click.UsageError("give --device or --video, not both")
    if device is None and video is None:
        device = 0
    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    setup_logging("edge-sensor", verbose)
    topic = f"{cfg.daemon.raw_prefix}/{sensor}"
    stop = threading.Event()
    supervise.install_signals(stop)
    source = f"video {video}" if video is not None else f"camera {device}"
    click.echo(f"edge sensor webcam: {source} → {topic} on {cfg.mqtt.host}:{cfg.mqtt.port}",
               err=True)
    try:
        stats = cam.run(cfg.mqtt, topic, device=device, video=video,
                        fov=cam.DEFAULT_FOV if fov is None else fov, rate=rate, loop=loop,
                        duration=duration, stop=stop, smooth=smooth)
    except EdgeError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_UNREACHABLE)
    _finish(stats)
