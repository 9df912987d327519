"""One sensor's correction pipeline: frame in → correct → smooth → resample → frame out.

``SensorPipeline.push(frame, arrival)`` takes a parsed raw frame and the time it arrived (s, on
the receiver's clock); ``tick(now)`` returns the corrected frame for that instant, predicted
forward from the newest measurements. The daemon calls ``tick`` from a monotonic 60 Hz clock; the
offline ``edge clean`` calls it on the same grid of recorded arrival times, so both produce the
same frames. State is held per body *slot* (up to ``max_bodies``) in arrays, so every step runs
over all joints and bodies at once.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from edge import config, correct, smooth
from edge.frame import E, F, I, N, T, Body, Frame
from edge.topology import Topology

Array = npt.NDArray[np.float64]

CLOCK_JUMP = 2.0  # s: a sensor clock stepping further than this resets the filters

Selector = slice | npt.NDArray[np.intp]


def _selector(rows: npt.NDArray[np.intp]) -> Selector:
    """Slot rows as a slice when they are contiguous (views instead of copies), else as is."""
    first = int(rows[0])
    if len(rows) == 1 or (np.diff(rows) == 1).all():
        return slice(first, first + len(rows))
    return rows


class SensorPipeline:
    """The live state of one sensor: its body slots, bone statistics and Kalman bank."""

    def __init__(self, cfg: config.Pipeline, topo: Topology) -> None:
        self.topo = topo
        self.cfg = cfg
        self.out_seq = 0
        self.last_src = -1
        self.last_t: float | None = None
        self.offset: float | None = None  # arrival − capture, the smallest delay seen (s)
        self.pending_lost: list[str] = []
        self._allocate()
        self.configure(cfg)

    # -- configuration -------------------------------------------------------------------
    def _allocate(self) -> None:
        S, J, B, W = self.cfg.max_bodies, self.topo.n_joints, self.topo.n_bones, self.cfg.window
        self.ids: list[str | None] = [None] * S
        self.bank = smooth.KalmanBank(S, J)
        self.tf = np.zeros(S)  # time of the newest measurement in each slot (sensor clock)
        self.arrived = np.zeros(S)  # its arrival time (receiver clock)
        self.state = np.zeros((S, J), dtype=np.int8)
        self.fresh = np.ones(S, dtype=bool)  # filter must be started by the next measurement
        self.rejects = np.zeros((S, J), dtype=np.int32)
        # paper: moving window of accepted lengths; edge: learned length and its sample count
        self.ring = np.zeros((S, B, W))
        self.count = np.zeros((S, B), dtype=np.int64)
        self.length = np.zeros((S, B))
        self.seen = np.zeros((S, B))
        self.last_dir = np.zeros((S, B, 3))
        self.body_dir = np.zeros((S, B, 3))
        self.known = np.zeros((S, B), dtype=bool)
        self.rot = np.broadcast_to(np.eye(3), (S, 3, 3)).copy()

    def configure(self, cfg: config.Pipeline) -> None:
        """Apply new parameters live; state survives unless the slot or window size changed."""
        resize = (cfg.max_bodies, cfg.window) != (self.cfg.max_bodies, self.cfg.window)
        self.cfg = cfg
        if resize:
            self.pending_lost += [i for i in self.ids if i is not None]
            self._allocate()
        factor = {g: getattr(cfg, f"{g}_noise") for g in ("torso", "head", "arm", "hand", "leg",
                                                          "foot")}
        self.q = cfg.process_noise * np.array([factor[g] for g in self.topo.group])
        noise = np.zeros(5)  # measurement σ by corrected state code, m
        noise[[T, F]] = cfg.noise_tracked
        noise[I] = cfg.noise_inferred
        noise[[E, N]] = cfg.noise_estimated
        self.noise2 = noise * noise
        self.edge = cfg.method == "edge"
        self.gate2 = 3.0 * cfg.gate**2  # d² is χ² with 3 dof: gate σ per axis
        self.alpha = 1.0 - 0.5 ** ((1.0 / 30.0) / cfg.bone_halflife)

    @property
    def active(self) -> int:
        return sum(i is not None for i in self.ids)

    # -- input ---------------------------------------------------------------------------
    def push(self, frame: Frame, arrival: float) -> str | None:
        """Take one raw frame; returns a drop reason (``duplicate``, ``stale``) or None."""
        if self.last_t is not None:
            step = frame.t - self.last_t
            if abs(step) > CLOCK_JUMP:
                self.fresh[:] = True  # the sensor clock jumped: start every filter again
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
        rows, xyz, st = [], [], []
        for body in frame.bodies:
            if body.xyz is None or body.state is None:
                self._release(body.id, announce=True)
                continue
            row = self._slot(body.id, arrival, taken=rows)
            rows.append(row)
            xyz.append(body.xyz)
            st.append(body.state)
        if rows:
            one = len(rows) == 1
            self._measure(np.array(rows, dtype=np.intp),
                          xyz[0][None] if one else np.stack(xyz),
                          st[0][None] if one else np.stack(st), frame.t, arrival)
        return None

    def _slot(self, body_id: str, arrival: float, taken: list[int]) -> int:
        if body_id in self.ids:
            return self.ids.index(body_id)
        if None not in self.ids:  # full: the longest-silent body not in this frame makes room
            order = np.argsort(self.arrived)
            old = next(int(r) for r in order if int(r) not in taken)
            self._release(self.ids[old], announce=True)
        row = self.ids.index(None)
        self.ids[row] = body_id
        self.fresh[row] = True
        self.count[row] = 0
        self.seen[row] = 0
        self.known[row] = False
        self.rejects[row] = 0
        self.rot[row] = np.eye(3)
        self.arrived[row] = arrival
        return row

    def _release(self, body_id: str | None, announce: bool) -> None:
        if body_id is not None and body_id in self.ids:
            self.ids[self.ids.index(body_id)] = None
            if announce:
                self.pending_lost.append(body_id)

    def _measure(self, rows: npt.NDArray[np.intp], xyz: Array, st: npt.NDArray[np.int8],
                 t: float, arrival: float) -> None:
        topo = self.topo
        sel = _selector(rows)
        tracked = st == T
        bones = correct.bone_vectors(xyz, topo)
        length = correct.lengths(bones)
        both = tracked[:, topo.child_sel] & np.take(tracked, topo.bone_parent, axis=1)
        out = st.copy()
        if self.edge:
            bones, fitted, hidden = self._correct_edge(sel, xyz, st, bones, length, both)
        else:
            bones, fitted, hidden = self._correct_paper(rows, bones, length, both, tracked)
        child = topo.child_sel
        sub = out[:, child]
        sub[fitted & (sub != N)] = F
        sub[hidden] = E
        if not isinstance(child, slice):  # a slice is a view: already written
            out[:, child] = sub
        root = xyz[:, topo.root]
        z = correct.assemble(root, bones, topo)
        self._filter(rows, sel, z, out, t)
        self.arrived[sel] = arrival

    def _correct_paper(self, rows: npt.NDArray[np.intp], bones: Array, length: Array,
                       both: npt.NDArray[np.bool_], tracked: npt.NDArray[np.bool_]
                       ) -> tuple[Array, npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """Paper §3.2–3.3: moving-average fit of tracked bones, estimate of the others."""
        topo, W = self.topo, self.cfg.window
        count = self.count[rows]
        n = np.minimum(count, W)
        mean = self.ring[rows].sum(axis=-1) / np.maximum(n, 1)
        accept, fit = correct.average_fit(length, mean, n, W, self.cfg.tolerance)
        accept &= both
        fit &= both
        k, b = np.nonzero(accept)
        self.ring[rows[k], b, count[k, b] % W] = length[k, b]  # drop the oldest, append
        self.count[rows[k], b] += 1
        bones = np.where(fit[..., None], correct.scale_to(bones, length, mean), bones)
        d = correct.unit(bones)
        self.last_dir[rows] = np.where(both[..., None], d, self.last_dir[rows])
        self.known[rows] |= both
        has = (self.count[rows] > 0) & self.known[rows]
        hidden = ~tracked[:, topo.bone_child] & has
        mean = self.ring[rows].sum(axis=-1) / np.maximum(np.minimum(self.count[rows], W), 1)
        bones = correct.estimate_paper(bones, hidden, mean, self.last_dir[rows], topo)
        return bones, fit, hidden

    def _correct_edge(self, rows: Selector, xyz: Array, st: npt.NDArray[np.int8],
                      bones: Array, length: Array, both: npt.NDArray[np.bool_]
                      ) -> tuple[Array, npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """edge: learned per-person bone lengths held to ±bone_tolerance, body-frame estimates."""
        topo, cfg = self.topo, self.cfg
        L, n = self.length[rows], self.seen[rows]  # views when rows is a slice
        # learn: running mean for the first samples, then an exponential average whose
        # half-life is bone_halflife at 30 Hz; far-off samples (>20 %) are not learned from
        dev = length - L
        learn = both & ((n < 1) | (np.abs(dev) < 0.2 * L))
        alpha = np.maximum(1.0 / (n + 1.0), self.alpha) * learn
        L = L + alpha * dev  # L ← L + α (l − L)
        n = n + learn
        self.length[rows], self.seen[rows] = L, n
        has = n > 0
        tol = cfg.bone_tolerance
        target = np.minimum(np.maximum(length, L * (1.0 - tol)), L * (1.0 + tol))
        measured = st[:, topo.child_sel] != N
        fit = has & measured & (target != length)
        direction = bones / np.maximum(length, 1e-9)[..., None]
        bones = np.where(fit[..., None], direction * target[..., None], bones)
        rot, ok = correct.body_frame(xyz, topo)
        ok &= correct.frame_ok(st, topo, T)
        if not ok.all():
            rot = np.where(ok[:, None, None], rot, self.rot[rows])
        self.rot[rows] = rot
        body_dir = np.where(both[..., None], np.matmul(direction, rot), self.body_dir[rows])
        self.body_dir[rows] = body_dir  # u = Rᵀ d (row form), kept where observed
        known = self.known[rows] | both
        self.known[rows] = known
        hidden = ~measured & known & has
        if hidden.any():
            bones = correct.estimate_edge(bones, hidden, L, body_dir, rot, known)
        return bones, fit & ~hidden, hidden

    def _filter(self, rows: npt.NDArray[np.intp], sel: Selector, z: Array,
                out: npt.NDArray[np.int8], t: float) -> None:
        cfg, bank = self.cfg, self.bank
        zr = z[:, self.topo.root, 2:3]  # the body's depth, (K,1) m
        # Kinect depth noise grows with distance²: σ² scales as (z/2.5 m)², within [0.5, 4]
        r2 = self.noise2[out] * np.minimum(np.maximum(zr * zr * (1.0 / 6.25), 0.5), 4.0)
        new = self.fresh[sel]
        if new.any():  # rare: a body just appeared, or the clock jumped
            bank.start(rows[new], z[new], r2[new])
            self.fresh[rows[new]] = False
            self.rejects[rows[new]] = 0
            if new.all():
                self.tf[sel] = t
                self.state[sel] = out
                return
            old = ~new
            sel, z, r2, part = rows[old], z[old], r2[old], out[old]
        else:
            part = out
        dt = np.maximum(t - self.tf[sel], 1e-4)
        q = self.q
        if self.edge and cfg.adapt_speed > 0:
            v = bank.v[sel]
            q = q * (1.0 + (v * v).sum(axis=-1) * (1.0 / cfg.adapt_speed**2))
        bank.predict(sel, dt, q)
        y, S, d2 = bank.innovation(sel, z, r2)
        if self.edge and cfg.gate > 0:
            rej = self.rejects[sel]
            reject = (d2 > self.gate2) & (rej < cfg.gate_reset)
            rej += 1
            rej *= reject  # consecutive rejections: +1 when rejected, else back to 0
            self.rejects[sel] = rej
            np.copyto(part, E, where=reject)
            bank.update(sel, y, S, ~reject)
        else:
            bank.update(sel, y, S, None)
        if part is not out:
            out[~new] = part
        self.tf[rows] = t
        self.state[rows] = out

    # -- output --------------------------------------------------------------------------
    def tick(self, now: float) -> Frame | None:
        """The corrected frame for receiver time ``now``, or None when there is nothing to send."""
        cfg, topo = self.cfg, self.topo
        for row, body_id in enumerate(self.ids):
            if body_id is not None and now - self.arrived[row] > cfg.timeout:
                self._release(body_id, announce=True)
        rows = np.array([r for r, i in enumerate(self.ids) if i is not None], dtype=np.intp)
        if not len(rows) and not self.pending_lost:
            return None
        bodies: list[Body] = []
        t_out = self.last_t or 0.0
        if len(rows):
            target = now - (self.offset or 0.0) + cfg.lead  # the instant on the sensor clock
            h = np.clip(target - self.tf[rows], 0.0, cfg.max_predict)
            pos = self.bank.extrapolate(rows, h)
            if self.edge:
                pos = self._hold_lengths(rows, pos)
            t_out = float(np.max(self.tf[rows] + h))
            bodies = [Body(self.ids[r] or "", pos[k], self.state[r].copy())
                      for k, r in enumerate(rows.tolist())]
        bodies += [Body(i) for i in self.pending_lost]
        self.pending_lost = []
        extra = {"src": str(self.last_src)}
        if topo.name != "kinect_v2":
            extra["topo"] = topo.name
        self.out_seq += 1
        return Frame(self.out_seq, t_out, tuple(bodies), extra)

    def _hold_lengths(self, rows: npt.NDArray[np.intp], pos: Array) -> Array:
        """Hold every learned bone within ±bone_tolerance of its length, root to leaves."""
        topo, tol = self.topo, self.cfg.bone_tolerance
        bones = correct.bone_vectors(pos, topo)
        length = correct.lengths(bones)
        L = self.length[rows]
        target = np.where(self.seen[rows] > 0, np.clip(length, L * (1 - tol), L * (1 + tol)),
                          length)
        bones = correct.scale_to(bones, length, target)
        return correct.assemble(pos[:, topo.root], bones, topo)
