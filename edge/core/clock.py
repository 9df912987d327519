"""The output clock: steady ticks whose phase follows the frames' arrivals.

Ticks fall at ``origin + shift + k/rate`` on the receiver's monotonic clock; a tick that was
missed is skipped, never made up in a burst. A frame waits for the next tick before anyone sees
it: one that arrives just after a tick waits a whole period (16.7 ms at 60 Hz), one that arrives
just before waits almost nothing. A Kinect streams at a steady 30 Hz, so every frame waits the
same, and on a clock that keeps the phase it started with, the moment the daemon started
decided whether subscribers saw every frame 1 ms or 17 ms after it came.

``arrived(t, source)`` follows the phase of one sensor's arrivals, (t·rate) mod 1 as a point on
the unit circle, exponentially weighted (``ALPHA``). Where they keep a phase — the weighted mean's
length R is at least ``LOCK_R``: a sensor at the output rate or at a whole fraction of it (60,
30, 20, 15 Hz into 60), over a network that jitters by less than a few ms — every tick moves by
at most ``SLEW`` of a period towards ``MARGIN`` plus ``WIDTH`` times the arrivals' circular
spread after their mean phase, so each frame goes out with the tick just after it. Where they
keep none (25 Hz into 60, or arrivals that jitter by a period), nothing moves: the ticks stay
steady at the output rate whatever the input does, and a tick is never more than ``SLEW`` of a
period early or late.

The clock follows the first sensor it hears, and another only once that one has been silent
for ``QUIET`` s (several sensors rarely share a phase; the others' frames wait as before).
"""

from __future__ import annotations

import math

LOCK_R = 0.8  # the arrivals' mean resultant length from which the ticks follow their phase
ALPHA = 0.05  # weight of each arrival in the phase's running mean (about 20 frames)
MIN_ARRIVALS = 10  # arrivals of the followed sensor before its phase counts
SLEW = 0.01  # the most one tick moves, in periods (1 %: 0.17 ms at 60 Hz)
MARGIN = 0.0005  # s: a tick comes at least this long after the arrivals' mean phase
WIDTH = 3.0  # and this many of their circular standard deviations after it
QUIET = 1.0  # s: the followed sensor silent this long, the clock follows the next one heard


class Clock:
    """The ticks of one output rate (``due``, ``ticked``) and the phase they follow."""

    def __init__(self, rate: float, start: float, follow: bool = True) -> None:
        self.period = 1.0 / rate
        self.origin = start  # the phases' zero; the first tick is one period after it
        self.shift = 0.0  # s: how far the ticks have been moved from origin + k·period
        self.k = 1
        self.follow = follow
        self.source: str | None = None  # the sensor whose arrivals the clock follows
        self.last = -math.inf  # its newest arrival
        self.n = 0
        self.c = self.s = self.w = 0.0  # Σ-weighted cos, sin of the phases, and the weights
        # the arrivals' circular standard deviation (s) up to which the ticks follow them
        self.sd_max = math.sqrt(-2.0 * math.log(LOCK_R)) / (2.0 * math.pi) * self.period

    @property
    def due(self) -> float:
        """When the next tick is due."""
        return self.origin + self.shift + self.k * self.period

    def ticked(self, now: float) -> None:
        """The tick that was due has run at ``now``: the next one is due one period on (moved
        by at most ``SLEW`` of a period towards the arrivals), or at the first one after
        ``now`` when ticks were missed."""
        if self.follow:
            self.shift += self._step()
        behind = math.floor((now - self.origin - self.shift) / self.period) + 1
        self.k = max(self.k + 1, behind)

    def arrived(self, t: float, source: str) -> None:
        """A frame of sensor ``source`` arrived at ``t`` (the receiver's monotonic clock)."""
        if source != self.source:
            if t - self.last < QUIET:
                return  # the followed sensor is still sending
            self.source, self.n, self.c, self.s, self.w = source, 0, 0.0, 0.0, 0.0
        self.last = t
        a = 2.0 * math.pi * ((t - self.origin) / self.period % 1.0)
        keep = 1.0 - ALPHA
        self.c = keep * self.c + ALPHA * math.cos(a)
        self.s = keep * self.s + ALPHA * math.sin(a)
        self.w = keep * self.w + ALPHA
        self.n += 1

    def spread(self) -> tuple[float, float] | None:
        """(the arrivals' mean phase in [0, period) s, their circular standard deviation s),
        or None before ``MIN_ARRIVALS`` of the followed sensor."""
        if self.n < MIN_ARRIVALS or self.w <= 0.0:
            return None
        r = min(math.hypot(self.c, self.s) / self.w, 1.0)
        mean = math.atan2(self.s, self.c) / (2.0 * math.pi) % 1.0 * self.period
        sd = math.sqrt(-2.0 * math.log(max(r, 1e-12))) / (2.0 * math.pi) * self.period
        return mean, sd

    def locked(self) -> bool:
        """Whether the followed sensor's arrivals keep a phase the ticks follow."""
        return self._phase() is not None

    def _phase(self) -> tuple[float, float] | None:
        """``spread()`` where the arrivals keep a phase (σ ≤ ``sd_max``), else None."""
        sp = self.spread()
        return sp if sp is not None and sp[1] <= self.sd_max else None

    def after(self) -> float | None:
        """s from the arrivals' mean phase to the next tick, in [0, period) (None: no phase)."""
        sp = self.spread()
        return None if sp is None else (self.shift - sp[0]) % self.period

    def _step(self) -> float:
        """The move of the next tick, s: towards MARGIN + WIDTH σ after the arrivals' mean
        phase."""
        sp = self._phase()
        if sp is None:
            return 0.0
        want = sp[0] + MARGIN + WIDTH * sp[1]
        off = ((want - self.shift) / self.period + 0.5) % 1.0 - 0.5  # periods, in [−½, ½)
        return min(max(off, -SLEW), SLEW) * self.period

    def describe(self) -> dict[str, object]:
        """For edge/status: the sensor followed, whether locked, the ms from its frames to the
        next tick and their spread."""
        sp = self.spread()
        after = self.after()
        return {"follows": self.source, "locked": self.follow and self.locked(),
                "after_ms": None if after is None else round(1e3 * after, 2),
                "spread_ms": None if sp is None else round(1e3 * sp[1], 2)}
