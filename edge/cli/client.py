"""Client commands against a running appliance: watch, status, tune, record, replay, discover."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import click

from edge import config
from edge.cli.base import (
    EXIT_UNHEALTHY,
    EXIT_UNREACHABLE,
    cli,
    client_config,
    mqtt_options,
)
from edge.errors import EdgeError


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

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    code = watching.watch(cfg, topic or f"{cfg.daemon.corrected_prefix}/+", once=once,
                          duration=duration)
    sys.exit(code)


@cli.command()
@mqtt_options
@click.option("--json", "as_json", is_flag=True, help="Print the status as JSON.")
@click.option("--watch", "watch_s", type=float, default=None, metavar="S",
              help="Refresh every S seconds until Ctrl-C.")
@click.option("--timeout", type=float, default=2.0, show_default=True,
              help="Seconds to wait for the retained status.")
@click.pass_context
def status(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
           password: str | None, as_json: bool, watch_s: float | None, timeout: float) -> None:
    """Is the appliance healthy? Exit 0 healthy, 1 unhealthy, 2 broker unreachable."""
    import json as json_

    from edge import ask

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    while True:
        try:
            snap = ask.fetch(cfg.mqtt, timeout)
        except ask.UnreachableError as exc:
            if as_json:
                click.echo(json_.dumps({"healthy": False, "reachable": False,
                                        "host": cfg.mqtt.host, "port": cfg.mqtt.port,
                                        "problems": [str(exc)]}))
            else:
                click.echo(f"unhealthy: {exc}", err=True)
            if watch_s is None:
                sys.exit(EXIT_UNREACHABLE)
            time.sleep(watch_s)
            continue
        problems = ask.health(snap)
        if as_json:
            click.echo(json_.dumps({"healthy": not problems, "reachable": True,
                                    "host": snap.host, "port": snap.port, "clients": snap.clients,
                                    "problems": problems, "status": snap.status,
                                    "bridges": snap.bridges,
                                    "settings": (snap.info or {}).get("pipeline")}))
        else:
            if watch_s is not None:
                click.clear()
            click.echo(format_status(snap, problems))
        if watch_s is None:
            sys.exit(EXIT_UNHEALTHY if problems else 0)
        time.sleep(watch_s)


def format_status(snap: Any, problems: list[str]) -> str:
    """The one-screen status."""
    st = snap.status or {}
    info = snap.info or {}
    lines = [f"edge {st.get('version', '?')} at {snap.host}:{snap.port}: "
             + ("healthy" if not problems else "UNHEALTHY"),
             "  broker     reachable, clients "
             + (str(snap.clients) if snap.clients is not None else "n/a"),
             f"  daemon     {'online' if st.get('online') else 'offline'}, uptime "
             f"{st.get('uptime', 0):.0f} s, method {st.get('method', '?')}, "
             f"output {st.get('rate', '?')} Hz",
             f"  traffic    in {st.get('in_hz', 0):.1f} Hz, out {st.get('out_hz', 0):.1f} Hz, "
             f"bodies {st.get('bodies', 0)}"]
    lat = st.get("latency_ms") or {}
    if lat:
        lines.append(f"  latency    p50 {lat.get('p50')} ms, p99 {lat.get('p99')} ms")
    clock = st.get("clock") or {}
    if clock.get("follows"):
        lines.append(f"  clock      ticks {clock.get('after_ms')} ms after {clock['follows']}'s "
                     f"frames (spread {clock.get('spread_ms')} ms), "
                     + ("locked" if clock.get("locked") else "not locked: a fixed grid"))
    drops = st.get("dropped") or {}
    lines.append("  dropped    " + (", ".join(f"{k} {v}" for k, v in drops.items()) or "none"))
    for name, s in (st.get("sensors") or {}).items():
        lines.append(f"  sensor {name}: {s.get('bodies')} bodies, in {s.get('in_hz')} Hz, "
                     f"out {s.get('out_hz')} Hz ({s.get('topology')})")
    for name, c in (st.get("calibration") or {}).items():
        res, age = c.get("residual_mm"), c.get("age")
        lines.append(f"  calibration {name}: {c.get('state')}"
                     + (f", residual {res:.0f} mm" if res is not None else "")
                     + (f", age {age:.0f} s" if age is not None else ""))
    settings = info.get("pipeline") or {}
    if settings:
        shown = ", ".join(f"{k}={settings[k]}" for k in ("method", "rate", "process_noise",
                                                        "noise_tracked", "bone_tolerance")
                          if k in settings)
        lines.append(f"  settings   {shown}")
    for b in (getattr(snap, "bridges", None) or {}).values():
        lines.append(f"  bridge {b.get('id')}: {b.get('kind')} → {b.get('target')}, stream "
                     f"{b.get('stream')}, body {b.get('body')}, {b.get('sent_hz')} Hz")
    lines += [f"  problem    {p}" for p in problems]
    return "\n".join(lines)


@cli.command()
@mqtt_options
@click.argument("pairs", nargs=-1, metavar="KEY=VALUE...")
@click.option("--show", is_flag=True, help="Print the pipeline settings in force.")
@click.option("--preset", type=click.Choice(sorted(config.PRESETS)), default=None,
              help="A measured set of settings (docs/quality.md).")
@click.option("--no-persist", is_flag=True, help="Do not write the change to the config file.")
@click.pass_context
def tune(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
         password: str | None, pairs: tuple[str, ...], show: bool, preset: str | None,
         no_persist: bool) -> None:
    """Change pipeline settings live (admin), e.g. edge tune process_noise=3."""
    from edge import ask

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    changes: dict[str, Any] = {}
    if preset is not None:
        keys = {k for p in config.PRESETS.values() for k in p}
        defaults = config.to_dict(config.Config())
        changes.update({k: str(defaults["pipeline"][k.split(".", 1)[1]]) for k in keys})
        changes.update(config.PRESETS[preset])
    for item in pairs:
        key, sep, value = item.partition("=")
        if not sep:
            raise click.BadParameter(f"{item!r} is not KEY=VALUE", param_hint="KEY=VALUE")
        changes[key if "." in key else f"pipeline.{key}"] = value
    if not changes and not show:
        raise click.UsageError("give KEY=VALUE pairs, --preset or --show")
    try:
        if changes:
            config.with_overrides(config.Config(), changes)  # refuse bad values before sending
            reply = ask.request(cfg.mqtt, {"cmd": "tune", "set": changes,
                                           "persist": not no_persist})
        else:
            reply = ask.request(cfg.mqtt, {"cmd": "show"})
    except ask.UnreachableError as exc:
        raise click.ClickException(str(exc)) from None
    except EdgeError as exc:
        from edge import accounts

        raise click.ClickException(f"{exc}\n{accounts.missing_admin(cfg)}") from None
    if reply.get("status") != "ok":
        raise click.ClickException(f"refused: {reply.get('error')}")
    data = reply.get("data") or {}
    for key in sorted(data) if show or not changes else [k.split(".", 1)[1] for k in changes]:
        click.echo(f"{key} = {data.get(key)}")
    if changes and reply.get("persisted") is False:
        click.echo("note: not persisted (the daemon runs without a config file)", err=True)


@cli.command()
@mqtt_options
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--topic", "topics", multiple=True,
              help="Topic filter (repeatable; default skeleton/raw/+).")
@click.option("--duration", type=float, default=None, help="Stop after this many seconds.")
@click.pass_context
def record(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
           password: str | None, out: str, topics: tuple[str, ...], duration: float | None
           ) -> None:
    """Record live frames to a JSON Lines file (safe on Ctrl-C: whole lines only)."""
    from edge import record as rec
    from edge import supervise

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    stop = threading.Event()
    supervise.install_signals(stop)
    tty = sys.stderr.isatty()

    def progress(n: int) -> None:
        if tty:
            click.echo(f"\rrecording to {out}: {n} messages", nl=False, err=True)

    try:
        n = rec.record(cfg.mqtt, out, topics or (f"{cfg.daemon.raw_prefix}/+",), duration,
                       stop, progress)
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(("\n" if tty else "") + f"{out}: {n} messages recorded", err=True)


@cli.command()
@mqtt_options
@click.argument("src", type=click.Path(exists=True, dir_okay=False))
@click.option("--speed", type=click.FloatRange(0.01, 100), default=1.0, show_default=True,
              help="Playback speed factor.")
@click.option("--loop", is_flag=True, help="Start again at the end, until Ctrl-C.")
@click.option("--topic", "topic_filter", default=None,
              help="Only records whose topic starts with this (default: raw topics).")
@click.pass_context
def replay(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None, user: str | None,
           password: str | None, src: str, speed: float, loop: bool, topic_filter: str | None
           ) -> None:
    """Publish a recording at its recorded pace, as a sensor would."""
    from edge import record as rec
    from edge import supervise
    from edge.core import recording

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    prefix = topic_filter or f"{cfg.daemon.raw_prefix}/"

    def records() -> Iterator[recording.Record]:  # read as they are sent, again every pass
        return (r for r in recording.read(src) if r.topic.startswith(prefix))

    try:
        total = sum(1 for _ in records())  # (one pass to count them, and to find a bad line
    except EdgeError as exc:  # before anything is sent)
        raise click.ClickException(str(exc)) from None
    stop = threading.Event()
    supervise.install_signals(stop)
    with click.progressbar(length=total, label=f"replay {src}", file=sys.stderr) as bar:
        last = [0]

        def on_sent(n: int) -> None:
            k = (n - 1) % max(total, 1) + 1
            bar.update(k - last[0] if k >= last[0] else k)
            last[0] = k

        try:
            n = rec.replay(cfg.mqtt, records, speed, loop, stop, on_sent)
        except EdgeError as exc:
            raise click.ClickException(str(exc)) from None
    click.echo(f"{src}: {n} messages published", err=True)


@cli.command()
@click.option("--timeout", type=click.FloatRange(0.1, 120.0), default=3.0, show_default=True,
              help="How long to listen for answers, s.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list instead of lines.")
def discover(timeout: float, as_json: bool) -> None:
    """List the edge appliances on the local network (DNS-SD over mDNS); exit 2 if none."""
    import json

    from edge import discovery

    try:
        found = discovery.discover(timeout)
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    if as_json:
        click.echo(json.dumps([a.to_dict() for a in found], indent=2))
    else:
        for a in found:
            click.echo(discovery.describe(a))
    if not found:
        click.echo(f"no edge appliance answered within {timeout:g} s", err=True)
        sys.exit(EXIT_UNREACHABLE)
