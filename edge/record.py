"""``edge record`` and ``edge replay``: live MQTT traffic to a recording and back.

Recording writes one flushed JSON line per message (``t`` = seconds since the recording began,
on the recorder's monotonic clock), so Ctrl-C or a power cut leaves whole lines only. Replay
publishes each record at ``t / speed`` after its start; with ``loop`` the frames' ``seq`` and
``t`` are shifted on every pass so the stream stays in order for the daemon.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import paho.mqtt.client as paho

from edge import config
from edge.ask import _connect
from edge.core import recording
from edge.core.recording import Record
from edge.errors import RecordingError

_HEADER = re.compile(r"^(SKEL/1) seq=(-?\d+) t=(\S+)")


def record(cfg: config.Mqtt, path: str, topics: Sequence[str], duration: float | None,
           stop: threading.Event, on_count: Callable[[int], None] | None = None) -> int:
    """Append every message on ``topics`` to ``path`` until ``stop`` or ``duration``."""
    start = time.monotonic()
    lock = threading.Lock()
    failed: list[RecordingError] = []
    with recording.appender(path) as writer:

        def on_message(_c: paho.Client, _u: Any, msg: paho.MQTTMessage) -> None:
            try:
                text = msg.payload.decode("ascii")
            except UnicodeDecodeError:
                return  # not SKEL/1 text: nothing a recording can hold
            with lock:
                if failed:
                    return
                try:
                    writer.write(Record(time.monotonic() - start, msg.topic, text))
                except RecordingError as exc:  # a full disk: stop, and say so
                    failed.append(exc)
                    stop.set()

        client = _connect(cfg, "record", 5.0)
        client.on_message = on_message
        client.subscribe([(t, 0) for t in topics])
        try:
            while not stop.wait(0.25):
                if on_count:
                    on_count(writer.count)
                if duration is not None and time.monotonic() - start >= duration:
                    break
        finally:
            client.loop_stop()
            client.disconnect()
        if failed:
            raise failed[0]
        with lock:
            return writer.count


def shift(payload: str, dseq: int, dt: float) -> str:
    """The payload with its header's ``seq`` and ``t`` moved on by ``dseq`` and ``dt``."""
    m = _HEADER.match(payload)
    if not m or (dseq == 0 and dt == 0.0):
        return payload
    return (f"{m.group(1)} seq={int(m.group(2)) + dseq} t={float(m.group(3)) + dt:.6f}"
            + payload[m.end():])


def replay(cfg: config.Mqtt, records: Sequence[Record], speed: float, loop: bool,
           stop: threading.Event, on_sent: Callable[[int], None] | None = None) -> int:
    """Publish ``records`` on their topics at their recorded pace; returns messages sent."""
    if not records:
        return 0
    client = _connect(cfg, "replay", 5.0)
    t0 = records[0].t
    span = records[-1].t - t0 + 1.0 / 30.0
    sent, passes = 0, 0
    start = time.monotonic()
    try:
        while not stop.is_set():
            offset = passes * span
            for rec in records:
                due = start + (rec.t - t0 + offset) / speed
                if stop.wait(max(0.0, due - time.monotonic())):
                    break
                payload = shift(rec.payload, passes * 1_000_000, offset) if passes else rec.payload
                client.publish(rec.topic, payload, qos=0)
                sent += 1
                if on_sent:
                    on_sent(sent)
            passes += 1
            if not loop:
                break
    finally:
        time.sleep(0.1)  # let the last publishes leave
        client.loop_stop()
        client.disconnect()
    return sent


