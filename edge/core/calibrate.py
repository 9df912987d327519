"""Extrinsic calibration of one sensor against the reference, from the people both of them see.

A ``Calibration`` collects co-observations: the same person's joints at the same instant, as the
reference sensor saw them (``ref``, its camera space) and as this sensor saw them (``obs``, its
own camera space), with a mask of the joints both tracked. ``solve`` estimates the rigid pose
``x_ref = R x_obs + t`` (docs/fusion.md):

1. **RANSAC over frames.** Each hypothesis is the weighted Kabsch fit of one co-observed frame
   (25 joints of one pose pin a rotation down), once with the joints as labelled and once with
   left and right swapped (a Kinect that sees a body from behind labels it as if it faced the
   camera). A hypothesis is scored by its inlier joints over a sample of the frames, each frame
   taking whichever labelling fits it better. Kabsch returns any proper rotation, so a sensor
   turned 180° or mounted upside-down is no special case.
2. **Iteratively reweighted refinement** from the best hypothesis: per frame the better labelling,
   Cauchy weights on the joint residuals, joints beyond ``OUTLIER`` rejected.
3. **Off the clock.** A solve started at ``t`` works on a copy of the co-observations and is
   taken up by the first frame at or after ``t + APPLY_AFTER``; meanwhile it may run in another
   thread (the daemon's ``runner``), so the refinement every 2 s never holds the 60 Hz output
   back, and the result and the instant it counts from are the same either way (``edge clean``
   solves on the spot, ``at_once``).
4. **Moved sensor.** Every new co-observation is checked against the current pose; a residual
   that stays high for ``MOVED_FOR`` seconds means the sensor was moved: the observations from
   before are dropped and the pose is solved again from the new ones alone.

Nothing here knows about clocks or topics: the caller pairs the frames in time (edge.core.fuse)
and keeps the state across restarts with ``export``/``restore``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from functools import cache, partial

import numpy as np
import numpy.typing as npt

from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

MIN_FRAMES = 60  # co-observed frames before a pose is used (3 s at 20 Hz)
MIN_JOINTS = 6  # co-tracked joints for a frame to count
MAX_FRAMES = 1200  # newest co-observations kept (a minute at 20 Hz)
HYPOTHESES = 16  # RANSAC frames tried (× 2 labellings)
SCORE_FRAMES = 120  # frames a hypothesis is scored on
FIT_FRAMES = 300  # frames the refinement uses
INLIER = 0.10  # m: a joint this close under a hypothesis is an inlier
OUTLIER = 0.25  # m: the refinement ignores a joint further off
SCALE = 0.04  # m: Cauchy scale of the refinement
GOOD = 0.08  # m: a pose whose median residual is below this is "ok"
SOLVE_EVERY = 1.0  # s between solves while converging
REFINE_EVERY = 2.0  # s between refinements once ok
MOVED_RESIDUAL = 0.12  # m: a frame residual above this (and 3× the pose's) is suspect
MOVED_FOR = 2.0  # s of suspect frames that mean the sensor was moved
SMOOTH = 0.5  # s: time constant of the running frame residual
# how much each joint group counts in the fit: the trunk is where two views agree best, hands
# and feet glitch and flicker most
GROUP_WEIGHT = {"torso": 1.0, "head": 1.0, "arm": 0.6, "hand": 0.2, "leg": 0.6, "foot": 0.3}
MAX_LAG = 0.25  # s: the largest time lag between two sensors' frames that is estimated
APPLY_AFTER = 0.5  # s: a solve started at t is taken up at the first frame at or after t + this


def median(v: Array) -> float:
    """``np.median`` of a short 1-D array, without its general machinery (the same value)."""
    s = np.sort(v)
    m = len(s) // 2
    return float(s[m]) if len(s) % 2 else float((s[m - 1] + s[m]) / 2.0)


Runner = Callable[[Callable[[], "Calibration"]], "Future[Calibration]"]


def at_once(fn: Callable[[], Calibration]) -> Future[Calibration]:
    """The runner that solves on the spot (``edge clean``; the daemon passes a thread's)."""
    done: Future[Calibration] = Future()
    done.set_result(fn())
    return done


def _solved(snap: Calibration, now: float) -> Calibration:
    snap.solve(now)
    return snap


@cache
def mirror_index(topo: Topology) -> npt.NDArray[np.intp]:
    """(J,) joint index with Left and Right swapped (joints without a side map to themselves)."""
    index = topo.index
    out = []
    for name in topo.joints:
        other = name.replace("Left", "\0").replace("Right", "Left").replace("\0", "Right")
        out.append(index.get(other, index[name]))
    return np.array(out, dtype=np.intp)


def kabsch(p: Array, q: Array, w: Array) -> tuple[Array, Array]:
    """The proper rigid motion (R, t) minimising Σ w |R p + t − q|² for points (n,3)."""
    ws = float(w.sum())
    if ws <= 0.0:
        return np.eye(3), np.zeros(3)
    pc = (w[:, None] * p).sum(axis=0) / ws
    qc = (w[:, None] * q).sum(axis=0) / ws
    h = (p - pc).T @ ((q - qc) * w[:, None])
    u, _s, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    r: Array = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, qc - r @ pc


def angle_deg(r: Array) -> float:
    """The angle of rotation ``r`` (3,3), degrees."""
    c = (float(np.trace(r)) - 1.0) / 2.0
    return math.degrees(math.acos(min(max(c, -1.0), 1.0)))


@dataclass
class Pose:
    """``x_ref = rotation @ x + translation``."""

    rotation: Array
    translation: Array

    def apply(self, xyz: Array) -> Array:
        out: Array = xyz @ self.rotation.T + self.translation
        return out


class Calibration:
    """One sensor's pose in the reference camera space, estimated and kept up to date.

    ``state``: ``searching`` (too few co-observations), ``ok`` (a pose to fuse with), ``moved``
    (the pose stopped fitting: solving again from new co-observations only), ``restored`` (read
    back from a saved state, used until the first solve confirms or replaces it).
    """

    def __init__(self, topo: Topology, seed: int = 0, capacity: int = MAX_FRAMES,
                 runner: Runner | None = None, apply_after: float = APPLY_AFTER) -> None:
        J = topo.n_joints
        self.runner = runner or at_once
        self.apply_after = apply_after  # 0: a solve is taken up as soon as it is done
        # a solve under way: (taken up from this instant, the epoch it began in, its result)
        self.pending: tuple[float, int, Future[Calibration]] | None = None
        self.epoch = 0  # counts what makes a solve under way stale (a move, a new pose)
        self.cap = capacity
        self.mirror = mirror_index(topo)
        self.weight = np.array([GROUP_WEIGHT.get(g, 0.5) for g in topo.group])
        self.seed = seed
        self.ref = np.zeros((capacity, J, 3))
        self.obs = np.zeros((capacity, J, 3))
        self.vel = np.zeros((capacity, J, 3))  # this sensor's joint velocities, m/s
        self.mask = np.zeros((capacity, J), dtype=bool)  # both tracked, as labelled
        self.mask_s = np.zeros((capacity, J), dtype=bool)  # both tracked, swapped
        self.time = np.zeros(capacity)
        self.n = 0  # filled rows
        self.head = 0  # next row to write
        self.pose: Pose | None = None
        self.state = "searching"
        self.residual = math.nan  # m, median joint residual of the inliers
        self.updated = -math.inf  # when the pose was last solved (caller's clock)
        self.solved_at = -math.inf
        self.solves = 0
        self.added = 0
        self.last_added = -math.inf
        self.first_added = -math.inf
        self.running = math.nan  # running frame residual against the pose
        self.running_t = -math.inf
        self.high_since: float | None = None
        self.moves = 0
        self.lag = 0.0  # s: a frame of this sensor stamped t shows the reference's instant t + lag

    # -- input ---------------------------------------------------------------------------
    @property
    def usable(self) -> bool:
        return self.pose is not None and self.state in ("ok", "restored")

    @property
    def suspect(self) -> bool:
        """The newest co-observations stopped fitting the pose (it may have been moved)."""
        return self.high_since is not None

    def add(self, ref: Array, ref_ok: Mask, obs: Array, obs_ok: Mask, now: float,
            vel: Array | None = None) -> None:
        """One co-observation: the same body at one instant, (J,3) each, the tracked masks, and
        this sensor's joint velocities (for the time lag between the two sensors)."""
        both = ref_ok & obs_ok
        swapped = ref_ok & obs_ok[self.mirror]
        self.collect(now)
        if max(np.count_nonzero(both), np.count_nonzero(swapped)) < MIN_JOINTS:
            return
        if self.pose is not None:
            self._watch(ref, obs, both, swapped, now)
        k = self.head
        self.ref[k], self.obs[k], self.mask[k], self.mask_s[k] = ref, obs, both, swapped
        self.vel[k] = 0.0 if vel is None else vel
        self.time[k] = now
        self.head = (k + 1) % self.cap
        self.n = min(self.n + 1, self.cap)
        if not self.added:
            self.first_added = now
        self.added += 1
        self.last_added = now
        due = REFINE_EVERY if self.state == "ok" else SOLVE_EVERY
        waiting = self.suspect and self.state != "moved"  # moved or not: let _watch decide
        if (self.n >= MIN_FRAMES and now - self.solved_at >= due and not waiting
                and self.pending is None):
            self._start(now)

    def _start(self, now: float) -> None:
        """Solve on a copy of the co-observations, by the runner; ``collect`` takes it up."""
        snap = copy.copy(self)
        n = self.n
        snap.ref, snap.obs, snap.vel = self.ref[:n].copy(), self.obs[:n].copy(), self.vel[:n].copy()
        snap.mask, snap.mask_s = self.mask[:n].copy(), self.mask_s[:n].copy()
        snap.pending = None
        self.solved_at = now
        self.solves += 1
        self.pending = (now + self.apply_after, self.epoch,
                        self.runner(partial(_solved, snap, now)))
        if self.apply_after <= 0.0:
            self.collect(now)

    def collect(self, now: float) -> None:
        """Take up the solve under way once its instant has come (waiting for it if it has not
        finished by then); dropped when the sensor was moved or given a pose meanwhile."""
        if self.pending is not None and self.pending[1] != self.epoch:
            self.pending = None  # stale: its result is never looked at
        if self.pending is None or now < self.pending[0]:
            return
        snap = self.pending[2].result()
        self.pending = None
        self.lag = snap.lag
        if snap.pose is not self.pose:
            self.pose, self.residual, self.state = snap.pose, snap.residual, snap.state
            self.updated = now
            self.high_since = None
            self.running = math.nan

    def frame_residual(self, ref: Array, obs: Array, both: Mask, swapped: Mask) -> float:
        """Median joint distance of one co-observation under the pose (the better labelling)."""
        if self.pose is None:
            return math.nan
        pred = self.pose.apply(obs)
        off = np.array([pred, pred[self.mirror]]) - ref  # as labelled, and swapped
        d, ds = np.sqrt(np.einsum("...i,...i->...", off, off))
        a = median(d[both]) if np.count_nonzero(both) else math.inf
        b = median(ds[swapped]) if np.count_nonzero(swapped) else math.inf
        return min(a, b)

    def _watch(self, ref: Array, obs: Array, both: Mask, swapped: Mask, now: float) -> None:
        r = self.frame_residual(ref, obs, both, swapped)
        if not math.isfinite(r):
            return
        if not math.isfinite(self.running) or now - self.running_t > 5 * SMOOTH:
            self.running = r
        else:
            g = 1.0 - math.exp(-max(now - self.running_t, 0.0) / SMOOTH)
            self.running += g * (r - self.running)
        self.running_t = now
        limit = max(MOVED_RESIDUAL, 3.0 * (self.residual if math.isfinite(self.residual) else 0))
        if self.running <= limit:
            self.high_since = None
            return
        if self.high_since is None:
            self.high_since = now
        if self.state != "moved" and now - self.high_since >= MOVED_FOR:
            # moved: forget what was seen before the residual rose, solve from the rest
            keep = self.time[: self.n] >= self.high_since
            self._keep(keep)
            self.state = "moved"
            self.moves += 1
            self.epoch += 1
            self.solved_at = -math.inf

    def _keep(self, keep: Mask) -> None:
        idx = np.flatnonzero(keep)
        order = idx[np.argsort(self.time[idx], kind="stable")]
        m = len(order)
        for arr in (self.ref, self.obs, self.vel, self.mask, self.mask_s, self.time):
            arr[:m] = arr[order]
        self.n, self.head = m, m % self.cap

    def absorb(self, other: Calibration) -> None:
        """Take ``other``'s co-observations (the newest that fit) and its pose."""
        idx = np.argsort(other.time[: other.n], kind="stable")[-self.cap:]
        m = len(idx)
        for mine, theirs in ((self.ref, other.ref), (self.obs, other.obs), (self.vel, other.vel),
                             (self.mask, other.mask), (self.mask_s, other.mask_s),
                             (self.time, other.time)):
            mine[:m] = theirs[idx]
        self.n, self.head = m, m % self.cap
        self.pose, self.state, self.residual = other.pose, other.state, other.residual
        self.updated, self.solved_at, self.lag = other.updated, other.solved_at, other.lag
        self.added, self.last_added = other.added, other.last_added
        self.epoch += 1

    # -- solving -------------------------------------------------------------------------
    def _rows(self, count: int) -> npt.NDArray[np.intp]:
        """At most ``count`` filled rows, evenly spread over the buffer."""
        if self.n <= count:
            return np.arange(self.n)
        return np.unique(np.linspace(0, self.n - 1, count).round().astype(np.intp))

    def _distances(self, pose: Pose, rows: npt.NDArray[np.intp], lag: float = 0.0
                   ) -> tuple[Array, Array]:
        """(K,J) joint distances as labelled and swapped (inf where not co-tracked)."""
        pred = pose.apply(self.obs[rows] - lag * self.vel[rows])
        ref = self.ref[rows]
        d = np.linalg.norm(pred - ref, axis=-1)
        ds = np.linalg.norm(pred[:, self.mirror] - ref, axis=-1)
        return np.where(self.mask[rows], d, np.inf), np.where(self.mask_s[rows], ds, np.inf)

    def _score(self, pose: Pose, rows: npt.NDArray[np.intp]) -> int:
        d, ds = self._distances(pose, rows)
        return int(np.maximum((d < INLIER).sum(axis=1), (ds < INLIER).sum(axis=1)).sum())

    def _fit_frame(self, k: int, swap: bool) -> Pose:
        obs = self.obs[k][self.mirror] if swap else self.obs[k]
        m = self.mask_s[k] if swap else self.mask[k]
        r, t = kabsch(obs[m], self.ref[k][m], np.ones(int(m.sum())))
        return Pose(r, t)

    def _refine(self, pose: Pose, rows: npt.NDArray[np.intp], rounds: int = 4
                ) -> tuple[Pose, float, int]:
        residual, used = math.nan, 0
        lag = self.lag
        for _ in range(rounds):
            d, ds = self._distances(pose, rows, lag)
            # per frame, the labelling with more inliers (then the smaller median)
            n_d, n_s = (d < INLIER).sum(axis=1), (ds < INLIER).sum(axis=1)
            swap = n_s > n_d
            dist = np.where(swap[:, None], ds, d)
            obs = np.where(swap[:, None, None], self.obs[rows][:, self.mirror], self.obs[rows])
            vel = np.where(swap[:, None, None], self.vel[rows][:, self.mirror], self.vel[rows])
            ok = dist < OUTLIER
            if int(ok.sum()) < MIN_JOINTS:
                break
            robust = 1.0 / (1.0 + (dist[ok] / SCALE) ** 2)
            w = np.broadcast_to(self.weight, dist.shape)[ok] * robust
            r, t = kabsch(obs[ok] - lag * vel[ok], self.ref[rows][ok], w)
            pose = Pose(r, t)
            residual, used = float(np.median(dist[ok])), int(ok.sum())
            # the lag: x_ref ≈ R (x − lag v) + t, least squares in lag given R, t (every joint
            # counts: the moving ones, hands and feet often, tell the lag)
            rv = vel[ok] @ r.T
            res = pose.apply(obs[ok]) - self.ref[rows][ok]
            den = float((robust * (rv * rv).sum(-1)).sum())
            if den > 1e-3 * len(w):  # enough motion to tell
                lag = min(max(float((robust * (res * rv).sum(-1)).sum()) / den, -MAX_LAG),
                          MAX_LAG)
        self.lag = lag
        d, ds = self._distances(pose, rows, lag)
        best = np.minimum(d, ds)
        fine = best < OUTLIER
        if fine.any():
            residual, used = float(np.median(best[fine])), int(fine.sum())
        return pose, residual, used

    def solve(self, now: float) -> None:
        """Estimate the pose from the kept co-observations (RANSAC, then reweighted Kabsch)."""
        self.solved_at = now
        if self.n < MIN_FRAMES:
            return
        rng = np.random.default_rng((self.seed, self.solves))
        self.solves += 1
        score_rows = self._rows(SCORE_FRAMES)
        candidates: list[Pose] = []
        if self.pose is not None and self.state != "moved":
            candidates.append(self.pose)
        full = np.flatnonzero(np.maximum(self.mask[: self.n].sum(1),
                                         self.mask_s[: self.n].sum(1)) >= MIN_JOINTS)
        tries = HYPOTHESES if self.state != "ok" else HYPOTHESES // 4
        for k in rng.choice(full, size=min(tries, len(full)), replace=False).tolist():
            for swap in (False, True):
                m = self.mask_s[k] if swap else self.mask[k]
                if int(m.sum()) >= MIN_JOINTS:
                    candidates.append(self._fit_frame(int(k), swap))
        if not candidates:
            return
        scores = [self._score(p, score_rows) for p in candidates]
        best = candidates[int(np.argmax(scores))]
        pose, residual, used = self._refine(best, self._rows(FIT_FRAMES))
        if used < MIN_JOINTS * 4:
            return
        self.pose, self.residual, self.updated = pose, residual, now
        self.state = "ok" if residual < GOOD else "searching"
        self.high_since = None
        self.running = math.nan

    # -- persistence ---------------------------------------------------------------------
    def export(self, now: float) -> dict[str, object]:
        """The state as plain data: state, pose, residual (m), age (s), frames, moves."""
        out: dict[str, object] = {
            "state": self.state,
            "residual": None if not math.isfinite(self.residual) else round(self.residual, 5),
            "age": None if not math.isfinite(self.updated) else round(now - self.updated, 3),
            "frames": self.n,
            "moves": self.moves,
            "lag_ms": round(1e3 * self.lag, 1),
        }
        if self.pose is not None:
            out["rotation"] = [[round(float(v), 7) for v in row] for row in self.pose.rotation]
            out["translation"] = [round(float(v), 5) for v in self.pose.translation]
        return out

    def restore(self, data: dict[str, object], now: float) -> None:
        """Take back a pose from ``export`` (ValueError when it is not a rigid pose)."""
        rot = np.array(data.get("rotation"), dtype=np.float64)
        tr = np.array(data.get("translation"), dtype=np.float64)
        if rot.shape != (3, 3) or tr.shape != (3,) or not np.isfinite(rot).all() or not (
                np.isfinite(tr).all()):
            raise ValueError("calibration needs a 3×3 rotation and a 3-vector translation")
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-4) or np.linalg.det(rot) < 0:
            raise ValueError("calibration rotation is not a proper rotation")
        self.pose = Pose(rot, tr)
        self.epoch += 1
        res = data.get("residual")
        self.residual = float(res) if isinstance(res, (int, float)) else math.nan
        age = data.get("age")
        self.updated = now - (float(age) if isinstance(age, (int, float)) else 0.0)
        self.state = "restored"
