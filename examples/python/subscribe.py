#!/usr/bin/env python3
"""Subscribe to edge's corrected skeletons; print each sensor's rate, bodies and joint states.

    python examples/python/subscribe.py --host edge.local --port 1883

Needs paho-mqtt 2.x and the edge package (for ``edge.core.frame.parse``): ``pip install paho-mqtt``
plus this repository (``pip install -e .``) or the edge wheel. The corrected topic comes from the
appliance's retained ``edge/info``; without one (within 3 s) it falls back to
``skeleton/corrected/+``. One line per sensor per ``--interval``::

    kinect   60.0 Hz  2 bodies  seq 1234  T 44  I 2  F 2  E 2

Each message is one SKEL/1 frame: a header, then per body ``body <id>`` and one line per joint
``<name> <x> <y> <z> <state>`` (metres, Kinect camera space), or ``body <id> lost``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

from edge.core import frame
from edge.errors import FrameError

INFO_TOPIC = "edge/info"
FALLBACK_TOPIC = "skeleton/corrected/+"


@dataclass
class Sensor:
    """What one corrected stream showed since the last print."""

    count: int = 0
    bad: int = 0
    last: frame.Frame | None = None
    first_at: float = field(default_factory=time.monotonic)


class Subscriber:
    def __init__(self, topic: str | None) -> None:
        self.topic = topic  # None: learn it from edge/info
        self.lock = threading.Lock()
        self.sensors: dict[str, Sensor] = {}
        self.connected = threading.Event()

    def on_connect(self, client: mqtt.Client, _userdata: Any, _flags: Any, reason: Any,
                   _props: Any) -> None:
        if reason.is_failure:
            print(f"connect refused: {reason}", file=sys.stderr)
            return
        client.subscribe(INFO_TOPIC)
        if self.topic:
            client.subscribe(self.topic)
        self.connected.set()

    def on_message(self, client: mqtt.Client, _userdata: Any, msg: mqtt.MQTTMessage) -> None:
        if msg.topic == INFO_TOPIC:
            try:
                corrected = json.loads(msg.payload)["topics"]["corrected"]
            except (ValueError, KeyError, TypeError):
                return
            if self.topic is None:
                self.topic = corrected
                client.subscribe(corrected)
            return
        if self.topic is None or not mqtt.topic_matches_sub(self.topic, msg.topic):
            return
        name = msg.topic.rsplit("/", 1)[-1]
        with self.lock:
            s = self.sensors.setdefault(name, Sensor())
            try:
                s.last = frame.parse(bytes(msg.payload))
                s.count += 1
            except FrameError:
                s.bad += 1

    def report(self) -> list[str]:
        """One line per sensor; resets the counters."""
        now = time.monotonic()
        lines = []
        with self.lock:
            for name, s in sorted(self.sensors.items()):
                rate = s.count / max(now - s.first_at, 1e-9)
                bodies = [b for b in s.last.bodies if not b.lost] if s.last else []
                states = dict.fromkeys(frame.LETTERS, 0)
                for b in bodies:
                    assert b.state is not None
                    for code in b.state.tolist():
                        states[frame.LETTERS[code]] += 1
                seq = s.last.seq if s.last else "-"
                line = (f"{name:8s} {rate:5.1f} Hz  {len(bodies)} bodies  seq {seq}  "
                        + "  ".join(f"{c} {states[c]}" for c in "TIFE"))
                if s.bad:
                    line += f"  bad {s.bad}"
                lines.append(line)
                self.sensors[name] = Sensor(last=s.last, first_at=now)
        return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="edge.local", help="broker host (default edge.local)")
    ap.add_argument("--port", type=int, default=1883, help="broker TCP port (default 1883)")
    ap.add_argument("--topic", default=None,
                    help="topic filter (default: the corrected topic from edge/info)")
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between reports")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    args = ap.parse_args(argv)

    sub = Subscriber(args.topic)
    client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id="", clean_session=True)
    client.on_connect = sub.on_connect
    client.on_message = sub.on_message
    try:
        client.connect(args.host, args.port, keepalive=30)
    except OSError as exc:
        print(f"cannot reach {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    client.loop_start()
    try:
        if not sub.connected.wait(10):
            print(f"no CONNACK from {args.host}:{args.port}", file=sys.stderr)
            return 2
        deadline = time.monotonic() + 3.0  # the retained edge/info arrives right after SUBACK
        while sub.topic is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if sub.topic is None:
            print(f"no {INFO_TOPIC}; subscribing to {FALLBACK_TOPIC}", file=sys.stderr)
            sub.topic = FALLBACK_TOPIC
            client.subscribe(FALLBACK_TOPIC)
        print(f"subscribed to {sub.topic} on {args.host}:{args.port}", flush=True)
        start = time.monotonic()
        while args.seconds is None or time.monotonic() - start < args.seconds:
            time.sleep(args.interval)
            for line in sub.report() or ["(no frames yet)"]:
                print(line, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        client.loop_stop()
        client.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main())
