"""The output clock (edge.core.clock): steady ticks that follow a steady sensor's phase.

Driven as the daemon drives it, on simulated time: frames arrive, each tick runs when due."""

from __future__ import annotations

import bisect

import numpy as np
import pytest

from edge.core import clock
from edge.core.clock import Clock

RATE = 60.0
P = 1.0 / RATE


def drive(arrivals: list[tuple[float, str]], seconds: float, follow: bool = True,
          start: float = 0.0, late: float = 0.0) -> tuple[Clock, np.ndarray]:
    """Run the clock over ``arrivals`` (time, sensor), sorted; each tick runs ``late`` s after
    it is due. Returns the clock and the instants the ticks ran."""
    c = Clock(RATE, start, follow)
    ticks, i = [], 0
    while c.due < start + seconds:
        now = c.due + late
        while i < len(arrivals) and arrivals[i][0] <= now:
            c.arrived(*arrivals[i])
            i += 1
        ticks.append(now)
        c.ticked(now)
    return c, np.array(ticks)


def steady(rate: float, seconds: float, phase: float, jitter: float = 0.0, seed: int = 0,
           name: str = "k1", t0: float = 0.0) -> list[tuple[float, str]]:
    rng = np.random.default_rng(seed)
    n = int(seconds * rate)
    t = t0 + phase + np.arange(n) / rate + np.abs(rng.normal(0.0, jitter, n))
    return [(float(x), name) for x in np.sort(t)]


def waits(arrivals: list[tuple[float, str]], ticks: np.ndarray, after: float) -> np.ndarray:
    """For each arrival after ``after`` s: how long until the first tick at or after it."""
    out = []
    for t, _ in arrivals:
        k = bisect.bisect_left(ticks.tolist(), t)
        if t > after and k < len(ticks):
            out.append(ticks[k] - t)
    return np.array(out)


@pytest.mark.parametrize("in_rate", [60.0, 30.0, 20.0, 15.0])
@pytest.mark.parametrize("phase", [0.001, 0.006, 0.0125, 0.0165])
def test_ticks_come_just_after_a_steady_sensor_s_frames(in_rate: float, phase: float) -> None:
    arr = steady(in_rate, 8.0, phase, jitter=0.0003)
    c, ticks = drive(arr, 8.0)
    w = waits(arr, ticks, after=3.0)
    assert c.locked() and c.describe()["follows"] == "k1"
    # every frame goes out within MARGIN + a few spreads of arriving, not up to a tick later
    assert w.max() < 0.002, w.max()
    # and the ticks stay steady: no step beyond SLEW of a period, none missing
    steps = np.diff(ticks)
    assert steps.min() >= P * (1 - clock.SLEW) - 1e-9
    assert steps.max() <= P * (1 + clock.SLEW) + 1e-9


def test_on_a_fixed_grid_the_wait_is_whatever_the_start_gave() -> None:
    """The reason for the clock: the same frames on a grid that keeps its phase wait most of a
    tick when they happen to come just after one."""
    arr = steady(30.0, 4.0, phase=0.0005, jitter=0.0003)
    _, fixed = drive(arr, 4.0, follow=False)
    _, locked = drive(arr, 4.0, follow=True)
    assert np.median(waits(arr, fixed, 2.0)) > 0.012
    assert np.median(waits(arr, locked, 2.0)) < 0.0015
    assert np.ptp(np.diff(fixed)) < 1e-9  # a fixed grid never moves


@pytest.mark.parametrize(("in_rate", "jitter"), [(25.0, 0.0003), (30.0, 0.008)])
def test_arrivals_without_a_phase_leave_the_ticks_where_they_are(in_rate: float,
                                                                 jitter: float) -> None:
    """25 Hz into 60 keeps no phase (five of them), nor a network that jitters by half a
    period: the clock does not chase them."""
    arr = steady(in_rate, 6.0, 0.004, jitter=jitter, seed=3)
    c, ticks = drive(arr, 6.0)
    assert not c.locked()
    assert np.allclose(np.diff(ticks), P, atol=1e-9)


def test_a_jittery_link_still_gets_most_frames_out_at_once() -> None:
    """1 ms of jitter (half-normal): the tick sits a few spreads after the mean arrival."""
    arr = steady(30.0, 10.0, 0.009, jitter=0.001, seed=1)
    c, ticks = drive(arr, 10.0)
    w = waits(arr, ticks, after=4.0)
    assert c.locked()
    assert np.median(w) < 0.004 and np.mean(w < 0.006) > 0.97


def test_the_clock_follows_one_sensor_and_the_next_once_it_is_silent() -> None:
    a = steady(30.0, 3.0, 0.002, name="a")
    b = steady(30.0, 8.0, 0.011, name="b")
    c, ticks = drive(sorted(a + b), 8.0)
    assert c.source == "b"  # a went silent at 3 s; b was taken up a second later
    w = waits(b, ticks, after=6.0)
    assert w.max() < 0.002
    c2, _ = drive(sorted(a + b[:60]), 2.0)
    assert c2.source == "a"  # while a sends, b's frames do not move the ticks


def test_missed_ticks_are_skipped_never_made_up() -> None:
    c = Clock(RATE, 0.0)
    c.ticked(0.5)  # the loop stalled for half a second
    assert c.due > 0.5 and c.due - 0.5 <= P + 1e-9
    due = c.due
    c.ticked(due)
    assert c.due == pytest.approx(due + P)


def test_a_late_tick_does_not_pull_the_clock() -> None:
    """Ticks that run a little after they are due (a busy loop) leave the phase alone."""
    arr = steady(30.0, 6.0, 0.004, jitter=0.0003)
    _, ticks = drive(arr, 6.0, late=0.0004)
    assert np.diff(ticks).max() <= P * (1 + clock.SLEW) + 1e-9
    assert waits(arr, ticks, 3.0).max() < 0.0025
