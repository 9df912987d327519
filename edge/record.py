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
from collections.abc import Callable, Iterable, Sequence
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


def replay(cfg: config.Mqtt, records: Callable[[], Iterable[Record]], speed: float, loop: bool,
           stop: threading.Event, on_sent: Callable[[int], None] | None = None) -> int:
    """Publish the records ``records()`` yields on their topics at their recorded pace;
    returns messages sent. ``records`` is called again for every pass of a loop, so a
    recording is read as it is published, never held whole (an hour of six people is over a
    gigabyte as records)."""
    client: paho.Client | None = None
    t0 = start = offset = 0.0
    sent = passes = 0
    try:
        while not stop.is_set():
            last = None
            for rec in records():
                if client is None:  # (nothing to send: no connection)
                    client = _connect(cfg, "replay", 5.0)
                    t0, start = rec.t, time.monotonic()
                due = start + (rec.t - t0 + offset) / speed
                if stop.wait(max(0.0, due - time.monotonic())):
                    break
                payload = shift(rec.payload, passes * 1_000_000, offset) if passes else rec.payload
                client.publish(rec.topic, payload, qos=0)
                sent += 1
                last = rec.t
                if on_sent:
                    on_sent(sent)
            if last is None or not loop:
                break
            passes += 1
            offset = passes * (last - t0 + 1.0 / 30.0)  # every pass spans the same
    finally:
        if client is not None:
            time.sleep(0.1)  # let the last publishes leave
            client.loop_stop()
            client.disconnect()
    return sent


