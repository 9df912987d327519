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

HIDE = 0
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
        # edge: the shown pose blends each correction in (offset (S,J,3) and when it was made)
        self.blend_x = np.zeros((S, J, 3))
        self.blend_t = np.zeros(S)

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
        self.tables = correct.tables(self.topo)

    @property
    def active(self) -> int:
        return sum(i is not None for i in self.ids)

    # -- input ---------------------------------------------------------------------------
    def push(self, frame: Frame, arrival: float) -> str | None:
        """Take one raw frame; returns a drop reason (``duplicate``, ``stale``) or None."""
        if self.last_t is not None:
            step = frame.t - self.last_t
            if abs(step) > CLOCK_JUMP or (step <= 0.0 and not self.active):
                # the sensor clock jumped, or the sensor came back with a new clock after all
                # its bodies had left: start every filter again
                self.fresh[:] = True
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
        self.blend_x[row] = 0.0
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
        if self.edge:
            z, out = self._correct_edge(sel, xyz, st, tracked, bones, length, both)
        else:
            z, out = self._correct_paper(rows, xyz, st, length, both, tracked)
        self._filter(rows, sel, z, out, t, arrival)
        self.arrived[sel] = arrival

    def _correct_paper(self, rows: npt.NDArray[np.intp], xyz: Array, st: npt.NDArray[np.int8],
                       length: Array, both: npt.NDArray[np.bool_],
                       tracked: npt.NDArray[np.bool_]) -> tuple[Array, npt.NDArray[np.int8]]:
        """Paper §3.2–3.3: moving-average fit of tracked joints, estimate of the others."""
        topo, W = self.topo, self.cfg.window
        count = self.count[rows]
        n = np.minimum(count, W)
        mean = self.ring[rows].sum(axis=-1) / np.maximum(n, 1)
        accept, _ = correct.average_fit(length, mean, n, W, self.cfg.tolerance)
        accept &= both
        k, b = np.nonzero(accept)
        self.ring[rows[k], b, count[k, b] % W] = length[k, b]  # drop the oldest, append
        self.count[rows[k], b] += 1
        d = correct.unit(correct.bone_vectors(xyz, topo))
        self.last_dir[rows] = np.where(both[..., None], d, self.last_dir[rows])
        self.known[rows] |= both
        count = self.count[rows]
        has = (count > 0) & self.known[rows]
        mean = self.ring[rows].sum(axis=-1) / np.maximum(np.minimum(count, W), 1)
        z, fit, hidden = correct.paper_positions(xyz, tracked, mean, has, count >= W,
                                                 self.last_dir[rows], self.cfg.tolerance, topo)
        out = st.copy()
        sub = out[:, topo.bone_child]
        sub[fit] = F
        sub[hidden] = E
        out[:, topo.bone_child] = sub
        return z, out

    def _correct_edge(self, rows: Selector, xyz: Array, st: npt.NDArray[np.int8],
                      tracked: npt.NDArray[np.bool_], bones: Array, length: Array,
                      both: npt.NDArray[np.bool_]) -> tuple[Array, npt.NDArray[np.int8]]:
        """edge: learn each person's bone lengths; rebuild hidden joints from the last observed
        direction of each hidden bone in the body frame, hung off the nearest seen ancestor."""
        tb, cfg = self.tables, self.cfg
        L, n = correct.learn_lengths(self.length[rows], self.seen[rows], length, both,
                                     self.alpha, cfg.bone_samples)
        self.length[rows], self.seen[rows] = L, n
        direction = bones / np.maximum(length, 1e-9)[..., None]
        body_dir = self.body_dir[rows]
        known = self.known[rows]
        rot = correct.body_axes(xyz, tracked, body_dir[:, tb.hips], known[:, tb.hips],
                                self.rot[rows], self.topo)
        self.rot[rows] = rot
        body_dir = np.where(both[..., None], np.matmul(direction, rot), body_dir)
        self.body_dir[rows] = body_dir  # u = Rᵀ d (row form), kept where observed
        known = known | both
        self.known[rows] = known
        out = st.copy()
        has = n > 0
        # fitted (F): a tracked bone whose measured length is off by more than the tolerance
        sub = out[:, tb.child]
        off = has & tracked[:, tb.child] & (np.abs(length - L) > cfg.bone_tolerance * L)
        sub[off] = F
        hidden = np.zeros(st.shape, dtype=bool)
        hidden[:, tb.child] = (st[:, tb.child] <= HIDE) & known & has
        if hidden.any():
            est = np.matmul(body_dir, np.swapaxes(rot, -1, -2)) * L[..., None]  # d = R u
            xyz = correct.rebuild_hidden(xyz, hidden, est, tb)
            sub[hidden[:, tb.child]] = E
        out[:, tb.child] = sub
        return xyz, out

    def _filter(self, rows: npt.NDArray[np.intp], sel: Selector, z: Array,
                out: npt.NDArray[np.int8], t: float, arrival: float) -> None:
        cfg, bank = self.cfg, self.bank
        zr = z[:, self.topo.root, 2:3]  # the body's depth, (K,1) m
        # Kinect depth noise grows with distance²: σ² scales as (z/2.5 m)², within [0.5, 4]
        r2 = self.noise2[out] * np.minimum(np.maximum(zr * zr * (1.0 / 6.25), 0.5), 4.0)
        new = self.fresh[sel]
        if new.any():  # rare: a body just appeared, or the clock jumped
            bank.start(rows[new], z[new], r2[new])
            self.fresh[rows[new]] = False
            self.rejects[rows[new]] = 0
            self.blend_x[rows[new]] = 0.0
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
        use = None
        if self.edge and cfg.gate > 0:
            rej = self.rejects[sel]
            reject = (d2 > self.gate2) & (rej < cfg.gate_reset)
            rej += 1
            rej *= reject  # consecutive rejections: +1 when rejected, else back to 0
            self.rejects[sel] = rej
            np.copyto(part, E, where=reject)
            use = ~reject
        if self.edge and cfg.blend > 0:
            x0, v0 = bank.x[sel].copy(), bank.v[sel].copy()
            bank.update(sel, y, S, use)
            # the shown pose would jump by Δ = Δx + Δv h at the next tick: blend it in instead
            h = arrival - (self.offset or 0.0) + cfg.lead - t
            h = min(max(h, 0.0), cfg.max_predict)
            age = arrival - self.blend_t[sel]
            keep = np.exp(-np.maximum(age, 0.0) / cfg.blend)[:, None, None]
            self.blend_x[sel] = self.blend_x[sel] * keep - (bank.x[sel] - x0) - (
                bank.v[sel] - v0) * h
            self.blend_t[sel] = arrival
        else:
            bank.update(sel, y, S, use)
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
                if cfg.blend > 0:
                    keep = np.exp(-np.maximum(now - self.blend_t[rows], 0.0) / cfg.blend)
                    pos += self.blend_x[rows] * keep[:, None, None]
                pos, _ = correct.hold_lengths(pos, self.length[rows], self.seen[rows] > 0,
                                              cfg.bone_tolerance, self.tables)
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
