"""``edge watch``: the thinnest client. Per sensor: rate, bodies, joint states, age."""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import click
import paho.mqtt.client as paho

from edge import ask, config
from edge.core import frame
from edge.errors import FrameError


@dataclass
class Stream:
    """What one topic has carried lately."""

    arrivals: deque[float] = field(default_factory=lambda: deque(maxlen=600))
    bodies: int = 0
    states: Counter[str] = field(default_factory=Counter)
    frames: int = 0
    bad: int = 0
    last: float = 0.0

    def rate(self, now: float, window: float = 1.0) -> float:
        recent = [a for a in self.arrivals if now - a <= window]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)


def summary(streams: dict[str, Stream], now: float) -> list[str]:
    """One line per stream."""
    lines = []
    for topic, s in sorted(streams.items()):
        st = " ".join(f"{k}{s.states.get(k, 0)}" for k in "TIFE")
        lines.append(f"{topic:<32} {s.rate(now):6.1f} Hz  bodies {s.bodies}  joints {st}  "
                     f"frames {s.frames}  bad {s.bad}  age {1000 * (now - s.last):5.0f} ms")
    return lines or ["(no frames yet)"]


def watch(cfg: config.Config, topic: str, once: bool = False, duration: float | None = None
          ) -> int:
    """Subscribe and print until Ctrl-C or ``duration``. Exit code 2 when the broker is
    unreachable, 1 when ``--once`` saw no frames, else 0."""
    streams: dict[str, Stream] = {}
    lock = threading.Lock()

    def on_message(_c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
        now = time.monotonic()
        with lock:
            s = streams.setdefault(msg.topic, Stream())
            try:
                fr = frame.parse(msg.payload, max_bodies=64)
            except FrameError:
                s.bad += 1
                return
            s.frames += 1
            s.arrivals.append(now)
            s.last = now
            s.bodies = sum(not b.lost for b in fr.bodies)
            s.states = Counter(frame.LETTERS[c] for b in fr.bodies if b.state is not None
                               for c in b.state.tolist())

    try:  # (a refused login is said, not a silent empty screen; the box's own admin login
        client = ask._connect(cfg.mqtt, "watch", 5.0)  # refused elsewhere goes on anonymously)
    except ask.UnreachableError as exc:
        click.echo(f"edge watch: {exc}", err=True)
        return 2
    client.on_message = on_message
    client.on_connect = lambda c, *_: c.subscribe(topic, 0)  # (again after a reconnect)
    client.subscribe(topic, 0)
    start = time.monotonic()
    shown = 0
    try:
        while duration is None or time.monotonic() - start < duration:
            time.sleep(0.5)
            if once:
                continue
            with lock:
                lines = summary(streams, time.monotonic())
            if shown and sys.stdout.isatty():
                click.echo(f"\x1b[{shown}F", nl=False)
            click.echo("\n".join(line + ("\x1b[K" if sys.stdout.isatty() else "")
                                 for line in lines))
            shown = len(lines)
    except KeyboardInterrupt:
        pass
    finally:
        client.loop_stop()
        client.disconnect()
    with lock:
        if once:
            click.echo("\n".join(summary(streams, time.monotonic())))
        return 0 if any(s.frames for s in streams.values()) or not once else 1
