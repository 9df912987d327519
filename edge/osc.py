"""``edge osc``: VRChat full-body trackers over OSC from a corrected (or fused) stream.

One paho thread receives SKEL/1 frames, solves the rig of the followed body (``edge.core.rig``)
and keeps the newest pose; the calling thread sends it on a steady ``rate`` grid (60 Hz) as
``/tracking/trackers/<n>/position`` and ``/rotation`` plus ``/tracking/trackers/head/…`` over
UDP (python-osc). The play space (floor, facing) is calibrated from the body's first seconds
(``edge.core.trackers``). A body silent for ``timeout`` s is no longer sent; the bridge waits
for the next. paho reconnects by itself when the broker restarts.

While connected the bridge keeps a retained ``edge/bridges/<id>`` JSON entry (its will clears
it) that ``edge status`` lists; a broker that does not let it publish there costs only the entry.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import paho.mqtt.client as paho

from edge import config, mqtt, service
from edge.core import frame, rig, trackers
from edge.errors import EdgeError, FrameError

Arr = npt.NDArray[np.float64]

log = logging.getLogger("edge.osc")

BRIDGES_TOPIC = "edge/bridges"
DEFAULT_TARGET = ("127.0.0.1", 9000)
OSCJSON = "_oscjson._tcp.local."
CATCH_UP = 6  # ticks (0.1 s at 60 Hz) of a stalled send loop sent late rather than dropped


@dataclass(frozen=True)
class Options:
    """What ``edge osc`` does: where to send, what to follow, how often."""

    target: tuple[str, int] | None = None  # None: OSCQuery, else DEFAULT_TARGET
    stream: str | None = None  # None: the first skeleton/corrected/<name> seen
    kinds: tuple[str, ...] = trackers.DEFAULT_KINDS
    body: str = "nearest"
    yaw: float | None = None
    height: float | None = None
    rate: float = 60.0
    calibrate: float = 2.0  # s of a body's first frames that fix the play space
    timeout: float = 0.5  # s without the body before its trackers stop
    status: bool = True  # keep the edge/bridges/<id> entry
    corrected_prefix: str = "skeleton/corrected"


def parse_target(text: str) -> tuple[str, int]:
    """``HOST:PORT`` → (host, port); EdgeError naming the text otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EdgeError(f"--target {text!r}: expected HOST:PORT, e.g. 127.0.0.1:9000")
    return host.strip("[]"), int(port)


def parse_kinds(text: str) -> tuple[str, ...]:
    """``hip,chest,feet`` → the tracker kinds, in the order of ``trackers.KINDS``."""
    asked = {w.strip() for w in text.split(",") if w.strip()}
    bad = sorted(asked - set(trackers.KINDS))
    if bad or not asked:
        raise EdgeError(f"--trackers {text!r}: expected some of {','.join(trackers.KINDS)}")
    return tuple(k for k in trackers.KINDS if k in asked)


def find_vrchat(timeout: float = 2.0) -> tuple[str, int] | None:
    """VRChat's OSC input by OSCQuery: browse DNS-SD ``_oscjson._tcp`` for ``VRChat-Client-*``
    and read its ``HOST_INFO`` (``OSC_IP``, ``OSC_PORT``). None when absent or without zeroconf."""
    try:
        import zeroconf
    except ImportError:
        log.info("python-zeroconf not installed: no OSCQuery (pip install 'edge[discovery]')")
        return None
    found: list[tuple[str, int]] = []

    class Listener(zeroconf.ServiceListener):
        def add_service(self, zc: zeroconf.Zeroconf, type_: str, name: str) -> None:
            if name.startswith("VRChat-Client"):
                info = zc.get_service_info(type_, name, timeout=1000)
                if info is not None and info.parsed_addresses() and info.port:
                    found.append((info.parsed_addresses()[0], int(info.port)))

        def update_service(self, zc: zeroconf.Zeroconf, type_: str, name: str) -> None:
            self.add_service(zc, type_, name)

        def remove_service(self, _zc: zeroconf.Zeroconf, _type: str, _name: str) -> None:
            return

    try:
        zc = zeroconf.Zeroconf()
    except OSError as exc:
        log.info("no mDNS here (%s): no OSCQuery", exc)
        return None
    try:
        zeroconf.ServiceBrowser(zc, OSCJSON, Listener())
        end = time.monotonic() + timeout
        while not found and time.monotonic() < end:
            time.sleep(0.05)
    finally:
        zc.close()
    for host, port in found:
        try:
            with urllib.request.urlopen(f"http://{host}:{port}/?HOST_INFO", timeout=2.0) as r:
                info = json.loads(r.read())
            osc_ip = str(info.get("OSC_IP") or host)
            return (host if osc_ip in ("0.0.0.0", "") else osc_ip), int(info["OSC_PORT"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.info("OSCQuery at %s:%d did not answer HOST_INFO: %s", host, port, exc)
    return None


@dataclass
class Pose:
    """The followed body's newest pose: joints ``(J, 3)`` and global rotations ``(B, 4)``."""

    at: float  # monotonic arrival
    body: str
    xyz: Arr = field(repr=False)
    g: Arr = field(repr=False)


class Bridge:
    """The bridge. ``run(stop)`` blocks until ``stop`` is set; ``sender`` is any object with
    python-osc's ``send_message(address, values)`` (default: a UDP client for the target)."""

    def __init__(self, cfg: config.Mqtt, opts: Options, target: tuple[str, int],
                 sender: Any = None) -> None:
        if sender is None:
            from pythonosc.udp_client import SimpleUDPClient

            sender = SimpleUDPClient(target[0], target[1])
        self.cfg, self.opts, self.target, self.sender = cfg, opts, target, sender
        self.id = f"osc-{socket.gethostname()}-{os.getpid()}"
        self.topic = f"{BRIDGES_TOPIC}/{self.id}"
        self.client = mqtt.client(cfg, "osc")
        self.client.reconnect_delay_set(1, 5)
        self.status_on = opts.status
        if self.status_on:
            self.client.will_set(self.topic, b"", qos=1, retain=True)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message
        self.lock = threading.Lock()
        self.rig = rig.Rig()
        self.stream: str | None = None
        self.pose: Pose | None = None
        self.samples: list[tuple[Arr, Arr]] = []
        self.space: trackers.PlaySpace | None = None
        self.first_t: float | None = None
        self.connected_at = 0.0
        self.short_drops = 0
        self.counts = {"frames": 0, "dropped": 0, "sent": 0}
        self.started = time.time()
        self.sent_hz = 0.0
        self.stopping = False

    # -- MQTT (paho's thread) ------------------------------------------------------------
    def _on_connect(self, client: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None
                    ) -> None:
        if rc.is_failure:
            if self.status_on:  # e.g. anonymous may not publish the will on edge/bridges/<id>
                log.warning("broker %s:%d refused the connection (%s): trying again without "
                            "the %s entry", self.cfg.host, self.cfg.port, rc, self.topic)
                self.status_on = False
                client.will_clear()
                return
            log.error("broker %s:%d refused the connection: %s", self.cfg.host, self.cfg.port, rc)
            return
        self.connected_at = time.monotonic()
        name = self.opts.stream
        if name is None:
            sub = f"{self.opts.corrected_prefix}/+"
        else:
            sub = name if "/" in name else f"{self.opts.corrected_prefix}/{name}"
        client.subscribe(sub, 0)
        log.info("connected to %s:%d, following %s", self.cfg.host, self.cfg.port, sub)
        self._publish_status()

    def _on_disconnect(self, _c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None
                       ) -> None:
        if self.stopping or not self.connected_at:
            return
        log.warning("lost the broker %s:%d (%s); reconnecting", self.cfg.host, self.cfg.port, rc)
        if self.status_on and time.monotonic() - self.connected_at < 2.0:
            self.short_drops += 1
            if self.short_drops >= 2:  # the broker drops us for the status entry: go without
                log.warning("the broker closes the connection after the %s entry: running "
                            "without it", self.topic)
                self.status_on = False
                self.client.will_clear()

    def _on_message(self, _c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        if self.stream is None:
            self.stream = msg.topic
            log.info("following the stream %s", msg.topic)
        elif msg.topic != self.stream:
            return
        try:
            fr = frame.parse(msg.payload)
        except FrameError as exc:
            self.counts["dropped"] += 1
            if self.counts["dropped"] in (1, 10, 100) or self.counts["dropped"] % 1000 == 0:
                log.warning("dropped a bad frame (%d so far): %s", self.counts["dropped"], exc)
            return
        self.counts["frames"] += 1
        self.push(fr, time.monotonic())

    def push(self, fr: frame.Frame, now: float) -> None:
        """Take one corrected frame: pick the body, solve its rig, keep its pose."""
        if not rig.supports(fr.topology):
            return
        live = {b.id: b for b in fr.bodies if b.xyz is not None}
        with self.lock:
            current = self.pose.body if self.pose is not None else None
        chosen = self._choose(live, current)
        if chosen is None:  # the body left (lost or gone): stop sending until the next
            with self.lock:
                self.pose = None
            return
        body = live[chosen]
        rf = self.rig.update(frame.Frame(fr.seq, fr.t, (body,), fr.extra))  # this body only
        if rf is None or rf.bodies[0].rot is None:
            return
        rb = rf.bodies[0]
        xyz = body.xyz
        assert xyz is not None and rb.rot is not None
        g = rig.world(rig.table(), rb.rot[None])[0]
        with self.lock:
            self.pose = Pose(now, chosen, xyz, g)
            if self.space is None:
                self.samples.append((xyz, g[0]))
                if self.first_t is None:
                    self.first_t = fr.t
                if fr.t - self.first_t >= self.opts.calibrate or (
                        self.opts.yaw is not None and self.opts.height is not None):
                    self.space = trackers.calibrate(self.samples, self.opts.yaw,
                                                    self.opts.height)
                    self.samples = []
                    log.info("play space: floor at y = %.3f m, yaw %.1f°", self.space.floor,
                             self.space.yaw)

    def _choose(self, live: dict[str, frame.Body], current: str | None) -> str | None:
        if self.opts.body != "nearest":
            return self.opts.body if self.opts.body in live else None
        if current in live:
            return current
        if not live:
            return None
        base = rig.table().topo.index["SpineBase"]

        def distance(b: frame.Body) -> float:
            assert b.xyz is not None
            return float(np.linalg.norm(b.xyz[base]))

        return min(live.values(), key=distance).id

    # -- status --------------------------------------------------------------------------
    def entry(self) -> dict[str, Any]:
        """The ``edge/bridges/<id>`` document."""
        with self.lock:
            body = self.pose.body if self.pose is not None else None
        return {"id": self.id, "kind": "osc", "online": True, "host": socket.gethostname(),
                "pid": os.getpid(), "target": f"{self.target[0]}:{self.target[1]}",
                "stream": self.stream, "body": body, "trackers": list(self.opts.kinds),
                "rate": self.opts.rate, "sent_hz": round(self.sent_hz, 1),
                "frames": self.counts["frames"], "dropped": self.counts["dropped"],
                "started": round(self.started, 3), "time": round(time.time(), 3)}

    def _publish_status(self) -> None:
        if self.status_on and self.client.is_connected():
            self.client.publish(self.topic, json.dumps(self.entry()), qos=1, retain=True)

    # -- sending (the caller's thread) ---------------------------------------------------
    def send(self, now: float) -> bool:
        """Send the newest pose's trackers if it is fresh and the play space known."""
        with self.lock:
            pose, space = self.pose, self.space
        if pose is None or space is None or now - pose.at > self.opts.timeout:
            return False
        for name, p, e in trackers.trackers(self.opts.kinds, pose.xyz, pose.g, space):
            if not (np.isfinite(p).all() and np.isfinite(e).all()):
                continue
            base = f"/tracking/trackers/{name}"
            self.sender.send_message(f"{base}/position", [float(v) for v in p])
            self.sender.send_message(f"{base}/rotation", [float(v) for v in e])
        self.counts["sent"] += 1
        return True

    def run(self, stop: threading.Event, duration: float | None = None) -> int:
        """Serve until ``stop`` is set (or ``duration`` s). Returns the exit code."""
        self.client.connect_async(self.cfg.host, self.cfg.port, keepalive=self.cfg.keepalive)
        self.client.loop_start()
        log.info("sending OSC trackers %s to %s:%d at %g Hz", ",".join(self.opts.kinds),
                 self.target[0], self.target[1], self.opts.rate)
        start = time.monotonic()
        k = 1
        window = (start, 0)
        service.ready()
        status_due = start + 5.0
        try:
            while not stop.is_set():
                now = time.monotonic()
                if duration is not None and now - start >= duration:
                    break
                due = start + k / self.opts.rate
                if now < due:
                    stop.wait(due - now)
                    continue
                try:
                    self.send(now)
                except OSError as exc:  # an unreachable target: keep going
                    log.debug("OSC send failed: %s", exc)
                service.watchdog()
                # a short stall (≤ CATCH_UP ticks) is made up at once, a longer one skipped
                k = max(k + 1, int((now - start) * self.opts.rate) + 1 - CATCH_UP)
                if now >= status_due:
                    self.sent_hz = (self.counts["sent"] - window[1]) / (now - window[0])
                    window = (now, self.counts["sent"])
                    status_due = now + 5.0
                    self._publish_status()
        finally:
            self.stopping = True
            service.stopping()
            if self.status_on and self.client.is_connected():
                info = self.client.publish(self.topic, b"", qos=1, retain=True)
                info.wait_for_publish(1.0)
            self.client.disconnect()
            self.client.loop_stop()
        return 0

