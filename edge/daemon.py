"""The correction daemon (``edge correct``): raw frames in over MQTT, 60 Hz corrected frames out.

One thread runs everything: ``mqtt.loop`` waits for the broker's data until the next output
tick (messages are stamped on arrival with the monotonic clock and pushed into their sensor's
pipeline at once, so their work is done between ticks), then every sensor's pipeline ticks and
its frame is published, QoS 0, not retained. Output timing therefore comes from the monotonic
clock, never from input; a stale frame is never queued (there is no queue).

Topics: ``<raw_prefix>/<sensor>`` in; ``<corrected_prefix>/<sensor>`` out (nothing else under
that prefix but fused streams: a viewer overlays raw frames from ``<raw_prefix>/<sensor>``,
which anyone may read); retained ``edge/info`` and ``edge/status`` (will: offline); requests on
``edge/control`` (docs/topics.md). Every parsed raw frame passes ``edge.core.sanity`` before its
pipeline. With two or more sensors, ``edge.fusion`` adds the fused stream
``<corrected_prefix>/<fusion.name>`` and the retained ``edge/calibration``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as paho

from edge import FORMAT, __version__, accounts, config, fusion, mqtt, service, users
from edge.core import frame, rig, rigframe, sanity, topology
from edge.core.clock import Clock
from edge.core.pipeline import SensorPipeline
from edge.errors import ConfigError, FrameError

log = logging.getLogger("edge.correct")

INFO_TOPIC = "edge/info"
STATUS_TOPIC = "edge/status"
CONTROL_TOPIC = "edge/control"
BROKER_TOPIC = "edge/broker"  # the broker's retained counters, carried into edge/status
OFFLINE = json.dumps({"state": "offline", "online": False})


@dataclass
class Sensor:
    """One sensor's pipeline and its counters."""

    pipe: SensorPipeline
    gate: sanity.Tracker = field(default_factory=sanity.Tracker)
    frames_in: int = 0
    frames_out: int = 0
    last_arrival: float = 0.0
    unsent: float | None = None  # arrival of the newest frame not yet in an output frame
    rates: tuple[float, float] = (0.0, 0.0)
    counted: tuple[int, int] = (0, 0)
    rigger: rig.Rig | None = None  # bone rotations of this stream (cfg.rig, docs/rig.md)


@dataclass
class Drops:
    """Frames dropped by reason, logged at most once per ``every`` seconds per reason."""

    every: float
    counts: Counter[str] = field(default_factory=Counter)
    logged: dict[str, tuple[float, int]] = field(default_factory=dict)

    def add(self, reason: str, where: str, detail: str, now: float) -> None:
        self.counts[reason] += 1
        last, count = self.logged.get(reason, (-math.inf, 0))
        if now - last >= self.every:
            more = self.counts[reason] - count - 1
            extra = f" ({more} more since the last report)" if more > 0 else ""
            log.warning("dropped %s frame from %s: %s%s", reason, where, detail, extra,
                        extra={"reason": reason, "sensor": where})
            self.logged[reason] = (now, self.counts[reason])


class Daemon:
    """The correction daemon. ``run()`` blocks until ``stop()`` (or a signal handler) is called."""

    def __init__(self, cfg: config.Config, config_path: Path | None = None) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.sensors: dict[str, Sensor] = {}
        self.drops = Drops(cfg.daemon.log_every)
        self.latency: deque[float] = deque(maxlen=2048)  # s, arrival → first output with it
        self.stop_event = threading.Event()
        self.connected = False
        self.subscribed = False
        self.started = time.monotonic()
        self.client = mqtt.client(cfg.mqtt, "correct")
        self.client.will_set(STATUS_TOPIC, OFFLINE, qos=1, retain=True)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_subscribe = self._on_subscribe
        self.client.on_message = self._on_message
        self.backoff = mqtt.Backoff()
        self.clock: Clock | None = None  # the output ticks (edge.core.clock)
        self.broker: dict[str, Any] = {}  # the newest edge/broker document
        self.fused = (fusion.Fused(cfg, self.started, fusion.state_path())
                      if cfg.fusion.enabled else None)
        # whether a topic has subscribers, where the broker can tell (set by edge.appliance)
        self.wants: Callable[[str], bool] | None = None
        self.reported: tuple[str, ...] | None = None  # the filters edge/broker lists

    # -- MQTT callbacks (run inside client.loop, on this thread) -------------------------
    def _on_connect(self, client: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None
                    ) -> None:
        if rc.is_failure:
            log.error("broker %s:%d refused the connection: %s", self.cfg.mqtt.host,
                      self.cfg.mqtt.port, rc)
            return
        self.connected = True
        self.backoff.reset()
        dc = self.cfg.daemon
        client.subscribe([(f"{dc.raw_prefix}/+", 0), (CONTROL_TOPIC, 0)])
        client.subscribe(BROKER_TOPIC, 0)  # on its own: a broker without it still gets READY
        self._publish_info()
        log.info("connected to %s:%d", self.cfg.mqtt.host, self.cfg.mqtt.port)

    def _on_subscribe(self, _c: paho.Client, _u: Any, _mid: int, codes: Any, _p: Any) -> None:
        if any(getattr(c, "is_failure", False) for c in codes):
            log.error("broker refused a subscription: %s", codes)
            return
        if not self.subscribed:
            self.subscribed = True
            service.ready()
        self._publish_status()

    def _on_disconnect(self, _c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None
                       ) -> None:
        if self.connected:
            log.warning("lost the broker %s:%d: %s", self.cfg.mqtt.host, self.cfg.mqtt.port, rc)
        self.connected = False

    def _on_message(self, _c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        now = time.monotonic()
        if msg.topic == BROKER_TOPIC:
            self._broker_report(msg.payload)
            return
        if msg.topic == CONTROL_TOPIC:
            self._control(msg.payload)
            return
        self._raw(msg.topic[len(self.cfg.daemon.raw_prefix) + 1:], msg.payload, now)

    def _raw(self, name: str, payload: bytes | bytearray, now: float) -> None:
        """One raw frame of sensor ``name``: parsed, gated, pushed into its pipeline."""
        dc, pc = self.cfg.daemon, self.cfg.pipeline
        try:
            fr = frame.parse(payload, max_bodies=pc.max_bodies)
        except FrameError as exc:
            self.drops.add(exc.reason, name, str(exc), now)
            return
        sensor = self.sensors.get(name)
        topo = topology.get(fr.topology)
        if sensor is None or sensor.pipe.topo is not topo:
            if sensor is None and len(self.sensors) >= dc.max_sensors:
                self.drops.add("too_many_sensors", name, f"limit {dc.max_sensors}", now)
                return
            sensor = Sensor(SensorPipeline(pc, topo))
            self.sensors[name] = sensor
            log.info("new sensor %s (%s)", name, topo.name, extra={"sensor": name})
        self._push(name, sensor, fr, now)

    def _push(self, name: str, sensor: Sensor, fr: frame.Frame, now: float) -> None:
        verdict = sensor.gate.check(fr, now)  # edge.core.sanity: no poison frame gets in
        try:
            if verdict.reset:  # the sensor's clock changed: its filters start again
                log.info("sensor %s: new clock; its filters start again", name,
                         extra={"sensor": name})
                fresh = SensorPipeline(self.cfg.pipeline, sensor.pipe.topo)
                fresh.out_seq = sensor.pipe.out_seq  # its clients see one stream go on
                sensor.pipe = fresh
            if verdict.restart:  # a body is elsewhere for good: its filters start again
                sensor.pipe.push(sanity.restart_frame(fr, verdict.restart), now)
            if verdict.reason:
                self.drops.add(verdict.reason, name, verdict.detail, now)
                return
            reason = sensor.pipe.push(fr, now)
        except Exception as exc:  # a pipeline bug must not take the daemon (and its stream) down
            log.exception("pipeline error on a frame from %s", name, extra={"sensor": name})
            self.drops.add("pipeline_error", name, repr(exc), now)
            return
        if reason:
            self.drops.add(reason, name, f"seq={fr.seq} t={fr.t}", now)
            return
        sensor.frames_in += 1
        sensor.last_arrival = now
        if self.clock is not None:  # the output ticks follow a steady sensor's phase
            self.clock.arrived(now, name)
        if self.fused is not None and self.fused.fusion.wants(name):
            try:
                self.fused.push(name, fr, now)
            except Exception as exc:  # fusion must not take the per-sensor streams down
                self.drops.add("fusion_error", name, repr(exc), now)
        if sensor.unsent is None:
            sensor.unsent = now

    def _broker_report(self, payload: bytes | bytearray) -> None:
        """Keep the broker's counters (edge/broker) for edge/status, and its clients' filters."""
        with contextlib.suppress(ValueError):
            report = json.loads(payload)
            self.broker = report if isinstance(report, dict) else {}
            got = self.broker.get("filters")
            self.reported = tuple(got) if isinstance(got, list) else None

    def wanted(self, topic: str) -> bool:
        """Whether anyone subscribes to ``topic``: in the broker's process (edge run) its own
        table or Mosquitto's log (``wants``); beside edge's broker in another process, the
        filters its ``edge/broker`` lists; True when neither can tell (another broker)."""
        if self.wants is not None:
            return self.wants(topic)
        filters = self.reported
        return filters is None or any(isinstance(f, str) and users.matches(f, topic)
                                      for f in filters)

    # -- control -------------------------------------------------------------------------
    def _control(self, payload: bytes | bytearray) -> None:
        """``{"id", "cmd": "show"|"tune", "set": {key: value}, "persist": bool, "reply_to"}``."""
        try:
            req = json.loads(payload)
            if not isinstance(req, dict):
                raise ValueError("request must be a JSON object")
        except ValueError as exc:
            log.warning("bad control request: %s", exc)
            return
        reply_to = str(req.get("reply_to") or f"{CONTROL_TOPIC}/reply")
        if not reply_to.startswith(f"{CONTROL_TOPIC}/reply") or "+" in reply_to or "#" in reply_to:
            log.warning("control request with reply_to %r outside %s/reply/: ignored",
                        reply_to[:80], CONTROL_TOPIC)
            return
        answer: dict[str, Any] = {"id": req.get("id"), "status": "ok", "data": None,
                                  "error": None}
        try:
            cmd = req.get("cmd")
            if cmd == "show":
                answer["data"] = config.to_dict(self.cfg)["pipeline"]
            elif cmd == "calibration":
                if self.fused is None:
                    raise ConfigError("fusion is off (fusion.enabled = false)")
                answer["data"] = self.fused.control(req, time.monotonic())
                self._publish_calibration(time.monotonic())
            elif cmd == "tune":
                pairs = req.get("set")
                if not isinstance(pairs, dict) or not pairs:
                    raise ConfigError("tune needs a non-empty object 'set' of key: value")
                pairs = {(k if "." in k else f"pipeline.{k}"): v for k, v in pairs.items()}
                bad = [k for k in pairs if not k.startswith("pipeline.")]
                if bad:
                    raise ConfigError(f"{bad[0]}: only pipeline keys can be tuned live")
                new = config.with_overrides(self.cfg, pairs)
                persist = bool(req.get("persist", True)) and self.config_path is not None
                if persist and self.config_path is not None:
                    config.save_overrides(self.config_path, pairs)
                self.apply(new)
                answer["data"] = config.to_dict(self.cfg)["pipeline"]
                answer["persisted"] = persist
            else:
                raise ConfigError(f"unknown cmd {cmd!r}; expected 'show', 'tune' or "
                                  "'calibration'")
        except (ConfigError, OSError) as exc:
            answer.update(status="error", error=str(exc))
        self.client.publish(reply_to, json.dumps(answer), qos=0)

    def apply(self, cfg: config.Config) -> None:
        """Switch to new pipeline parameters live: state and output continue."""
        rate_changed = cfg.pipeline.rate != self.cfg.pipeline.rate
        self.cfg = cfg
        for s in self.sensors.values():
            s.pipe.configure(cfg.pipeline)
        if self.fused is not None:
            self.fused.configure(cfg)
        if rate_changed:
            self.clock = None
        self._publish_info()
        log.info("pipeline settings now: %s", ", ".join(
            f"{k}={v}" for k, v in config.to_dict(cfg)["pipeline"].items()
            if v != getattr(config.Pipeline(), k)) or "defaults")

    # -- publishing ----------------------------------------------------------------------
    def info(self) -> dict[str, Any]:
        cfg = self.cfg
        dc = cfg.daemon
        return {
            "name": "edge",
            "version": __version__,
            "format": FORMAT,
            "rate": cfg.pipeline.rate,
            "topics": {
                "raw": f"{dc.raw_prefix}/+",
                "corrected": f"{dc.corrected_prefix}/+",
                "rig": f"{cfg.rig.prefix}/+" if cfg.rig.enabled else "",
                "status": STATUS_TOPIC,
                "control": CONTROL_TOPIC,
                "info": INFO_TOPIC,
                "calibration": fusion.CALIBRATION_TOPIC,
                "fused": f"{dc.corrected_prefix}/{cfg.fusion.name}",
            },
            "listeners": {"mqtt": cfg.broker.port, "ws": cfg.broker.ws_port,
                          "http": cfg.http.port if cfg.http.enabled else 0},
            "states": {"T": "tracked", "I": "inferred", "F": "fitted", "E": "estimated",
                       "N": "not tracked"},
            "pipeline": config.to_dict(cfg)["pipeline"],
            "topologies": {n: topology.get(n).describe() for n in topology.names()},
        }

    def _publish_info(self) -> None:
        self.client.publish(INFO_TOPIC, json.dumps(self.info()), qos=1, retain=True)

    def status(self, now: float | None = None) -> dict[str, Any]:
        """The live summary published on edge/status (and shown by ``edge status``)."""
        now = time.monotonic() if now is None else now
        lat = np.array(self.latency) * 1000.0
        pct = ({"p50": round(float(np.percentile(lat, 50)), 2),
                "p99": round(float(np.percentile(lat, 99)), 2)} if len(lat) else {})
        sensors = {
            name: {"bodies": s.pipe.active, "in_hz": round(s.rates[0], 2),
                   "out_hz": round(s.rates[1], 2), "frames_in": s.frames_in,
                   "frames_out": s.frames_out, "topology": s.pipe.topo.name,
                   "rig": s.rigger is not None}
            for name, s in sorted(self.sensors.items())
        }
        return {
            "state": "online",
            "online": True,
            "version": __version__,
            "uptime": round(now - self.started, 1),
            "time": round(time.time(), 3),
            "connected": self.connected,
            "sensors": sensors,
            "bodies": sum(s["bodies"] for s in sensors.values()),
            "in_hz": round(sum(s.rates[0] for s in self.sensors.values()), 2),
            "out_hz": round(sum(s.rates[1] for s in self.sensors.values()), 2),
            "dropped": dict(sorted(self.drops.counts.items())),
            "latency_ms": pct,
            "clock": self.clock.describe() if self.clock is not None else {},
            "rate": self.cfg.pipeline.rate,
            "method": self.cfg.pipeline.method,
            "broker": self.broker,
            "calibration": (fusion.summary(self.fused.calibration(now))
                            if self.fused is not None else {}),
        }

    def _publish_status(self) -> None:
        if self.connected:
            self.client.publish(STATUS_TOPIC, json.dumps(self.status()), qos=1, retain=True)
        if self.fused is not None:
            now = time.monotonic()
            if self.fused.changed(now):
                self._publish_calibration(now)
            self.fused.save(now)

    def _publish_calibration(self, now: float) -> None:
        """Retained edge/calibration: every sensor's pose in the reference camera space."""
        if self.connected and self.fused is not None:
            self.client.publish(fusion.CALIBRATION_TOPIC,
                                json.dumps(self.fused.calibration(now)), qos=1, retain=True)

    def _update_rates(self, dt: float) -> None:
        for s in self.sensors.values():
            n_in, n_out = s.counted
            s.rates = ((s.frames_in - n_in) / dt, (s.frames_out - n_out) / dt)
            s.counted = (s.frames_in, s.frames_out)

    # -- the loop ------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """One output tick: every sensor's corrected frame for ``now``."""
        prefix = self.cfg.daemon.corrected_prefix
        for name, s in list(self.sensors.items()):
            out = s.pipe.tick(now)
            if out is None:
                if not s.pipe.active and now - s.last_arrival > 60.0:
                    del self.sensors[name]  # a sensor gone for a minute is forgotten
                continue
            bad = sanity.unsendable(out, self.cfg.pipeline.max_bodies)
            if bad:  # never publish what a client's parser would refuse
                self.drops.add("bad_output", name, bad, now)
                continue
            if self.connected:
                self.client.publish(f"{prefix}/{name}", frame.serialize(out), qos=0)
            self._publish_rig(name, s, out, now)
            s.frames_out += 1
            if s.unsent is not None:
                self.latency.append(now - s.unsent)
                s.unsent = None
        if self.fused is not None:
            self._tick_fused(now, prefix)

    def _tick_fused(self, now: float, prefix: str) -> None:
        assert self.fused is not None
        try:
            out = self.fused.tick(now)
        except Exception as exc:  # logged, rate-limited, by Drops
            self.drops.add("fusion_error", self.fused.name, repr(exc), now)
            return
        if out is None:
            return
        bad = sanity.unsendable(out, self.cfg.pipeline.max_bodies)
        if bad:
            self.drops.add("bad_output", self.fused.name, bad, now)
        elif self.connected:
            self.client.publish(f"{prefix}/{self.fused.name}", frame.serialize(out), qos=0)

    def _own_login(self) -> None:
        """edge's own daemon account when no user is set and the broker is on this machine:
        its first start makes it, and may come after this daemon's (edge.accounts)."""
        m = self.cfg.mqtt
        if m.username or self.cfg.broker.open or not accounts.is_local(m.host):
            return
        login = accounts.find_login(accounts.DAEMON)
        if login is not None:
            self.cfg = accounts.with_login(self.cfg, login)
            self.client.username_pw_set(*login)
            log.info("logged in as edge's own daemon account")

    def _publish_rig(self, name: str, s: Sensor, out: frame.Frame, now: float) -> None:
        """The bone rotations of a corrected frame on ``<rig.prefix>/<sensor>`` (RIG/1)."""
        rc = self.cfg.rig
        if not rc.enabled:
            return
        topic = f"{rc.prefix}/{name}"
        if rc.on_demand and not self.wanted(topic):
            s.rigger = None  # nobody reads it: no solve; a new reader's first frame starts afresh
            return
        if s.rigger is None:
            s.rigger = rig.Rig(rc.max_twist_speed, rc.twist_smoothing)
        try:
            rf = s.rigger.update(out)
        except Exception as exc:  # a rig bug must not take the corrected stream down
            log.exception("rig error on a frame of %s", name, extra={"sensor": name})
            self.drops.add("rig_error", name, repr(exc), now)
            return
        if rf is not None and self.connected:
            self.client.publish(topic, rigframe.serialize(rf), qos=0)

    def _connect(self) -> None:
        self._own_login()
        m = self.cfg.mqtt
        try:
            self.client.connect(m.host, m.port, keepalive=m.keepalive)
        except OSError as exc:
            wait = self.backoff.next()
            log.warning("cannot reach broker %s:%d (%s); retrying in %.1f s", m.host, m.port,
                        exc.strerror or exc, wait)
            self._pause(wait)

    def _pause(self, seconds: float) -> None:
        """Wait out a reconnect delay in slices, so the watchdog keeps hearing from this loop
        while the broker is away (an outage is not a hang)."""
        end = time.monotonic() + seconds
        while not self.stop_event.is_set() and (left := end - time.monotonic()) > 0:
            service.watchdog()
            self.stop_event.wait(min(left, 0.5))

    def run(self) -> int:
        """Serve until stopped. Returns the process exit code."""
        status_due = time.monotonic()
        rates_at = time.monotonic()
        socket_open = False
        while not self.stop_event.is_set():
            if not socket_open:
                self._connect()
                socket_open = self.client.socket() is not None
                continue
            now = time.monotonic()
            if self.clock is None:
                self.clock = Clock(self.cfg.pipeline.rate, now, self.cfg.daemon.lock_phase)
            due = self.clock.due
            if now < due:
                rc = mqtt.loop(self.client, min(due - now, 0.05))
                if rc != paho.MQTT_ERR_SUCCESS:
                    socket_open = False
                    self.connected = False
                    self._pause(self.backoff.next())
                continue
            self.tick(now)
            service.watchdog()
            self.clock.ticked(now)  # the next tick: missed ones skipped, never a burst
            if now >= status_due:
                self._update_rates(max(now - rates_at, 1e-3))
                rates_at = now
                status_due = now + self.cfg.daemon.status_interval
                self._publish_status()
                st = self.status(now)
                service.status(f"{len(self.sensors)} sensors, {st['bodies']} bodies, "
                               f"in {st['in_hz']:.0f} Hz, out {st['out_hz']:.0f} Hz")
        return self._shutdown()

    def _shutdown(self) -> int:
        service.stopping()
        if self.fused is not None:
            self.fused.changed(time.monotonic())
            self.fused.save(time.monotonic(), force=True)
        if self.connected:
            info = self.client.publish(STATUS_TOPIC, OFFLINE, qos=1, retain=True)
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                try:
                    if info.is_published():
                        break
                except RuntimeError:  # the broker went first (stopped with us): the will
                    break  # says offline instead, and the daemon still stops cleanly
                mqtt.loop(self.client, 0.05)
            self.client.disconnect()
            mqtt.loop(self.client, 0.1)
        log.info("stopped")
        return 0

    def stop(self) -> None:
        self.stop_event.set()
