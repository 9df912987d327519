#!/usr/bin/env python3
"""Subscribe to edge's rig stream (RIG/1) and print each body's bone rotations.

    python examples/python/rig.py --host edge.local --port 1883 [--sensor demo] [--check]

Needs paho-mqtt 2.x and the edge package (``edge.core.rigframe.parse``, ``edge.core.rig.fk``).
Every ``--interval`` it prints, for the newest frame of each body, the hips' position and each
bone's rotation relative to its parent as an angle and an axis (docs/rig.md: right-handed
Kinect camera space, rest pose a T-pose facing the sensor)::

    skeleton/rig/demo seq 1234 body 0  hips (0.011, -0.368, 2.695) m
      Hips            12.3° about ( 0.03,  0.99, -0.11)  T
      LeftUpperArm    71.0° about ( 0.12, -0.05,  0.99)  T
      ...

``--check`` also subscribes to the corrected stream and prints how far forward kinematics from
the rig (rotations + the frame's lengths) lands from the corrected joints, frame by frame.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Any

import numpy as np
import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

from edge.core import frame, rig, rigframe
from edge.errors import FrameError


class Listener:
    def __init__(self, sensor: str, check: bool) -> None:
        self.rig_topic = f"skeleton/rig/{sensor}"
        self.corrected_topic = f"skeleton/corrected/{sensor}"
        self.check = check
        self.lock = threading.Lock()
        self.latest: dict[str, rig.RigFrame] = {}
        self.corrected: dict[tuple[str, int], frame.Frame] = {}
        self.rigs: dict[tuple[str, int], rig.RigFrame] = {}
        self.worst = 0.0
        self.compared = 0
        self.bad = 0

    def on_connect(self, client: mqtt.Client, _u: Any, _f: Any, reason: Any, _p: Any) -> None:
        if reason.is_failure:
            print(f"connect refused: {reason}", file=sys.stderr)
            return
        client.subscribe(self.rig_topic)
        if self.check:
            client.subscribe(self.corrected_topic)

    def on_message(self, _c: mqtt.Client, _u: Any, msg: mqtt.MQTTMessage) -> None:
        name = msg.topic.rsplit("/", 1)[-1]
        try:
            if msg.topic.startswith("skeleton/rig/"):
                rf = rigframe.parse(bytes(msg.payload))
                with self.lock:
                    self.latest[msg.topic] = rf
                    if self.check:
                        self.rigs[(name, rf.seq)] = rf
                        self._compare(name, rf.seq)
            else:
                fr = frame.parse(bytes(msg.payload))
                with self.lock:
                    self.corrected[(name, fr.seq)] = fr
                    self._compare(name, fr.seq)
        except FrameError:
            self.bad += 1

    def _compare(self, name: str, seq: int) -> None:
        """FK of the rig frame against the corrected frame with the same seq (under the lock)."""
        fr, rf = self.corrected.get((name, seq)), self.rigs.get((name, seq))
        if fr is None or rf is None:
            return
        tab = rig.table()
        for b, rb in zip(fr.bodies, rf.bodies, strict=False):
            if b.xyz is None or rb.rot is None or rb.length is None or rb.offset is None:
                continue
            xyz = rig.fk(tab, rb.rot[None], rb.length[None], rb.offset[None])[0]
            err = float(np.linalg.norm(xyz[tab.joints] - b.xyz[tab.joints], axis=1).max())
            self.worst = max(self.worst, err)
            self.compared += 1
        del self.corrected[(name, seq)], self.rigs[(name, seq)]
        for store in (self.corrected, self.rigs):  # forget unpaired frames older than 2 s
            for key in [k for k in store if k[0] == name and k[1] < seq - 120]:
                del store[key]

    def report(self) -> list[str]:
        lines = []
        with self.lock:
            for topic, rf in sorted(self.latest.items()):
                for b in rf.bodies:
                    if b.rot is None or b.offset is None or b.state is None:
                        lines.append(f"{topic} seq {rf.seq} body {b.id} lost")
                        continue
                    x, y, z = b.offset[0]
                    lines.append(f"{topic} seq {rf.seq} body {b.id}  hips ({x:.3f}, {y:.3f}, "
                                 f"{z:.3f}) m")
                    for name, q, s in zip(rig.NAMES, b.rot, b.state.tolist(), strict=True):
                        angle = 2.0 * np.degrees(np.arccos(np.clip(abs(q[0]), 0.0, 1.0)))
                        axis = q[1:] * np.sign(q[0] or 1.0)
                        n = np.linalg.norm(axis)
                        axis = axis / n if n > 1e-9 else np.array([0.0, 1.0, 0.0])
                        lines.append(f"  {name:15s} {angle:6.1f}° about ({axis[0]:5.2f}, "
                                     f"{axis[1]:5.2f}, {axis[2]:5.2f})  {frame.LETTERS[s]}")
            if self.check:
                lines.append(f"FK check: {self.compared} bodies compared, worst "
                             f"{self.worst * 1000:.2f} mm")
            if self.bad:
                lines.append(f"({self.bad} bad messages)")
        return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="edge.local", help="broker host (default edge.local)")
    ap.add_argument("--port", type=int, default=1883, help="broker TCP port (default 1883)")
    ap.add_argument("--sensor", default="+", help="the sensor (default: every sensor)")
    ap.add_argument("--check", action="store_true",
                    help="compare FK from the rig with the corrected stream")
    ap.add_argument("--interval", type=float, default=1.0, help="seconds between reports")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    args = ap.parse_args(argv)

    lis = Listener(args.sensor, args.check)
    client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id="", clean_session=True)
    client.on_connect = lis.on_connect
    client.on_message = lis.on_message
    try:
        client.connect(args.host, args.port, keepalive=30)
    except OSError as exc:
        print(f"cannot reach {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    client.loop_start()
    try:
        start = time.monotonic()
        while args.seconds is None or time.monotonic() - start < args.seconds:
            time.sleep(args.interval)
            for line in lis.report() or ["(no rig frames yet)"]:
                print(line, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        client.loop_stop()
        client.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main())
