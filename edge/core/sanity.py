"""The gate in front of a sensor's pipeline: frames that would poison its state never reach it.

A SKEL/1 frame can parse and still be nonsense: a capture time of ``1e308`` (one such frame used
to stop a sensor's output for good), a clock far ahead of or behind the sensor's recent one,
coordinates kilometres outside any room, a body that moves kilometres between two frames. The
pipeline trusts its input's clock (``SensorPipeline.push`` drops as stale whatever is older than
the newest frame, and resets every filter on a jump past ``CLOCK_JUMP``), so one such frame
would make the following real ones stale, or reset them.

``Tracker`` is one sensor's memory: the offset between its clock and the arrival clock (median
of the recent accepted frames) and each body's last centre. ``Tracker.check(frame, arrival)``
says what to do with one frame (``Verdict``): drop it with a reason, or push it (perhaps after
starting the sensor's pipeline again, or restarting some bodies' filters). It never lets one
frame move its own reference: a new clock is adopted only after ``resync_after`` consecutive
frames agree on it (a sensor that restarted with a new clock), and a body's new place only
after ``resync_after`` consecutive frames put it there (then only that body starts again, at
the frame after).

The daemon calls it before ``SensorPipeline.push``, and ``edge.core.clean`` at the same place,
so an offline run drops what the live one drops. Pure: no I/O, times in seconds, one clock per
argument.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from edge.core.frame import Body, Frame

Vec = npt.NDArray[np.float64]

# drop reasons (counted in edge/status "dropped", docs/topics.md)
BAD_TIME = "bad_time"  # the capture time is not a plausible clock reading at all
FUTURE = "future"  # ahead of the sensor's recent clock
PAST = "past"  # far behind it
OUT_OF_ROOM = "out_of_room"  # a coordinate outside any room
TELEPORT = "teleport"  # a body moved impossibly far since its last frame
REASONS = (BAD_TIME, FUTURE, PAST, OUT_OF_ROOM, TELEPORT)


@dataclass(frozen=True)
class Limits:
    """What a plausible frame is. The clock limits stay inside the pipeline's ``CLOCK_JUMP``
    (2 s) so an accepted frame can neither reset the filters nor make the next second stale."""

    max_abs_time: float = 1e11  # s: |t| beyond this is no clock (3,000 years)
    ahead: float = 0.5  # s: t − arrival may exceed the sensor's recent offset by this much
    behind: float = 1.5  # s: …or fall short of it by this much
    room: float = 30.0  # m: |x|, |y|, |z| of every joint
    jump: float = 1.5  # m: a body's centre may move this far between frames at any speed…
    speed: float = 20.0  # m/s: …and further only at most this fast
    resync_after: int = 5  # consecutive frames that agree on a new clock or place: adopt it
    agree: float = 0.25  # s (clock) or m (place): how close they must agree
    window: int = 15  # accepted frames in the clock's median


@dataclass(frozen=True)
class Verdict:
    """Start a fresh pipeline first when ``reset`` (the sensor's clock changed); push
    ``restart_frame(frame, restart)`` when ``restart`` names bodies whose filters must start
    again (they moved for good); then drop the frame when ``reason`` (counted under it), else
    push it. A restart comes with the reason ``teleport``: the next frame starts those bodies
    afresh, so one output frame never holds a body both lost and back."""

    reason: str | None = None
    reset: bool = False
    restart: tuple[str, ...] = ()
    detail: str = ""


PUSH = Verdict()


@dataclass
class _Place:
    centre: Vec
    t: float
    moved: list[tuple[Vec, float]] = field(default_factory=list)  # rejected candidates


def centre(body: Body) -> Vec | None:
    """The mean of a body's joints (None for a lost body)."""
    if body.xyz is None or not len(body.xyz):
        return None
    mean: Vec = np.asarray(body.xyz, dtype=np.float64).mean(axis=0)
    return mean


def _centres(bodies: tuple[Body, ...]) -> tuple[list[Vec | None], float] | None:
    """Every body's ``centre`` and the largest |coordinate| of the frame (NaN if any is
    not a number), from one stacked array: the per-body loop's results, a few calls instead
    of several per body. None when the bodies do not stack (different shapes)."""
    xyz = [b.xyz for b in bodies if b.xyz is not None and len(b.xyz)]
    out: list[Vec | None] = [None] * len(bodies)
    if not xyz:
        return out, 0.0
    try:
        stacked = np.asarray(np.stack(xyz), dtype=np.float64)
    except ValueError:
        return None
    means = stacked.mean(axis=1)  # (K,3): the same sums, in the same order, as each body's
    k = 0
    for i, b in enumerate(bodies):
        if b.xyz is not None and len(b.xyz):
            out[i] = means[k]
            k += 1
    return out, float(np.abs(stacked).max())


class Tracker:
    """One sensor's clock and body places; ``check`` each frame in arrival order."""

    def __init__(self, limits: Limits | None = None) -> None:
        self.limits = limits or Limits()
        self.offsets: deque[float] = deque(maxlen=self.limits.window)
        self.clock_candidates: list[float] = []
        self.places: dict[str, _Place] = {}

    def reference(self) -> float | None:
        """The sensor's clock offset (t − arrival) from its recent accepted frames."""
        return statistics.median(self.offsets) if self.offsets else None

    def check(self, fr: Frame, arrival: float) -> Verdict:
        lim = self.limits
        t = fr.t
        if not math.isfinite(t) or abs(t) > lim.max_abs_time:
            return Verdict(BAD_TIME, detail=f"t={t!r}")
        centres = _centres(fr.bodies)
        if centres is None or not centres[1] <= lim.room:  # (NaN fails this too)
            for body in fr.bodies:
                if body.xyz is not None and not (np.abs(body.xyz) <= lim.room).all():
                    worst = (float(np.nanmax(np.abs(body.xyz))) if np.isfinite(body.xyz).any()
                             else t)
                    return Verdict(OUT_OF_ROOM, detail=f"body {body.id}: |coordinate| "
                                   f"{worst:.4g} m > {lim.room:g} m")
        offset = t - arrival
        ref = self.reference()
        reset = False
        if ref is not None and not -lim.behind <= offset - ref <= lim.ahead:
            reason = FUTURE if offset > ref else PAST
            cands = self.clock_candidates
            if cands and abs(offset - cands[-1]) > lim.agree:
                cands.clear()
            cands.append(offset)
            if len(cands) < lim.resync_after:
                return Verdict(reason, detail=f"t={t:.6g}: {offset - ref:+.3f} s from the "
                               "sensor's clock")
            # the sensor itself moved to a new clock: start over on it
            self.offsets.clear()
            self.offsets.extend(cands)
            self.places.clear()
            reset = True
        self.clock_candidates.clear()
        verdict = self._places(fr, t, reset, centres[0] if centres is not None else None)
        if verdict.reason is None:
            self.offsets.append(offset)
        return verdict

    def _places(self, fr: Frame, t: float, reset: bool,
                centres: list[Vec | None] | None = None) -> Verdict:
        """``centres``: each body's ``centre`` when already computed (``_centres``)."""
        lim = self.limits
        restart: list[str] = []
        seen: dict[str, Vec] = {}
        for i, body in enumerate(fr.bodies):
            c = centres[i] if centres is not None else centre(body)
            if c is None:
                self.places.pop(body.id, None)
                continue
            seen[body.id] = c
            place = self.places.get(body.id)
            if place is None:
                continue
            d = c - place.centre
            dist = math.sqrt(d.dot(d))  # np.linalg.norm(d), without its dispatch
            dt = max(t - place.t, 1e-3)
            if dist <= lim.jump or dist <= lim.speed * dt:
                place.moved.clear()
                continue
            moved = place.moved
            if moved and float(np.linalg.norm(c - moved[-1][0])) > lim.agree + lim.speed * max(
                    t - moved[-1][1], 0.0):
                moved.clear()
            moved.append((c, t))
            if len(moved) < lim.resync_after:
                return Verdict(TELEPORT, detail=f"body {body.id} moved {dist:.4g} m in "
                               f"{dt:.3g} s")
            restart.append(body.id)  # it really is elsewhere now (another person, say)
        for body_id, c in seen.items():
            self.places[body_id] = _Place(c, t)
        for body_id in [b for b, p in self.places.items() if t - p.t > 2.0 or t < p.t - 2.0]:
            del self.places[body_id]
        if restart:  # this frame only ends the old tracks; the next one starts the new ones
            return Verdict(TELEPORT, reset, tuple(restart),
                           f"bodies {', '.join(restart)} moved for good: restarted")
        return Verdict(None, reset)


def restart_frame(fr: Frame, ids: tuple[str, ...]) -> Frame:
    """A frame just before ``fr`` in which bodies ``ids`` are lost: pushed first, it makes the
    pipeline start their filters again at ``fr`` (``SensorPipeline`` keeps its API)."""
    return Frame(fr.seq, fr.t - 1e-6, tuple(Body(i) for i in ids), dict(fr.extra))
