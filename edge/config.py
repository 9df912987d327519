"""One TOML file → one tree of frozen dataclasses. Every default lives here, once.

``load(path)`` validates the whole file before anything starts: an unknown key, a wrong type or
a value out of range raises ConfigError naming ``section.key``, the bad value and what is
accepted. ``with_overrides(cfg, {"pipeline.rate": "30"})`` returns a new validated tree (used by
``edge tune`` and command-line options). ``example()`` renders the commented example file.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge import atomic
from edge.errors import ConfigError

DEFAULT_PATH = Path("/etc/edge/edge.toml")


def _f(default: Any, doc: str, lo: float | None = None, hi: float | None = None,
       choices: tuple[str, ...] = ()) -> Any:
    """A config field: default, one line of prose, and the accepted range or choices."""
    return field(default=default, metadata={"doc": doc, "lo": lo, "hi": hi, "choices": choices})


@dataclass(frozen=True)
class Broker:
    """The embedded broker (``edge broker``, ``edge run``)."""

    backend: str = _f("amqtt", "broker implementation", choices=("amqtt", "mosquitto"))
    host: str = _f("0.0.0.0", "address the listeners bind to")
    port: int = _f(1883, "MQTT over TCP port", 1, 65535)
    ws_port: int = _f(9001, "MQTT over WebSockets port; 0 turns the listener off", 0, 65535)
    max_message_bytes: int = _f(65536, "largest PUBLISH accepted, bytes", 1024, 16_777_216)
    max_connections: int = _f(200, "most clients at once", 1, 100_000)
    keepalive_max: int = _f(60, "longest keep-alive a client may ask for, s", 5, 3600)
    stall_seconds: float = _f(5.0, "drop a client whose send buffer stays full this long, s",
                              0.5, 600.0)
    connect_timeout: float = _f(10.0, "close a connection that sends no CONNECT this long, s "
                                "(amqtt; Mosquitto waits ~90 s)", 0.5, 600.0)
    mosquitto_bin: str = _f("mosquitto", "the mosquitto executable (backend mosquitto)")
    users_file: str = _f("/etc/edge/users", "accounts and roles (edge users); the first start "
                         "creates it with an admin account (in the state directory when this "
                         "path is not writable)")
    open: bool = _f(False, "no accounts at all: anyone may publish anything (a closed lab "
                    "only; warned at every start)")
    allow_anonymous: bool = _f(True, "with a users file: may clients without an account read "
                               "the corrected stream, edge/info and edge/status")
    tls_port: int = _f(0, "MQTT over TLS port (tls_cert and tls_key needed); 0 turns the "
                       "listener off", 0, 65535)
    tls_cert: str = _f("", "TLS certificate chain (PEM file) of the tls_port listener")
    tls_key: str = _f("", "TLS private key (PEM file) of the tls_port listener")
    max_publish_rate: float = _f(200.0, "PUBLISH packets a second one client may keep sending; "
                                 "faster ones are held back (amqtt; 0 off; loopback clients and "
                                 "the daemon's account are exempt)", 0.0, 100_000.0)
    publish_burst: int = _f(200, "PUBLISH packets a client may send at once above "
                            "max_publish_rate", 1, 100_000)
    max_connections_per_address: int = _f(32, "most clients from one source address (amqtt; "
                                          "loopback is exempt)", 1, 100_000)


@dataclass(frozen=True)
class Mqtt:
    """How the daemon and the client commands reach the broker."""

    host: str = _f("localhost", "broker host name or address")
    port: int = _f(1883, "broker TCP port", 1, 65535)
    username: str = _f("", "user name; empty connects anonymously")
    password: str = _f("", "password for username")
    keepalive: int = _f(15, "MQTT keep-alive, s", 2, 3600)
    client_id: str = _f("", "client id prefix; empty picks edge-<role>-<pid>")


@dataclass(frozen=True)
class Daemon:
    """The correction daemon (``edge correct``)."""

    raw_prefix: str = _f("skeleton/raw", "raw frames arrive on <raw_prefix>/<sensor>")
    corrected_prefix: str = _f("skeleton/corrected",
                               "corrected frames go to <corrected_prefix>/<sensor>")
    status_interval: float = _f(1.0, "seconds between retained edge/status updates", 0.1, 3600.0)
    max_sensors: int = _f(16, "most sensors served at once; more are dropped and counted", 1, 1024)
    log_every: float = _f(10.0, "at most one log line per drop reason per this many s", 0.0, 3600.0)
    lock_phase: bool = _f(True, "the output ticks follow the phase of a steady sensor's frames, "
                          "so each goes out just after it arrives, not up to a tick later "
                          "(moving a tick by at most 1 % of a period); false: a fixed grid")


@dataclass(frozen=True)
class Pipeline:
    """The correction pipeline; every key can be changed live with ``edge tune``."""

    method: str = _f("edge", "edge's pipeline, or the paper's method as published",
                     choices=("edge", "paper"))
    rate: float = _f(60.0, "output frames per second per sensor", 1.0, 500.0)
    timeout: float = _f(0.5, "a body silent this long is sent once as lost, s", 0.05, 60.0)
    max_bodies: int = _f(6, "most bodies per frame", 1, 64)
    window: int = _f(5, "average fit: accepted bone lengths in the moving average", 1, 1000)
    tolerance: float = _f(0.05, "average fit: relative bone-length deviation allowed (edge marks "
                          "a tracked bone off by more as fitted)", 0.0, 1.0)
    bone_tolerance: float = _f(0.002, "edge: the output holds every bone within this relative "
                               "deviation of its learned length", 0.0, 1.0)
    bone_fit: float = _f(0.0, "edge: the bone-length fit may move a tracked joint by at most this "
                         "many σ of its learned measurement noise (0: tracked joints stay where "
                         "the filter puts them; estimated and inferred joints take the fit)",
                         0.0, 100.0)
    bone_samples: int = _f(7, "edge: a bone's length is the median of its first this many "
                           "samples, then follows bone_halflife", 1, 1000)
    bone_halflife: float = _f(60.0, "edge: half-life of the learned bone lengths after "
                              "bone_samples, s", 0.01, 1e6)
    process_noise: float = _f(3.0, "Kalman: white-acceleration density, m²/s³ (edge: times the "
                              "group factor)", 1e-6, 1e4)
    adapt_speed: float = _f(1.0, "edge: process noise grows by (speed/adapt_speed)², to 4× at "
                            "most, m/s; 0 off", 0.0, 100.0)
    noise_tracked: float = _f(0.008, "measurement noise of a tracked joint, m (1 σ); edge starts "
                              "from it and learns each group's online", 1e-5, 1.0)
    noise_inferred: float = _f(0.02, "measurement noise of an inferred joint, m (1 σ)", 1e-5, 1.0)
    noise_estimated: float = _f(0.06, "measurement noise of an estimated joint, m (1 σ)",
                                1e-5, 1.0)
    gate: float = _f(12.0, "edge: a measurement more than this many σ off the prediction counts "
                     "as that much noisier (soft gate); 0 off", 0.0, 1000.0)
    max_predict: float = _f(0.1, "longest prediction past the newest frame, s", 0.0, 2.0)
    lead: float = _f(0.01, "edge: extra prediction ahead of the estimated capture time, s",
                     -1.0, 1.0)
    blend: float = _f(0.0, "edge: a correction is blended into the shown pose over this time "
                      "constant instead of jumping, s; 0 off", 0.0, 1.0)
    max_speed: float = _f(15.0, "edge: no joint is shown moving faster than this (a fist in a "
                          "punch or a foot in a kick reaches 10-14 m/s); a larger step is "
                          "spread over frames, m/s; 0 off", 0.0, 1000.0)
    smooth_noise: float = _f(0.1, "edge clean --smooth: noise of a corrected frame the offline "
                             "smoother assumes, m (1 σ)", 1e-5, 1.0)
    torso_noise: float = _f(1.0, "edge: process-noise factor for torso joints", 0.0, 100.0)
    head_noise: float = _f(1.0, "edge: process-noise factor for the neck and head", 0.0, 100.0)
    arm_noise: float = _f(1.0, "edge: process-noise factor for elbows and wrists", 0.0, 100.0)
    hand_noise: float = _f(1.0, "edge: process-noise factor for hands, tips and thumbs", 0.0,
                           100.0)
    leg_noise: float = _f(1.0, "edge: process-noise factor for knees and ankles", 0.0, 100.0)
    foot_noise: float = _f(1.0, "edge: process-noise factor for feet", 0.0, 100.0)


@dataclass(frozen=True)
class Http:
    """The web viewer's HTTP listener."""

    enabled: bool = _f(True, "serve the viewer")
    host: str = _f("0.0.0.0", "address the HTTP listener binds to")
    port: int = _f(8080, "HTTP port", 1, 65535)


@dataclass(frozen=True)
class Fusion:
    """Several sensors fused into one skeleton per person (docs/fusion.md)."""

    enabled: bool = _f(True, "fuse when two or more sensors see the same people")
    sensors: tuple[str, ...] = _f((), "which sensors; empty: all")
    reference: str = _f("", "whose camera space the fused stream uses; empty: the first in "
                        "sensors, else the first to appear (alphabetical)")
    name: str = _f("fused", "the fused stream goes to <corrected_prefix>/<name>")


@dataclass(frozen=True)
class Rig:
    """Bone rotations (RIG/1, docs/rig.md) published beside every corrected stream."""

    enabled: bool = _f(True, "publish <prefix>/<sensor> for every corrected stream")
    on_demand: bool = _f(True, "solve it only while someone subscribes, where edge can tell "
                         "(edge's broker: its subscriptions); false: every frame")
    prefix: str = _f("skeleton/rig", "rig frames go out on <prefix>/<sensor>")
    max_twist_speed: float = _f(20.0, "no bone twists faster than this about its own axis, "
                                "rad/s (no flips)", 0.1, 1000.0)
    twist_smoothing: float = _f(0.03, "time constant of the low-pass on the twist cues (thumb, "
                                "elbow and knee planes), s; 0 off", 0.0, 10.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration; one instance is passed down, never a global."""

    broker: Broker = field(default_factory=Broker)
    mqtt: Mqtt = field(default_factory=Mqtt)
    daemon: Daemon = field(default_factory=Daemon)
    pipeline: Pipeline = field(default_factory=Pipeline)
    http: Http = field(default_factory=Http)
    fusion: Fusion = field(default_factory=Fusion)
    rig: Rig = field(default_factory=Rig)


# ``edge tune --preset``: pipeline settings measured by ``edge eval`` on real recordings sent at
# 20 Hz and scored on the withheld frames (docs/quality.md), error ÷ sample-and-hold's:
# default 0.85 (worst recording 1.01), jitter 1.09× Holt's; responsive (no speed limit): the
# same error, jitter 1.10× Holt's, and jumps where the sensor jumps; smooth (corrections
# blended over 50 ms): jitter 0.58× Holt's, error 1.20 (worst 1.39).
PRESETS: dict[str, dict[str, str]] = {
    "responsive": {"pipeline.max_speed": "0"},
    "default": {},
    "smooth": {"pipeline.blend": "0.05"},
}

SECTIONS = {f.name: typing.get_type_hints(Config)[f.name] for f in dataclasses.fields(Config)}


def _accepts(f: dataclasses.Field[Any], kind: type) -> str:
    md = f.metadata
    if typing.get_origin(kind) is tuple:
        return "a list of strings"
    if md["choices"]:
        return "one of " + ", ".join(repr(c) for c in md["choices"])
    if kind is bool:
        return "true or false"
    if md["lo"] is not None:
        return f"{kind.__name__} from {md['lo']:g} to {md['hi']:g}"
    return kind.__name__


def _coerce(key: str, f: dataclasses.Field[Any], kind: type, value: Any) -> Any:
    """Check one value against its field; strings (from the CLI) are parsed first."""
    given = value
    if typing.get_origin(kind) is tuple:  # a list of names; from the CLI, comma-separated
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{key} = {given!r}: expected {_accepts(f, kind)}")
        return tuple(value)
    if isinstance(value, str) and kind is not str:
        text = value.strip().lower()
        try:
            if kind is bool:
                if text not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                    raise ValueError
                value = text in ("true", "1", "yes", "on")
            else:
                value = kind(text)
        except ValueError:
            raise ConfigError(f"{key} = {given!r}: expected {_accepts(f, kind)}") from None
    ok = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        raise ConfigError(f"{key} = {given!r}: expected {_accepts(f, kind)}")
    md = f.metadata
    if md["choices"] and value not in md["choices"]:
        raise ConfigError(f"{key} = {given!r}: expected {_accepts(f, kind)}")
    if md["lo"] is not None and not (md["lo"] <= value <= md["hi"]):
        raise ConfigError(f"{key} = {given!r}: expected {_accepts(f, kind)}")
    return value


def _section(name: str, cls: type[Any], table: Any, base: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(f"unknown key {name}.{key}; known: {', '.join(fields)}")
        values[key] = _coerce(f"{name}.{key}", fields[key], hints[key], value)
    return dataclasses.replace(base, **values)


def from_dict(data: dict[str, Any], base: Config | None = None) -> Config:
    """Validate a parsed TOML document on top of ``base`` (defaults when None)."""
    cfg = base or Config()
    updates = {}
    for name, table in data.items():
        if name not in SECTIONS:
            raise ConfigError(f"unknown section [{name}]; known: {', '.join(SECTIONS)}")
        updates[name] = _section(name, SECTIONS[name], table, getattr(cfg, name))
    return dataclasses.replace(cfg, **updates)


def with_overrides(cfg: Config, pairs: dict[str, Any]) -> Config:
    """Apply ``{"section.key": value}`` overrides (strings parsed), all or nothing."""
    nested: dict[str, dict[str, Any]] = {}
    for dotted, value in pairs.items():
        name, sep, key = dotted.partition(".")
        if not sep:
            raise ConfigError(f"{dotted!r}: expected section.key, e.g. pipeline.rate")
        nested.setdefault(name, {})[key] = value
    return from_dict(nested, cfg)


def resolve_path(path: str | os.PathLike[str] | None) -> Path | None:
    """``--config`` beats ``EDGE_CONFIG`` beats /etc/edge/edge.toml (used only if it exists)."""
    if path:
        return Path(path)
    env = os.environ.get("EDGE_CONFIG")
    if env:
        return Path(env)
    return DEFAULT_PATH if DEFAULT_PATH.exists() else None


def load(path: str | os.PathLike[str] | None = None) -> Config:
    """Load and validate the config file (see ``resolve_path``); defaults when there is none."""
    p = resolve_path(path)
    if p is None:
        return Config()
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {p} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p}: {exc}") from None
    return from_dict(data)


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The tree as plain nested dicts (for ``edge config show`` and edge/info)."""
    return dataclasses.asdict(cfg)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)


def dumps(cfg: Config, *, commented: bool = False, only_changed: bool = False) -> str:
    """Render TOML: every key with a line of prose; ``commented`` gives the example file."""
    default = Config()
    out = []
    for name, cls in SECTIONS.items():
        section, base = getattr(cfg, name), getattr(default, name)
        lines = []
        for f in dataclasses.fields(cls):
            value = getattr(section, f.name)
            if only_changed and value == getattr(base, f.name):
                continue
            lines.append(f"# {f.metadata['doc']}")
            lines.append(f"{'# ' if commented else ''}{f.name} = {_toml_value(value)}")
        if lines:
            doc = (cls.__doc__ or "").strip().splitlines()[0]
            out.append(f"# {doc}\n[{name}]\n" + "\n".join(lines))
    return "\n\n".join(out) + "\n"


def example() -> str:
    """The example config: every key commented out at its default."""
    head = "# edge configuration. Every key is shown at its default; uncomment to change.\n\n"
    return head + dumps(Config(), commented=True)


def save_overrides(path: Path, pairs: dict[str, Any]) -> Config:
    """Validate ``pairs`` on top of the file at ``path`` and rewrite it atomically.

    The file keeps only keys that differ from the defaults (plus a header); comments in a
    hand-edited file are not preserved.
    """
    exists = path.exists()
    cfg = with_overrides(load(path) if exists else Config(), pairs)
    text = "# edge configuration, written by edge. Keys not shown are at their defaults.\n\n"
    mode = path.stat().st_mode & 0o777 if exists else 0o640  # keep who may read it
    atomic.write_text(path, text + dumps(cfg, only_changed=True), mode=mode)
    return cfg
