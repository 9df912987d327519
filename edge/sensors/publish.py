"""The MQTT side every sensor publisher shares: newest frame only, thinning, reconnects, stats.

A camera loop calls ``Publisher.offer`` with each frame as soon as it has it; a sender thread
takes the newest offered frame and publishes it (QoS 1) on ``skeleton/raw/<sensor>``, and takes
the next only once the broker acknowledged that one (or after ``ack_timeout``). So after a stall
(a slow network, a paused broker) the frames that piled up are not sent late in a burst: the
slot holds one frame and every offer replaces it; at most one frame is in flight. While the
broker is away paho reconnects by itself (a capped, growing delay); frames offered meanwhile are
dropped and counted. A broker that refuses the
account (bad user or password) ends the run with an error instead of retrying forever.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import paho.mqtt.client as paho

from edge import config, mqtt
from edge.core import frame
from edge.errors import EdgeError

log = logging.getLogger("edge.sensor")

REFUSALS = ("Bad user name or password", "Not authorized")


@dataclass
class Stats:
    """Counts and capture → publish delays (s) of one run."""

    offered: int = 0
    sent: int = 0
    thinned: int = 0
    replaced: int = 0  # offered while the previous one was still waiting: dropped, newer sent
    offline: int = 0  # offered while not connected
    connects: int = 0
    unacked: int = 0  # frames the broker did not acknowledge within ack_timeout
    delays: list[float] = field(default_factory=list)
    first_sent: float | None = None
    last_sent: float | None = None

    def rate(self) -> float:
        """Frames per second sent, between the first and the last publish."""
        if self.first_sent is None or self.last_sent is None or self.sent < 2:
            return 0.0
        return (self.sent - 1) / max(self.last_sent - self.first_sent, 1e-9)

    def delay_ms(self, q: float) -> float:
        """A quantile of the capture → publish delay, ms (NaN before any publish)."""
        if not self.delays:
            return float("nan")
        return float(np.quantile(np.array(self.delays[-10_000:]), q) * 1000.0)

    def summary(self) -> str:
        return (f"sent {self.sent} frames at {self.rate():.1f} fps; capture → publish "
                f"p50 {self.delay_ms(0.5):.1f} ms, p95 {self.delay_ms(0.95):.1f} ms; dropped: "
                f"thinned {self.thinned}, replaced {self.replaced}, offline {self.offline}; "
                f"connects {self.connects}")


class Thinner:
    """Passes frames at ``rate`` Hz at most, on the frames' own clock (None: every frame).

    An absolute schedule: frame at ``t`` passes when ``t ≥ due − tol`` (tol a fifth of the
    period absorbs capture jitter), then ``due += 1/rate``; after a gap the schedule restarts.
    """

    def __init__(self, rate: float | None) -> None:
        self.period = 1.0 / rate if rate else 0.0
        self.due: float | None = None

    def accept(self, t: float) -> bool:
        if not self.period:
            return True
        if self.due is not None and t < self.due - 0.2 * self.period:
            return False
        self.due = (t if self.due is None or t > self.due + self.period else self.due) \
            + self.period
        return True


@dataclass
class _Pending:
    t: float
    bodies: tuple[frame.Body, ...]
    extra: dict[str, str]
    captured: float  # time.monotonic() at capture


class Publisher:
    """Publishes the newest offered frame on ``topic``; ``with Publisher(...) as p:``."""

    def __init__(self, cfg: config.Mqtt, topic: str, rate: float | None = None,
                 clock: Callable[[], float] = time.monotonic, ack_timeout: float = 5.0,
                 report_every: float = 30.0) -> None:
        self.cfg, self.topic, self.clock = cfg, topic, clock
        self.ack_timeout, self.report_every = ack_timeout, report_every
        self._closed = threading.Event()
        self.stats = Stats()
        self.thinner = Thinner(rate)
        self.connected = threading.Event()
        self.failed: EdgeError | None = None
        self._cond = threading.Condition()
        self._slot: _Pending | None = None
        self._inflight = False  # a frame sent and not yet acknowledged
        self._closing = False
        self._seq = 0
        self.client = mqtt.client(cfg, "sensor")
        self.client.reconnect_delay_set(min_delay=1, max_delay=4)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self._sender = threading.Thread(target=self._send_loop, name="sensor-send", daemon=True)

    # ---- lifetime -------------------------------------------------------------------------

    def __enter__(self) -> Publisher:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Connect in the background (retrying until the broker answers) and start sending."""
        self.client.connect_async(self.cfg.host, self.cfg.port, keepalive=self.cfg.keepalive)
        self.client.loop_start()
        self._sender.start()
        if self.report_every > 0:
            threading.Thread(target=self._report, name="sensor-report", daemon=True).start()

    def _report(self) -> None:
        """Log the stats every ``report_every`` s while frames go out."""
        last = -1
        while not self._closed.wait(self.report_every):
            if self.stats.sent != last:
                log.info("%s", self.stats.summary())
                last = self.stats.sent

    def wait_connected(self, timeout: float) -> bool:
        """True once connected; raises the refusal when the broker refused the account."""
        end = time.monotonic() + timeout
        while not self.connected.wait(0.05):
            if self.failed:
                raise self.failed
            if time.monotonic() > end:
                return False
        return True

    def close(self, drain: float = 1.0) -> None:
        """Send what is pending (at most ``drain`` s), then disconnect."""
        end = time.monotonic() + drain
        with self._cond:
            while ((self._slot is not None or self._inflight) and self.connected.is_set()
                   and time.monotonic() < end):
                self._cond.wait(0.05)
            self._closing = True
            self._cond.notify_all()
        self._closed.set()
        if self._sender.is_alive():
            self._sender.join(2.0)
        self.client.disconnect()
        self.client.loop_stop()

    # ---- the camera side ------------------------------------------------------------------

    def offer(self, t: float, bodies: tuple[frame.Body, ...], extra: dict[str, str] | None = None,
              captured: float | None = None) -> bool:
        """Hand over one frame (``t`` on the sensor clock, ``captured`` on ``time.monotonic``);
        False when it was thinned out or there is no connection. Never blocks."""
        if self.failed:
            raise self.failed
        self.stats.offered += 1
        if not self.thinner.accept(t):
            self.stats.thinned += 1
            return False
        if not self.connected.is_set():
            self.stats.offline += 1
            return False
        pending = _Pending(t, bodies, dict(extra or {}), self.clock() if captured is None
                           else captured)
        with self._cond:
            if self._slot is not None:
                self.stats.replaced += 1
            self._slot = pending
            self._cond.notify_all()
        return True

    # ---- the network side -----------------------------------------------------------------

    def _on_connect(self, _c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        if rc.is_failure:
            reason = str(rc)
            log.error("broker %s:%s refused the connection: %s", self.cfg.host, self.cfg.port,
                      reason)
            if any(r.lower() in reason.lower() for r in REFUSALS):
                self.failed = EdgeError(f"broker {self.cfg.host}:{self.cfg.port} refused user "
                                        f"{self.cfg.username or '(anonymous)'}: {reason}")
                self.client.disconnect()
            return
        self.stats.connects += 1
        log.info("connected to %s:%s, publishing on %s", self.cfg.host, self.cfg.port,
                 self.topic)
        self.connected.set()

    def _on_disconnect(self, _c: paho.Client, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        if self.connected.is_set() and not self._closing:
            log.warning("lost the broker (%s); reconnecting", rc)
        self.connected.clear()
        with self._cond:
            self._slot = None  # a frame held over a disconnect is stale by the reconnect
            self._cond.notify_all()

    def _send_loop(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._closing:
                    self._cond.wait()
                if self._slot is None:
                    return
                item, self._slot = self._slot, None
                self._inflight = True
                self._cond.notify_all()
            self._seq += 1
            payload = frame.serialize(frame.Frame(self._seq, item.t, item.bodies, item.extra))
            info = self.client.publish(self.topic, payload, qos=1)
            now = self.clock()
            if info.rc != paho.MQTT_ERR_SUCCESS:
                self._settled()
                continue  # not connected: the frame is gone, the next one goes after reconnect
            st = self.stats
            st.sent += 1
            st.delays.append(now - item.captured)
            if len(st.delays) > 20_000:
                del st.delays[:10_000]
            st.first_sent = now if st.first_sent is None else st.first_sent
            st.last_sent = now
            # The next (newest) frame goes once the broker has acknowledged this one: at most
            # one frame is ever in flight, so a stall cannot queue a burst of old ones (the
            # socket's buffer would hold many at QoS 0).
            end = time.monotonic() + self.ack_timeout
            while self.connected.is_set() and not self._closing and time.monotonic() < end:
                info.wait_for_publish(0.05)
                if info.is_published():
                    break
            else:
                if self.connected.is_set() and not self._closing and not info.is_published():
                    st.unacked += 1
                    log.warning("no PUBACK within %g s: the broker or the network stalls",
                                self.ack_timeout)
            self._settled()

    def _settled(self) -> None:
        with self._cond:
            self._inflight = False
            self._cond.notify_all()
