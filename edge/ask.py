"""Client-side requests to a running appliance: read its status, tune it, over MQTT only.

``fetch`` reads the retained ``edge/info`` and ``edge/status`` (and the broker's client count
where it publishes ``$SYS``, and the running bridges' ``edge/bridges/<id>``); ``health`` judges
them; ``request`` sends one ``edge/control`` request and waits for its
``{status, data, error}`` reply.
"""

from __future__ import annotations

import json
import threading
import time
import uuid
from dataclasses import dataclass, field, replace
from typing import Any

import click
import paho.mqtt.client as paho

from edge import accounts, config, mqtt
from edge.daemon import CONTROL_TOPIC, INFO_TOPIC, STATUS_TOPIC
from edge.errors import EdgeError

SYS_CLIENTS = "$SYS/broker/clients/connected"
BRIDGES = "edge/bridges/+"  # running bridges (edge osc), retained, cleared by their wills


class UnreachableError(EdgeError):
    """The broker cannot be reached; the message names host, port and cause."""


@dataclass
class Snapshot:
    """What a client sees of the appliance at one moment."""

    host: str
    port: int
    info: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    clients: int | None = None
    bridges: dict[str, dict[str, Any]] = field(default_factory=dict)  # edge/bridges/<id>
    received_at: float = field(default_factory=time.time)


def _connect(cfg: config.Mqtt, role: str, timeout: float) -> paho.Client:
    client = mqtt.client(cfg, role)
    connected = threading.Event()
    refused: list[str] = []

    def on_connect(_c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        if rc.is_failure:
            refused.append(str(rc))
        connected.set()

    client.on_connect = on_connect
    try:
        client.connect(cfg.host, cfg.port, keepalive=cfg.keepalive)
    except OSError as exc:
        raise UnreachableError(f"cannot reach broker {cfg.host}:{cfg.port}: "
                          f"{exc.strerror or exc}") from None
    client.loop_start()
    if not connected.wait(timeout):
        client.loop_stop()
        raise UnreachableError(f"broker {cfg.host}:{cfg.port} did not answer CONNECT within "
                          f"{timeout:g} s")
    if refused:
        client.loop_stop()
        if cfg.username and accounts.found(cfg):  # the box's own admin login, found, not
            # given: this broker is another one (its own accounts); go on as anyone may
            click.echo(f"broker {cfg.host}:{cfg.port} refused this box's admin login "
                       f"({refused[0]}): going on anonymously", err=True)
            return _connect(replace(cfg, username="", password=""), role, timeout)
        raise UnreachableError(f"broker {cfg.host}:{cfg.port} refused the connection: {refused[0]}")
    return client


def fetch(cfg: config.Mqtt, timeout: float = 2.0) -> Snapshot:
    """Read the retained info and status (waiting at most ``timeout`` s for them)."""
    snap = Snapshot(cfg.host, cfg.port)
    done = threading.Event()

    def on_message(_c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        try:
            if msg.topic == SYS_CLIENTS:
                snap.clients = int(msg.payload)
                return
            data = json.loads(msg.payload) if msg.payload else None
        except ValueError:
            return
        if msg.topic.startswith("edge/bridges/"):
            if isinstance(data, dict) and data.get("online"):
                snap.bridges[msg.topic.rsplit("/", 1)[-1]] = data
            return
        if msg.topic == INFO_TOPIC and isinstance(data, dict):
            snap.info = data
        elif msg.topic == STATUS_TOPIC and isinstance(data, dict):
            snap.status = data
        if snap.info is not None and snap.status is not None:
            done.set()

    client = _connect(cfg, "status", timeout)
    client.on_message = on_message
    # the bridges first: their retained entries then arrive before info and status do
    client.subscribe([(BRIDGES, 0), (INFO_TOPIC, 0), (STATUS_TOPIC, 0), (SYS_CLIENTS, 0)])
    done.wait(timeout)
    time.sleep(0.05)  # let $SYS, if the broker has it, arrive with the retained pair
    client.loop_stop()
    client.disconnect()
    snap.received_at = time.time()
    broker = (snap.status or {}).get("broker")
    if snap.clients is None and isinstance(broker, dict) and isinstance(broker.get("clients"), int):
        snap.clients = broker["clients"]  # $SYS is not readable to anonymous under accounts
    return snap


def health(snap: Snapshot) -> list[str]:
    """Problems that make the appliance unhealthy (empty: healthy)."""
    st = snap.status
    if st is None:
        return ["no correction daemon has reported: edge/status is empty"]
    if not st.get("online"):
        return ["the correction daemon is offline (its last will was published)"]
    problems = []
    age = snap.received_at - float(st.get("time", snap.received_at))
    if age > 10.0:
        problems.append(f"edge/status is {age:.0f} s old: the daemon has stopped reporting")
    for name, s in st.get("sensors", {}).items():
        if s.get("in_hz", 0) > 0 and s.get("out_hz", 0) == 0:
            problems.append(f"sensor {name}: raw frames arrive but nothing is published")
    return problems


def request(cfg: config.Mqtt, body: dict[str, Any], timeout: float = 3.0) -> dict[str, Any]:
    """Send one control request and return its reply (raises EdgeError on timeout)."""
    rid = uuid.uuid4().hex[:12]
    reply_to = f"{CONTROL_TOPIC}/reply/{rid}"
    got: list[dict[str, Any]] = []
    done = threading.Event()
    subscribed = threading.Event()

    def on_message(_c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        try:
            data = json.loads(msg.payload)
        except ValueError:
            return
        if isinstance(data, dict) and data.get("id") == rid:
            got.append(data)
            done.set()

    client = _connect(cfg, "tune", timeout)
    client.on_message = on_message
    client.on_subscribe = lambda *_: subscribed.set()
    client.subscribe(reply_to, 0)
    subscribed.wait(timeout)
    client.publish(CONTROL_TOPIC, json.dumps({**body, "id": rid, "reply_to": reply_to}), qos=1)
    ok = done.wait(timeout)
    client.loop_stop()
    client.disconnect()
    if not ok:
        raise EdgeError(f"no reply on {reply_to} within {timeout:g} s: is the correction daemon "
                        f"running, and may this user publish {CONTROL_TOPIC}?")
    return got[0]
