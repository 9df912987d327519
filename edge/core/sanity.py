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
so an offline run drops what the live one drops; ``unsendable`` is its check on the way out.
Pure: no I/O, times in seconds, one clock per argument.
"""

from __future__ import annotations

import bisect
import math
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


def _centres(bodies: tuple[Body, ...]) -> tuple[list[Vec | None], float, Vec] | None:
    """Every body's ``centre``, the largest |coordinate| of the frame (NaN if any is not a
    number) and the centres of the bodies that have one, stacked (K,3), from one stacked
    array: the per-body loop's results, a few calls instead of several per body. None when
    the bodies do not stack (different shapes)."""
    xyz = [b.xyz for b in bodies if b.xyz is not None and len(b.xyz)]
    out: list[Vec | None] = [None] * len(bodies)
    if not xyz:
        return out, 0.0, np.zeros((0, 3))
    shape = xyz[0].shape
    if len(shape) != 2 or [a.shape for a in xyz].count(shape) != len(xyz):
        return None
    # (K,J,3) as np.stack makes it (one concatenate, without stack's per-array views)
    stacked = np.concatenate(xyz, dtype=np.float64).reshape(len(xyz), *shape)
    # (K,3): the same sums, in the same order, as each body's ``mean`` (which is this sum
    # divided by the count), without mean's own bookkeeping
    means = np.add.reduce(stacked, axis=1) / stacked.shape[1]
    # the largest |coordinate| (ndarray.max's reduction, without its Python wrapper)
    largest = float(np.maximum.reduce(np.abs(stacked), axis=None))
    if len(xyz) == len(bodies):  # every body has one: its row
        return list(means), largest, means
    k = 0
    for i, b in enumerate(bodies):
        if b.xyz is not None and len(b.xyz):
            out[i] = means[k]
            k += 1
    return out, largest, means


class Tracker:
    """One sensor's clock and body places; ``check`` each frame in arrival order."""

    def __init__(self, limits: Limits | None = None) -> None:
        self.limits = limits or Limits()
        self.offsets: deque[float] = deque(maxlen=self.limits.window)
        self._ranked: list[float] = []  # ``offsets``, sorted (kept beside it for the median)
        self.clock_candidates: list[float] = []
        self.places: dict[str, _Place] = {}
        # the previous frame's ids and centres (K,3), when every one of its bodies has its
        # place from it and nothing else changed ``places`` since: the next frame of the same
        # bodies is checked all at once (``_moved``)
        self._last: tuple[list[str], Vec, float] | None = None

    def reference(self) -> float | None:
        """The sensor's clock offset (t − arrival) from its recent accepted frames: their
        median, as ``statistics.median`` gives it."""
        ranked = self._ranked
        n = len(ranked)
        if not n:
            return None
        i = n // 2
        return ranked[i] if n % 2 else (ranked[i - 1] + ranked[i]) / 2

    def _offset(self, offset: float) -> None:
        """Append one accepted frame's offset to ``offsets`` (and ``_ranked``)."""
        if len(self.offsets) == self.offsets.maxlen:
            del self._ranked[bisect.bisect_left(self._ranked, self.offsets[0])]
        self.offsets.append(offset)
        bisect.insort(self._ranked, offset)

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
            self._ranked.clear()
            for c in cands[-lim.window:]:
                self._offset(c)
            self.places.clear()
            self._last = None
            reset = True
        self.clock_candidates.clear()
        verdict = (self._places(fr, t, reset, centres[0], centres[2]) if centres is not None
                   else self._places(fr, t, reset))
        if verdict.reason is None:
            self._offset(offset)
        return verdict

    def _places(self, fr: Frame, t: float, reset: bool,
                centres: list[Vec | None] | None = None, stacked: Vec | None = None
                ) -> Verdict:
        """``centres``: each body's ``centre`` when already computed, and ``stacked`` those
        that are not None (``_centres``)."""
        if centres is not None and stacked is not None and self._moved(fr, t, centres, stacked):
            return PUSH
        lim = self.limits
        self._last = None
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
        self._expire(t)
        if restart:  # this frame only ends the old tracks; the next one starts the new ones
            return Verdict(TELEPORT, reset, tuple(restart),
                           f"bodies {', '.join(restart)} moved for good: restarted")
        ids = [b.id for b in fr.bodies]
        if stacked is not None and ids and len(seen) == len(ids) == len(stacked):  # all seen
            self._last = ids, stacked, t
        return Verdict(None, reset)

    def _expire(self, t: float) -> None:
        """Forget the places not seen within 2 s of ``t``."""
        for body_id in [b for b, p in self.places.items() if t - p.t > 2.0 or t < p.t - 2.0]:
            del self.places[body_id]

    def _moved(self, fr: Frame, t: float, centres: list[Vec | None], now: Vec) -> bool:
        """``_places`` for the common frame, all at once: the same bodies as the previous
        one (``_last``), all seen (``now`` (K,3) their centres), each within ``jump`` or
        ``speed`` of its place there. True when it was that frame (the places are then
        updated, as ``_places`` would), else False with nothing changed."""
        last = self._last
        if last is None:
            return False
        ids, before, t0 = last
        if len(now) != len(ids) or [b.id for b in fr.bodies] != ids:
            return False
        d = now - before  # (K,3) m
        dt = max(t - t0, 1e-3)
        lim = self.limits
        # sqrt is monotonic: the largest distance is the root of the largest d·d
        far = float(np.maximum.reduce(np.vecdot(d, d)))  # (m²) the largest d·d
        if not math.sqrt(far) <= max(lim.jump, lim.speed * dt):
            return False
        places = self.places
        for i, c in zip(ids, centres, strict=True):
            place = places[i]
            place.centre, place.t = c, t  # type: ignore[assignment]  # (all seen: not None)
            place.moved.clear()
        self._expire(t)
        self._last = ids, now, t
        return True


def restart_frame(fr: Frame, ids: tuple[str, ...]) -> Frame:
    """A frame just before ``fr`` in which bodies ``ids`` are lost: pushed first, it makes the
    pipeline start their filters again at ``fr`` (``SensorPipeline`` keeps its API)."""
    return Frame(fr.seq, fr.t - 1e-6, tuple(Body(i) for i in ids), dict(fr.extra))


def unsendable(out: Frame, max_bodies: int) -> str | None:
    """Why a corrected frame must not go out (a client's ``frame.parse`` would refuse it), or
    None: repeated body ids, more than ``max_bodies`` bodies, a coordinate not finite."""
    ids = [b.id for b in out.bodies]
    if len(ids) > max_bodies:
        return f"{len(ids)} bodies > pipeline.max_bodies {max_bodies}"
    if len(set(ids)) != len(ids):
        return f"repeated body ids {ids}"
    bad = [b.id for b in out.bodies if b.xyz is not None and not np.isfinite(b.xyz).all()]
    return f"body {bad[0]}: a coordinate is not finite" if bad else None
