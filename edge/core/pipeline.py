"""One sensor's correction pipeline: frame in → correct → track → pose → fit → frame out.

``SensorPipeline.push(frame, arrival)`` takes a parsed raw frame and the time it arrived (s, on
the receiver's clock); ``tick(now)`` returns the corrected frame for that instant, predicted
forward from the newest measurements. The daemon calls ``tick`` from a monotonic 60 Hz clock; the
offline ``edge clean`` calls it on the same grid of recorded arrival times, so both produce the
same frames. State is held per body *slot* (up to ``max_bodies``) in arrays, and every stage
runs over all the bodies of a frame at once, as (K,J,3) arrays:

    push:  correct (estimate.Proportions, or paper.PaperFit)  →  track.Tracker.update
           →  fit.fit_lengths (the length correction, solved once per raw frame)
    tick:  track.Tracker.pose (predict to display time)  →  + length correction  →  speed limit

Two methods share the slots, the Kalman bank and the output:

* ``paper``: the published method (moving-average fit, Algorithm 2 estimates, a Kalman filter
  per joint with one process noise and a fixed measurement noise), as a baseline.
* ``edge``: bone lengths learned per person, hidden joints hung off their nearest seen ancestor
  along the last seen direction of each bone, measurement noise learned online per joint
  group, soft innovation gating, per-group process noise, prediction through the network
  delay to display time, and bone lengths held by a fit that moves each joint by its own
  uncertainty (a tracked joint at most by its noise), not by walking down the chains.

A frame that arrives with non-finite or absurd coordinates has those joints treated as not
tracked; a filter that ever holds a non-finite value starts again from the next frame.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import correct, estimate, fit, paper, smooth, track
from edge.core.frame import MAX_BODIES, Body, F, Frame, I, N, T
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]

CLOCK_JUMP = 2.0  # s: a sensor clock stepping further than this resets the filters
FAR = 100.0  # m: a coordinate beyond this is not a measurement
FIT_TAU = 0.05  # s: the length fit's correction is followed with this time constant
# s: with bone_fit 0 the length fit moves only joints the sensor did not track, whose
# correction changes slowly; it is solved once per raw frame, on the pose predicted this far
# past the frame's capture (where the ticks showing it are, on average, plus the display lead),
# and the ticks until the next frame add that correction. Solving it at every 60 Hz tick costs
# twice as much and is no more accurate: on the withheld-frame judge (13 real recordings, 15 and
# 20 Hz) and the simulator family, 0.025–0.055 s all match or beat it (docs/quality.md). With
# bone_fit > 0 it moves tracked joints too, which move between frames: it is solved every tick.
FIT_AHEAD = 0.05


class SensorPipeline:
    """The live state of one sensor: its body slots, bone statistics and Kalman bank."""

    def __init__(self, cfg: config.Pipeline, topo: Topology) -> None:
        self.topo = topo
        self.cfg = cfg
        self.tables = correct.tables(topo)
        self.out_seq = 0
        self.last_src = -1
        self.last_t: float | None = None
        self.offset: float | None = None  # arrival − capture, the smallest delay seen (s)
        self.pending_lost: list[str] = []
        self._allocate()
        self.configure(cfg)

    # -- configuration -------------------------------------------------------------------
    def _allocate(self) -> None:
        S, J, cfg = self.cfg.max_bodies, self.topo.n_joints, self.cfg
        self.ids: list[str | None] = [None] * S
        self.arrived = np.zeros(S)  # newest arrival per slot (receiver clock)
        self.state = np.zeros((S, J), dtype=np.int8)
        # what the length fit needs of each state, set with it: seen by the sensor (T or F),
        # the floor of each joint's variance in the fit (m²), and whether any joint is unseen
        self.seen = np.zeros((S, J), dtype=bool)
        self.floor = np.zeros((S, J))
        self.unseen = np.zeros(S, dtype=bool)
        self.proportions = estimate.Proportions(S, self.topo, cfg)
        self.paper = paper.PaperFit(S, self.topo, cfg)
        self.tracker = track.Tracker(S, self.topo, cfg)
        self.shown = np.zeros((S, J, 3))  # the pose last shown and when (speed limit)
        self.shown_t = np.full(S, -np.inf)
        self.fit_x = np.zeros((S, J, 3))  # the length fit's correction, followed smoothly
        self.fit_t = np.full(S, -np.inf)
        self.fit_d = np.zeros((S, J, 3))

    def configure(self, cfg: config.Pipeline) -> None:
        """Apply new parameters live; state survives unless the slot or window size changed."""
        resize = (cfg.max_bodies, cfg.window, cfg.bone_samples) != (
            self.cfg.max_bodies, self.cfg.window, self.cfg.bone_samples)
        self.cfg = cfg
        if resize:
            self.pending_lost += [i for i in self.ids if i is not None]
            self._allocate()
        self.edge = cfg.method == "edge"
        self._states(slice(None), self.state)  # the noise floors may have changed
        self.proportions.configure(cfg)
        self.paper.configure(cfg)
        self.tracker.configure(cfg)

    @property
    def active(self) -> int:
        return sum(i is not None for i in self.ids)

    # -- input ---------------------------------------------------------------------------
    def push(self, frame: Frame, arrival: float) -> str | None:
        """Take one raw frame; returns a drop reason (``duplicate``, ``stale``, ``time``) or
        None."""
        if not (math.isfinite(frame.t) and math.isfinite(arrival)):
            return "time"
        if self.last_t is not None:
            step = frame.t - self.last_t
            if abs(step) > CLOCK_JUMP or (step <= 0.0 and not self.active):
                # the sensor clock jumped, or the sensor came back with a new clock after all
                # its bodies had left: start every filter again
                self.tracker.fresh[:] = True
                self.offset = None
            elif frame.seq == self.last_src and step == 0.0:
                return "duplicate"
            elif step <= 0.0:
                return "stale"
        self.last_t, self.last_src = frame.t, frame.seq
        delay = arrival - frame.t
        if self.offset is None or delay < self.offset:
            self.offset = delay
        else:
            self.offset += 0.002 * (delay - self.offset)  # follow a slowly drifting clock
        rows: list[int] = []
        xyz: list[Array] = []
        st: list[npt.NDArray[np.int8]] = []
        here = frozenset(b.id for b in frame.bodies if not b.lost)
        taken: set[str] = set()
        for body in frame.bodies:
            if body.xyz is None or body.state is None:
                self._release(body.id, announce=True)
                continue
            if body.id in taken:
                continue  # the same id twice in one frame: the first counts
            taken.add(body.id)
            rows.append(self._slot(body.id, arrival, taken=rows, here=here))
            xyz.append(body.xyz)
            st.append(body.state)
        if len(rows) == 1:  # (1,J,3) views of the body's arrays: nothing below writes to them
            self._measure(smooth.as_rows(rows), xyz[0][None], st[0][None], frame.t, arrival)
        elif rows:
            self._measure(smooth.as_rows(rows), np.array(xyz), np.array(st),
                          frame.t, arrival)
        return None

    def _slot(self, body_id: str, arrival: float, taken: list[int],
              here: frozenset[str] = frozenset()) -> int:
        if body_id in self.ids:
            return self.ids.index(body_id)
        if None not in self.ids:  # full: the longest-silent body not in this frame makes room
            order = [int(r) for r in np.argsort(self.arrived, kind="stable")]
            old = next((r for r in order if r not in taken and self.ids[r] not in here),
                       next(r for r in order if r not in taken))
            self._release(self.ids[old], announce=True)
        row = self.ids.index(None)
        self.ids[row] = body_id
        self.proportions.reset(row)
        self.paper.reset(row)
        self.tracker.reset(row)
        self.shown_t[row] = -np.inf
        self.fit_t[row] = -np.inf
        self.arrived[row] = arrival
        return row

    def _release(self, body_id: str | None, announce: bool) -> None:
        if body_id is not None and body_id in self.ids:
            self.ids[self.ids.index(body_id)] = None
            if announce:
                self.pending_lost.append(body_id)

    def _measure(self, rows: smooth.Rows, xyz: Array, st: npt.NDArray[np.int8],
                 t: float, arrival: float) -> None:
        """The K bodies of one frame: correct, then filter, all at once."""
        if not np.abs(xyz).max() <= FAR:  # (NaN fails this too) some are not measurements:
            bad = np.logical_or(~np.isfinite(xyz).all(axis=-1), (np.abs(xyz) > FAR).any(axis=-1))
            xyz = np.where(bad[..., None], 0.0, xyz)  # not tracked, at the origin
            st = np.where(bad, N, st).astype(np.int8)
        stage = self.proportions if self.edge else self.paper
        z, out = stage.correct(rows, xyz, st)
        out = self.tracker.update(rows, z, out, t, arrival, self.offset or 0.0)
        if len(self.tracker.restarted):  # a body that changed place as a whole is shown
            r = self.tracker.restarted  # there at once, not slowed by the speed limit
            self.shown_t[r] = -np.inf
            self.fit_t[r] = -np.inf
            self.tracker.restarted = self.tracker.restarted[:0]
        x = self.tracker.bank.x[rows]
        if not np.isfinite(x.sum()):  # never poisoned: start those filters again from the
            broken = ~np.isfinite(x).all(axis=(1, 2))  # next frame
            rows = smooth.index(rows)
            self.tracker.fresh[rows[broken]] = True
            self.tracker.bank.x[rows[broken]] = 0.0
            self.tracker.bank.v[rows[broken]] = 0.0
        self.state[rows] = out
        self._states(rows, out)
        self.arrived[rows] = arrival
        if self.edge and self.cfg.bone_fit <= 0.0:
            pos, step, _ = self.tracker.pose(rows, t + FIT_AHEAD, arrival)
            self.fit_d[rows] = self._solve(rows, pos, step)

    def _states(self, rows: smooth.Rows, st: npt.NDArray[np.int8]) -> None:
        """Derive from the states ``st`` (K,J) of slots ``rows`` what the length fit needs."""
        seen = (st == T) | (st == F)
        self.seen[rows] = seen
        cfg = self.cfg
        self.floor[rows] = np.where(seen, 0.0, np.where(st == I, cfg.noise_inferred**2,
                                                        cfg.noise_estimated**2))
        self.unseen[rows] = ~seen.all(axis=1)

    # -- output --------------------------------------------------------------------------
    def _solve(self, rows: smooth.Rows, pos: Array, step: Array) -> Array:
        """The correction (K,J,3) m that holds the bones of ``pos`` at their learned lengths,
        moving each joint by its uncertainty (``step``: the prediction step of ``pos``, for its
        variance); zero for a body the fit may not move."""
        cfg = self.cfg
        tracked = self.seen[rows]  # T or F: the sensor saw it
        # a body whose every joint is tracked, with bone_fit 0, has cap 0 everywhere: its
        # correction is exactly zero, so only the others go through the fit
        need = self.unseen[rows] | (cfg.bone_fit > 0.0)
        if not need.any():
            return np.zeros_like(pos)
        # each joint's variance: its filter's, at least noise_estimated² (noise_inferred² for
        # an inferred one) where the sensor did not track it
        w = np.maximum(self.tracker.variance(rows, step), self.floor[rows])
        # a tracked joint moves by at most bone_fit × its noise; with bone_fit 0, not at all
        cap = (np.where(tracked, cfg.bone_fit * self.tracker.sigma(rows), np.inf)
               if cfg.bone_fit > 0.0 else None)
        pinned = None if cap is not None else tracked
        L, sigma = self.proportions.held(rows)
        if need.all():
            return fit.fit_lengths(pos, w, L, sigma, self.tables, cap, pinned=pinned) - pos
        delta = np.zeros_like(pos)
        k = np.flatnonzero(need)
        delta[k] = fit.fit_lengths(pos[k], w[k], L[k], sigma[k], self.tables,
                                   None if cap is None else cap[k],
                                   pinned=None if pinned is None else pinned[k]) - pos[k]
        return delta

    def _fit(self, rows: smooth.Rows, pos: Array, step: Array, now: float) -> Array:
        """``pos`` (``step``: its prediction step) with its length correction: that of the
        newest raw frame with bone_fit 0, else solved now (``_solve``)."""
        every_tick = self.cfg.bone_fit > 0.0
        if not (every_tick or self.unseen[rows].any()):
            left = self.fit_x[rows]
            if np.abs(left).max() < 1e-4:  # nothing the fit may move, nothing left to settle
                if np.count_nonzero(left):
                    self.fit_x[rows] = 0.0
                return pos
        delta = self._solve(rows, pos, step) if every_tick else self.fit_d[rows]
        # the correction of a joint the sensor did not track moves with the states around it
        # (a neighbour tracked, then inferred, takes its share, then not): it follows the fit
        # with time constant FIT_TAU instead of jumping
        keep = np.array([math.exp(-max(age, 0.0) / FIT_TAU) if math.isfinite(age) else 0.0
                         for age in (now - self.fit_t[rows]).tolist()])
        follow = delta + (self.fit_x[rows] - delta) * keep[:, None, None]  # x′ = δ + (x − δ) k
        self.fit_x[rows] = follow
        self.fit_t[rows] = now
        # a tracked joint (moved only when bone_fit allows) takes its correction at once
        return pos + np.where(self.seen[rows][..., None], delta, follow)

    def _limit(self, rows: smooth.Rows, pos: Array, now: float) -> Array:
        """Show no joint moving faster than ``max_speed``: a larger step since the last tick
        (a filter taking up a relocated joint, a glitch let through) is spread over frames,
        X = X′ + (X − X′) min(1, v_max Δt / |X − X′|)."""
        last = self.shown[rows]
        dt = now - self.shown_t[rows]
        step = pos - last
        # (K,) reach this tick; a body shown for the first time is not limited
        vmax = self.cfg.max_speed
        reach = np.array([min(max(d, 0.0), 0.1) * vmax if math.isfinite(d) else math.inf
                          for d in dt.tolist()])
        d = np.sqrt(smooth.dot(step, step))
        over = d > reach[:, None]
        if np.count_nonzero(over):
            scale = np.where(over, reach[:, None] / np.maximum(d, 1e-12), 1.0)
            pos = last + step * scale[..., None]
        self.shown[rows] = pos
        self.shown_t[rows] = now
        return pos

    def tick(self, now: float) -> Frame | None:
        """The corrected frame for receiver time ``now``, or None when there is nothing to send."""
        cfg, topo = self.cfg, self.topo
        for body_id, arrived in zip(self.ids, self.arrived.tolist(), strict=True):
            if body_id is not None and now - arrived > cfg.timeout:
                self._release(body_id, announce=True)
        live = [r for r, i in enumerate(self.ids) if i is not None]
        if not live and not self.pending_lost:
            return None
        bodies: list[Body] = []
        t_out = self.last_t or 0.0
        if live:
            rows = smooth.as_rows(live)
            lead = cfg.lead if self.edge else 0.0
            target = now - (self.offset or 0.0) + lead  # the instant on the sensor clock
            pos, step, t_pose = self.tracker.pose(rows, target, now)
            t_out = float(t_pose.max())
            if self.edge:
                pos = self._fit(rows, pos, step, now)
                if cfg.max_speed > 0:
                    pos = self._limit(rows, pos, now)
            state = self.state[rows].copy()  # each body a view of its own row of these
            bodies = [Body(self.ids[r] or "", pos[k], state[k]) for k, r in enumerate(live)]
        # a frame carries at most frame.MAX_BODIES bodies (clients refuse more): lost ones
        # beyond that wait for the next
        room = max(MAX_BODIES - len(bodies), 0)
        bodies += [Body(i) for i in self.pending_lost[:room]]
        self.pending_lost = self.pending_lost[room:]
        extra = {"src": str(self.last_src)}
        if topo.name != "kinect_v2":
            extra["topo"] = topo.name
        self.out_seq += 1
        return Frame(self.out_seq, t_out, tuple(bodies), extra)
