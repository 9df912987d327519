"""``edge run`` in one process: the broker and the correction daemon in one interpreter.

- On the embedded amqtt broker the daemon runs *inside the broker's event loop*
  (``LocalDaemon``): raw frames reach it from the broker's delivery path (its ``tap``), its
  frames go straight into the broker's delivery queue, and its 60 Hz ticks are timers of that
  loop: no MQTT connection, no second thread. The daemon's logic is ``edge.daemon.Daemon``'s.
- On Mosquitto the daemon runs on a thread of its own (``DaemonThread``), a paho client of the
  Mosquitto child over loopback, restarted after a capped, jittered delay if it ever fails.

One interpreter instead of three (a supervisor, the broker, the daemon) holds Python, the
config and logging once: measured by ``scripts/bench-live`` (docs/performance.md). The broker
failing ends the process with its exit code (the caller restarts it, as systemd does the two
separate services on the appliance image). SIGINT/SIGTERM stop the daemon first, so it can
still publish its offline status, then the broker.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from edge import accounts, broker, config, daemon, service, users
from edge.broker.common import Running
from edge.core.clock import Clock
from edge.retry import Backoff

log = logging.getLogger("edge.run")

STOP_WAIT = 5.0  # s for the daemon thread to finish after a stop


@dataclass
class DaemonThread:
    """The correction daemon on its own thread, restarted when it fails."""

    cfg: config.Config
    path: Path | None
    stop: threading.Event = field(default_factory=threading.Event)
    current: daemon.Daemon | None = None
    thread: threading.Thread | None = None
    backoff: Backoff = field(default_factory=lambda: Backoff(0.5, 5.0))
    wants: Callable[[str], bool] | None = None  # the broker's subscriptions (Mosquitto's log)

    def start(self) -> None:
        self.thread = threading.Thread(target=self._serve, name="edge-correct", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stop.is_set():
            self.current = daemon.Daemon(self.cfg, self.path)
            self.current.wants = self.wants
            if self.stop.is_set():
                return
            try:
                self.current.run()
            except Exception:  # a daemon bug must not take the broker down with it
                log.exception("the correction daemon failed; restarting it")
                with contextlib.suppress(Exception):  # its connection goes with it
                    self.current.client.disconnect()
                self.stop.wait(self.backoff.next())
            else:
                return

    def shutdown(self) -> None:
        self.stop.set()
        if self.current is not None:
            self.current.stop()
        if self.thread is not None:
            self.thread.join(STOP_WAIT)
            if self.thread.is_alive():
                log.error("the correction daemon did not stop within %.0f s", STOP_WAIT)


@dataclass
class _Message:
    """What ``Daemon._on_message`` reads of a paho message."""

    topic: str
    payload: bytes | bytearray


class _Published:
    def is_published(self) -> bool:
        return True


class LocalClient:
    """The part of a paho client ``Daemon`` uses, inside the amqtt broker: ``publish`` queues
    the message for the broker's subscribers at once (retained ones are stored too)."""

    def __init__(self, embedded: Any) -> None:
        self.embedded = embedded

    def publish(self, topic: str, payload: bytes | str, qos: int = 0, retain: bool = False
                ) -> _Published:
        data = payload.encode() if isinstance(payload, str) else bytes(payload)
        if retain:
            task = asyncio.get_running_loop().create_task(
                self.embedded.retain_message(None, topic, data, qos))
            task.add_done_callback(_done)
        # QoS 0 frames go out at QoS 0 to every subscriber; the rest at each subscription's
        self.embedded.deliver(topic, data, 0 if qos == 0 else None)
        return _Published()


def _done(task: asyncio.Task[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("storing a retained message failed: %r", task.exception())


class LocalDaemon:
    """``Daemon`` driven by the broker's loop: ``tap`` hands it the messages it subscribes to,
    a timer runs its ticks on the same output clock as ``Daemon.run`` (``edge.core.clock``:
    missed ticks skipped, never a burst, the phase following a steady sensor's), and its
    status goes out every ``daemon.status_interval``."""

    def __init__(self, cfg: config.Config, path: Path | None, running: Running) -> None:
        self.d = daemon.Daemon(cfg, path)
        self.d.client = LocalClient(running.embedded)  # type: ignore[assignment]
        self.d.wants = running.embedded.wanted  # the broker's own subscription table
        dc = cfg.daemon
        self.raw = f"{dc.raw_prefix}/+"
        self.own = (daemon.CONTROL_TOPIC, daemon.BROKER_TOPIC)
        self.loop = asyncio.get_running_loop()
        self.timer: asyncio.TimerHandle | None = None
        self.status_due = self.rates_at = time.monotonic()
        running.embedded.tap = self.tap
        self.d.connected = self.d.subscribed = True
        self.d._publish_info()
        self.d._publish_status()
        self._schedule(time.monotonic())
        log.info("the correction daemon runs in the broker's process")

    def tap(self, topic: str, data: bytes | bytearray) -> None:
        if topic in self.own or users.matches(self.raw, topic):
            try:
                self.d._on_message(None, None, _Message(topic, data))  # type: ignore[arg-type]
            except Exception:  # a daemon bug must not take the broker's delivery down
                log.exception("the correction daemon failed on a message on %s", topic)

    def _schedule(self, now: float) -> None:
        d = self.d
        if d.clock is None:
            d.clock = Clock(d.cfg.pipeline.rate, now, d.cfg.daemon.lock_phase)
        self.timer = self.loop.call_later(max(0.0, d.clock.due - now), self._tick)

    def _tick(self) -> None:
        d = self.d
        now = time.monotonic()
        if d.clock is not None and now >= d.clock.due:
            try:
                d.tick(now)
            except Exception:
                log.exception("the correction daemon failed on a tick")
            d.clock.ticked(now)  # the next tick: missed ones skipped, never a burst
        if now >= self.status_due:
            d._update_rates(max(now - self.rates_at, 1e-3))
            self.rates_at = now
            self.status_due = now + d.cfg.daemon.status_interval
            d._publish_status()
        self._schedule(time.monotonic())

    async def _stop(self) -> None:
        if self.timer is not None:
            self.timer.cancel()
        self.d.client.publish(daemon.STATUS_TOPIC, daemon.OFFLINE, qos=1, retain=True)
        self.d.connected = False
        await asyncio.sleep(0)

    def shutdown(self) -> None:
        """From another thread (``broker.serve``'s ``on_stop``): stop ticking, say offline."""
        asyncio.run_coroutine_threadsafe(self._stop(), self.loop).result(STOP_WAIT)
        log.info("stopped")


def run(cfg: config.Config, config_path: Path | None) -> int:
    """Serve the broker and the daemon until SIGTERM/SIGINT; the broker's exit code.

    ``cfg`` is the appliance's config; the daemon connects to the broker's own port on
    loopback with edge's daemon account (``accounts.ensure`` has made it)."""
    b = cfg.broker
    local = "127.0.0.1" if b.host in ("0.0.0.0", "::", "") else b.host
    dcfg = accounts.daemon_config(config.with_overrides(cfg, {"mqtt.host": local,
                                                             "mqtt.port": b.port}))
    worker = DaemonThread(dcfg, config_path)
    inside: list[LocalDaemon] = []

    def attach(b: Running) -> None:
        if b.embedded is not None:
            inside.append(LocalDaemon(dcfg, config_path, b))
        else:
            if b.interest is not None:  # Mosquitto's subscriptions, from its log
                worker.wants = b.interest.wants
            worker.start()

    def stop() -> None:
        for d in inside:
            d.shutdown()
        worker.shutdown()

    try:
        return broker.serve(cfg, on_ready=service.ready, on_stop=stop, on_running=attach)
    finally:
        worker.shutdown()  # the broker failed to start, or ended by itself
