"""The ``edge`` command: thin click commands, each loading config and calling one function."""

from __future__ import annotations

import logging
import sys
import threading
import time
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

            out = iter(offline.smooth_records(list(out), cfg))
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


def client_config(ctx: click.Context, mqtt_host: str | None, mqtt_port: int | None,
                  user: str | None, password: str | None) -> config.Config:
    """The config of a client command. With no host given anywhere (option, EDGE_HOST, the
    file) and no broker on this machine, the appliance is looked for by mDNS (1.5 s)."""
    cfg = load_config(ctx, mqtt_overrides(mqtt_host, mqtt_port, user, password))
    if mqtt_host is not None or cfg.mqtt.host != config.Mqtt().host:
        return cfg
    from edge import supervise

    if supervise.wait_port(cfg.mqtt.host, cfg.mqtt.port, 0.3):
        return cfg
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
    def relay() -> None:
        stop.wait()
        d.stop()

    threading.Thread(target=relay, daemon=True, name="signal-watch").start()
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
                   "--ws-port", str(b.ws_port), "--http-port", str(cfg.http.port)]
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
    drops = st.get("dropped") or {}
    lines.append("  dropped    " + (", ".join(f"{k} {v}" for k, v in drops.items()) or "none"))
    for name, s in (st.get("sensors") or {}).items():
        lines.append(f"  sensor {name}: {s.get('bodies')} bodies, in {s.get('in_hz')} Hz, "
                     f"out {s.get('out_hz')} Hz ({s.get('topology')})")
    settings = info.get("pipeline") or {}
    if settings:
        shown = ", ".join(f"{k}={settings[k]}" for k in ("method", "rate", "process_noise",
                                                        "noise_tracked", "bone_tolerance")
                          if k in settings)
        lines.append(f"  settings   {shown}")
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
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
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
    from edge import recording, supervise

    cfg = client_config(ctx, mqtt_host, mqtt_port, user, password)
    prefix = topic_filter or f"{cfg.daemon.raw_prefix}/"
    try:
        records = [r for r in recording.read(src) if r.topic.startswith(prefix)]
    except EdgeError as exc:
        raise click.ClickException(str(exc)) from None
    stop = threading.Event()
    supervise.install_signals(stop)
    total = len(records)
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


@cli.group("config")
def config_group() -> None:
    """Check, show or print the example configuration."""


@config_group.command("check")
@click.pass_context
def config_check(ctx: click.Context) -> None:
    """Validate the config file; exit 3 naming the bad key and value."""
    path = config.resolve_path(ctx.find_root().params.get("config_path"))
    try:
        config.load(path)
    except EdgeError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)
    click.echo(f"{path or 'defaults (no config file)'}: ok")


@config_group.command("show")
@click.option("--changed", is_flag=True, help="Only keys that differ from the defaults.")
@click.pass_context
def config_show(ctx: click.Context, changed: bool) -> None:
    """Print the settings in force (file over defaults) as TOML."""
    click.echo(config.dumps(load_config(ctx), only_changed=changed), nl=False)


@config_group.command("example")
def config_example() -> None:
    """Print the example file: every key at its default, commented out."""
    click.echo(config.example(), nl=False)


@cli.group("users")
def users_group() -> None:
    """Manage broker accounts: sensors, the daemon, admins (the broker.users_file)."""


def _users_file(ctx: click.Context) -> str:
    return load_config(ctx).broker.users_file


@users_group.command("add")
@click.argument("name")
@click.option("--role", type=click.Choice(["sensor", "daemon", "admin"]), required=True)
@click.option("--sensor", default="", help="For role sensor: the <sensor> it may publish.")
@click.option("--password", default=None,
              help="The password (default: generate one and print it once).")
@click.pass_context
def users_add(ctx: click.Context, name: str, role: str, sensor: str, password: str | None
              ) -> None:
    """Add or replace an account (takes effect when the broker restarts)."""
    from edge import users

    path = _users_file(ctx)
    secret = password or users.new_password()
    try:
        users.add(path, name, role, sensor, secret)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{name}: {role}{' for ' + sensor if sensor else ''} in {path}")
    if password is None:
        click.echo(f"password: {secret}")


@users_group.command("remove")
@click.argument("name")
@click.pass_context
def users_remove(ctx: click.Context, name: str) -> None:
    """Remove an account."""
    from edge import users

    path = _users_file(ctx)
    try:
        found = users.remove(path, name)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    if not found:
        raise click.ClickException(f"no user {name!r} in {path}")
    click.echo(f"{name}: removed from {path}")


@users_group.command("list")
@click.pass_context
def users_list(ctx: click.Context) -> None:
    """List the accounts (never the passwords)."""
    from pathlib import Path

    from edge import users

    path = _users_file(ctx)
    if not Path(path).exists():
        click.echo(f"{path} does not exist: the broker is open to everyone")
        return
    try:
        found = users.load(path)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    for u in found.values():
        click.echo(f"{u.name:<20} {u.role:<7} {u.sensor}")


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


@cli.command("broker")
@_listen_options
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
@click.pass_context
def eval_(ctx: click.Context, bvh_files: tuple[str, ...], out_dir: str, quick: bool,
          data_dir: str | None, no_plots: bool) -> None:
    """Measure edge against the baselines on simulated Kinect data and real recordings."""
    from pathlib import Path

    from edge.eval import report

    cfg = load_config(ctx)
    data = Path(data_dir) if data_dir else report.shared_data()
    if data is None:
        click.echo("no shared data found: only --bvh files and the bundled recordings",
                   err=True)
    try:
        ev = report.run_report(Path(out_dir), [Path(p) for p in bvh_files], quick=quick,
                               cfg=cfg, data=data, log=lambda s: click.echo(s, err=True),
                               plots=not no_plots)
    except (EdgeError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    if not ev.sets and not ev.real:
        raise click.ClickException("nothing to evaluate: no mocap and no recordings found")
    click.echo(report.render(ev))
    click.echo(f"wrote {out_dir}/report.md" + ("" if no_plots else " and the figures"),
               err=True)


def main() -> None:
    """Console entry point."""
    try:
        cli(standalone_mode=True)
    except EdgeError as exc:  # pragma: no cover - commands convert their own errors
        click.echo(f"error: {exc}", err=True)
        sys.exit(EXIT_USAGE)


