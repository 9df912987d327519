"""One sensor's correction pipeline: frame in → correct → smooth → resample → frame out.

``SensorPipeline.push(frame, arrival)`` takes a parsed raw frame and the time it arrived (s, on
the receiver's clock); ``tick(now)`` returns the corrected frame for that instant, predicted
forward from the newest measurements. The daemon calls ``tick`` from a monotonic 60 Hz clock; the
offline ``edge clean`` calls it on the same grid of recorded arrival times, so both produce the
same frames. State is held per body *slot* (up to ``max_bodies``) in arrays, so every step runs
over all joints and bodies at once.

Two methods share the slots, the Kalman bank and the output:

* ``paper``: the published method (moving-average fit, Algorithm 2 estimates, a Kalman filter
  per joint with one process noise), as a baseline.
* ``edge``: bone lengths learned per person and held tight on the output, hidden joints hung
  off their nearest seen ancestor along the last seen direction of each bone (turned with the
  body and with the swing of the anchor bone), innovation gating, speed-adaptive process noise
  per joint group, prediction through the network delay, and corrections blended into the
  shown pose instead of jumping (docs/quality.md measures each against the baselines).

The per-frame cost is a budget (one body: 100 µs per push, 50 µs per tick on the appliance),
so the edge path counts its numpy calls: one-body frames address their slot by a slice (views),
the body frame is plain floats, and steps that have nothing to do are skipped.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import correct, smooth
from edge.core.frame import MAX_BODIES, Body, E, F, Frame, I, N, T
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

CLOCK_JUMP = 2.0  # s: a sensor clock stepping further than this resets the filters
TRUST = 3.0  # edge: a twin lends its length once it has this many samples
FAST = True  # use _measure_one and _pose_one when they apply (a test compares them off)
MIN_BONE = 0.01  # m: a shorter measured bone is two joints bunched up, not a sample
# m: the longest a bone can be, by the group of its child joint (a thigh is about 0.45, a
# Kinect hand bone under 0.1): a longer one is a glitch, and a bone not learned yet is shown
# at most this long
MAX_BONE = {"torso": 0.6, "head": 0.4, "arm": 0.5, "hand": 0.15, "leg": 0.6, "foot": 0.3}
INIT_POS = 0.05  # m: edge's uncertainty of a body's first position
ADAPT_CAP = 3.0  # edge: speed raises the process noise to at most 1 + this many times
OUTLIER = 0.2  # edge: once learned, a length sample pulls by at most this (relative) × rate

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
        self.tables = correct.tables(topo)
        self.max_bone = np.array([MAX_BONE[topo.group[c]] for c in topo.bone_child.tolist()])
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
        # paper: moving window of accepted lengths and last tracked directions
        self.ring = np.zeros((S, B, W))
        self.count = np.zeros((S, B), dtype=np.int64)
        self.last_dir = np.zeros((S, B, 3))
        # edge: learned lengths (samples seen), what the output is held to
        self.length = np.zeros((S, B))
        self.seen = np.zeros((S, B))
        self.first = np.full((S, B, self.cfg.bone_samples), np.inf)  # a bone's first samples
        self.phase = [0] * S  # 2: every bone past bone_samples (the one-body fast path)
        self.hold_lo = np.zeros((S, B))
        self.hold_hi = np.broadcast_to(self.max_bone, (S, B)).copy()
        # edge: body frame, each bone's last seen direction in it (and every bone's direction
        # at that moment, for the swing of an anchor bone), which bones were ever seen
        self.rot = np.broadcast_to(np.eye(3), (S, 3, 3)).copy()
        self.body_dir = np.zeros((S, B, 3))
        self.snap = np.zeros((S, B, B, 3))
        self.known = np.zeros((S, B), dtype=bool)
        self.complete = np.zeros(S, dtype=bool)  # every bone seen with a length
        self.settled = np.zeros(S, dtype=bool)  # one body, learned, complete: _measure_one
        # edge: the correction still being blended into the shown pose, and when it was made
        self.blend_x = np.zeros((S, J, 3))
        self.blend_t = np.zeros(S)
        # edge: the pose last shown and when, for the display speed limit
        self.shown = np.zeros((S, J, 3))
        self.shown_t = np.full(S, -np.inf)
        self.last_out = np.zeros((S, J, 3))  # the positions last shown, after the hold
        self.last_ok = np.zeros(S, dtype=bool)

    def configure(self, cfg: config.Pipeline) -> None:
        """Apply new parameters live; state survives unless the slot or window size changed."""
        resize = (cfg.max_bodies, cfg.window, cfg.bone_samples) != (
            self.cfg.max_bodies, self.cfg.window, self.cfg.bone_samples)
        self.cfg = cfg
        if resize:
            self.pending_lost += [i for i in self.ids if i is not None]
            self._allocate()
        self.edge = cfg.method == "edge"
        if self.edge:  # per joint group; the paper's Kalman filter has one process noise
            factor = {g: getattr(cfg, f"{g}_noise") for g in ("torso", "head", "arm", "hand",
                                                              "leg", "foot")}
            self.q = cfg.process_noise * np.array([factor[g] for g in self.topo.group])
        else:
            self.q = np.full(self.topo.n_joints, cfg.process_noise)
        noise = np.zeros(5)  # measurement σ by corrected state code, m
        noise[[T, F]] = cfg.noise_tracked
        noise[I] = cfg.noise_inferred
        noise[[E, N]] = cfg.noise_estimated
        self.noise2 = noise * noise
        self.q_speed = self.q / max(cfg.adapt_speed, 1e-9) ** 2
        self.q_cap = ADAPT_CAP * self.q
        self.gate2 = max(3.0 * cfg.gate**2, 1e-300)  # d² is χ² with 3 dof: gate σ per axis
        self.alpha = 1.0 - 0.5 ** ((1.0 / 30.0) / cfg.bone_halflife)
        self.complete[:] = False  # the next frame recomputes the held range (new tolerance)
        self.settled[:] = False
        self.fast = self.edge and self.topo.root == 0 and FAST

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
                self.settled[:] = False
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
        for body in frame.bodies:
            if body.xyz is None or body.state is None:
                self._release(body.id, announce=True)
                continue
            row = self._slot(body.id, arrival, taken=rows, here=here)
            rows.append(row)
            xyz.append(body.xyz)
            st.append(body.state)
        if len(rows) == 1 and self.fast and self.settled[rows[0]]:
            self._measure_one(rows[0], xyz[0], st[0], frame.t, arrival)
        elif rows:
            one = len(rows) == 1
            self._measure(np.array(rows, dtype=np.intp),
                          xyz[0][None] if one else np.stack(xyz),
                          st[0][None] if one else np.stack(st), frame.t, arrival)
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
        self.phase[row] = 0
        self.settled[row] = False
        self.fresh[row] = True
        self.count[row] = 0
        self.seen[row] = 0
        self.first[row] = np.inf
        self.known[row] = False
        self.complete[row] = False
        self.hold_lo[row] = 0.0
        self.hold_hi[row] = self.max_bone
        self.rot[row] = np.eye(3)
        self.blend_x[row] = 0.0
        self.shown_t[row] = -np.inf
        self.last_ok[row] = False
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
            z, out = self._correct_edge(rows, sel, xyz, st, bones, length, both)
        else:
            z, out = self._correct_paper(rows, xyz, st, length, both, tracked)
        self._filter(rows, sel, z, out, t, arrival)
        self.arrived[sel] = arrival
        if self.edge and len(rows) == 1:
            r = int(rows[0])
            self.settled[r] = self.phase[r] == 2 and bool(self.complete[r]) and not self.fresh[r]

    def _measure_one(self, r: int, xyz: Array, st: npt.NDArray[np.int8], t: float,
                     arrival: float) -> None:
        """``_measure`` for the common case, written out for speed: edge, one body in slot
        ``r``, every bone learned and seen (``settled``). Plain (J,3)/(B,) views, no masks
        that are known to be full; ``test_pipeline`` checks it matches the general path."""
        tb, cfg, bank = self.tables, self.cfg, self.bank
        sl = slice(r, r + 1)
        parent = tb.parent
        bones = xyz[1:] - xyz[parent]
        length = np.sqrt(np.einsum("bd,bd->b", bones, bones))
        tracked = st == T
        both = tracked[1:] & tracked[parent]
        seen = st > N
        use = seen[1:] & seen[parent]
        use &= (length > MIN_BONE) & (length < self.max_bone)
        # lengths: the slow average, each pull clipped
        L = self.length[r]
        lim = OUTLIER * L
        dev = np.minimum(np.maximum(length - L, -lim), lim)
        dev *= self.alpha * use
        L += dev
        tol = cfg.bone_tolerance
        np.multiply(L, 1.0 - tol, out=self.hold_lo[r])
        np.multiply(L, 1.0 + tol, out=self.hold_hi[r])
        # the body frame and the directions seen
        rot = correct.body_axes_one(xyz, st, self.body_dir[r, tb.hips], self.known[r, tb.hips],
                                    self.rot[sl], self.topo)
        self.rot[r] = rot[0]
        u_now = bones @ rot[0]
        u_now /= np.maximum(length, 1e-9)[:, None]
        body_dir = self.body_dir[r]
        np.copyto(body_dir, u_now, where=both[:, None])
        np.copyto(self.snap[r], u_now[None], where=both[:, None, None])
        # states
        out = st.copy()
        sub = out[1:]
        sub[both & (np.abs(length - L) > cfg.tolerance * L)] = F
        hid = st[1:] == N
        if hid.any():
            xyz = self._estimate(sl, xyz[None], hid[None], u_now[None], body_dir[None],
                                 L[None], rot)[0]
            sub[hid] = E
        # the Kalman filter: predict, soft gate, update, blend the correction in
        zr = float(xyz[0, 2])
        r2 = self.noise2[out] * min(max(zr * zr * (1.0 / 6.25), 0.5), 4.0)
        d = max(t - float(self.tf[r]), 1e-4)
        x, v = bank.x[r], bank.v[r]
        pp, pv, vv = bank.pp[r], bank.pv[r], bank.vv[r]
        q = self.q
        if cfg.adapt_speed > 0:
            q = np.minimum(np.einsum("jd,jd->j", v, v) * self.q_speed, self.q_cap)
            q += self.q
        a = pv * (2.0 * d)  # P = F P Fᵀ + Q
        a += vv * (d * d)
        a += q * (d * d * d / 3.0)
        pp += a
        b = vv * d
        b += q * (0.5 * d * d)
        pv += b
        vv += q * d
        x += v * d  # x = x + v dt
        y = xyz - x
        S = pp + r2
        d2 = np.einsum("jd,jd->j", y, y) / S
        if cfg.gate > 0:
            far = d2 > self.gate2
            if far.any():
                S *= np.maximum(d2 * (1.0 / self.gate2), 1.0)
                np.copyto(out, E, where=d2 > 4.0 * self.gate2)
        inv = 1.0 / S
        k0 = pp * inv  # K = P Hᵀ S⁻¹
        k1 = pv * inv
        x += k0[:, None] * y
        v += k1[:, None] * y
        vv -= k1 * pv  # P = (I − K H) P
        keep = 1.0 - k0
        pv *= keep
        pp *= keep
        if cfg.blend > 0:
            h = min(max(arrival - (self.offset or 0.0) + cfg.lead - t, 0.0), cfg.max_predict)
            blend = self.blend_x[r]
            blend *= math.exp(-max(arrival - float(self.blend_t[r]), 0.0) / cfg.blend)
            k0 += h * k1
            blend -= k0[:, None] * y
            self.blend_t[r] = arrival
        self.tf[r] = t
        self.state[r] = out
        self.arrived[r] = arrival

    def _correct_paper(self, rows: npt.NDArray[np.intp], xyz: Array, st: npt.NDArray[np.int8],
                       length: Array, both: Mask, tracked: Mask
                       ) -> tuple[Array, npt.NDArray[np.int8]]:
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

    def _correct_edge(self, rows: npt.NDArray[np.intp], sel: Selector, xyz: Array,
                      st: npt.NDArray[np.int8], bones: Array, length: Array, both: Mask
                      ) -> tuple[Array, npt.NDArray[np.int8]]:
        """edge: learn each person's bone lengths; rebuild hidden joints from the last seen
        direction of each hidden bone, hung off the nearest seen ancestor."""
        tb, cfg = self.tables, self.cfg
        views = isinstance(sel, slice)
        child = tb.child_sel
        # 1. bone lengths, learned where both ends are seen (tracked or inferred, not
        # bunched up on each other)
        r = int(rows[0])
        seen = st > N
        use = seen[:, child] & np.take(seen, tb.parent, axis=1)
        use &= (length > MIN_BONE) & (length < self.max_bone)
        L, n = self.length[sel], self.seen[sel]
        if views and len(rows) == 1 and self.phase[r] == 2:
            # every bone past its first samples: a slow average, each pull clipped
            lim = OUTLIER * L
            dev = np.minimum(np.maximum(length - L, -lim), lim)
            dev *= self.alpha * use
            L += dev
        else:
            first = self.first[sel]
            L, n = correct.learn_lengths(L, n, first, length, use, self.alpha, OUTLIER)
            self.length[sel], self.seen[sel] = L, n
            if not views:
                self.first[sel] = first
            if views and len(rows) == 1:
                self.phase[r] = 2 if n.min() >= cfg.bone_samples else 1
        # 2. the body frame, and each seen bone's direction in it: u = Rᵀ d (row form)
        if views and len(rows) == 1:
            rot = correct.body_axes_one(xyz[0], st[0], self.body_dir[r, tb.hips],
                                        self.known[r, tb.hips], self.rot[sel], self.topo)
        else:
            rot = correct.body_axes(xyz, st, self.body_dir[sel][:, tb.hips],
                                    self.known[sel][:, tb.hips], self.rot[sel], self.topo)
        self.rot[sel] = rot
        u_now = np.matmul(bones, rot)
        u_now /= np.maximum(length, 1e-9)[..., None]
        body_dir, snap, known = self.body_dir[sel], self.snap[sel], self.known[sel]
        np.copyto(body_dir, u_now, where=both[..., None])
        np.copyto(snap, u_now[:, None], where=both[:, :, None, None])
        known |= both
        if not views:
            self.body_dir[sel], self.snap[sel], self.known[sel] = body_dir, snap, known
        # 3. what the output is held to: the learned length, or the twin's for a bone unseen
        complete = bool(self.complete[sel].all())
        if complete:
            Lh, dir_h, known_h = L, body_dir, known
            has: Mask | None = None
        else:
            Lh, has, dir_h, known_h = correct.with_mirror(L, n, body_dir, known, tb, TRUST)
            self.complete[sel] = (known & (n > 0)).all(axis=1)
        tol = cfg.bone_tolerance
        lo, hi = Lh * (1.0 - tol), Lh * (1.0 + tol)
        if has is not None:
            lo, hi = np.where(has, lo, 0.0), np.where(has, hi, self.max_bone)
        self.hold_lo[sel], self.hold_hi[sel] = lo, hi
        # 4. states: fitted (F) where a tracked bone's measured length is off by more than
        # the paper's tolerance; estimated (E) where a joint is not tracked and gets rebuilt
        out = st.copy()
        sub = out[:, child]
        sub[both & (np.abs(length - L) > cfg.tolerance * L)] = F
        hid = st[:, child] == N
        if has is not None:
            hid &= known_h & has
        if hid.any():
            xyz = self._estimate(sel, xyz, hid, u_now, dir_h, Lh, rot)
            sub[hid] = E
        if not isinstance(child, slice):
            out[:, child] = sub
        return xyz, out

    def _estimate(self, sel: Selector, xyz: Array, hid: Mask, u_now: Array, body_dir: Array,
                  L: Array, rot: Array) -> Array:
        """Rebuild the hidden joints ``hid`` (K,B, by bone): each hidden bone takes its last
        seen body-frame direction, turned by the swing its anchor bone (the bone into the
        nearest seen ancestor) has made since, back into camera axes at its learned length."""
        tb = self.tables
        hidden = np.zeros(xyz.shape[:2], dtype=bool)
        hidden[:, tb.child_sel] = hid
        a = correct.anchors(hidden, tb)
        ab = tb.bone_of[a[:, tb.child_sel]]  # (K,B) anchor bone of each bone, -1 at the root
        k = np.arange(len(ab))[:, None]
        # the anchor bone must be a limb bone (not -1, the root), seen before, with its parent
        # end seen now
        ok = tb.leads[ab]
        ok &= hid
        if not self.complete[sel].all():
            ok &= self.known[sel][k, ab]
        ok &= ~hidden[k, tb.parent[ab]]
        u = body_dir
        if ok.any():
            then = self.snap[sel][k, tb.bones, ab]  # the anchor bone when this one was seen
            u = np.where(ok[..., None], correct.swing(then, u_now[k, ab], u), u)
        est = np.matmul(u, np.swapaxes(rot, -1, -2))  # d = R u
        est *= L[..., None]
        return correct.rebuild_hidden(xyz, hidden, est, tb, a)

    def _filter(self, rows: npt.NDArray[np.intp], sel: Selector, z: Array,
                out: npt.NDArray[np.int8], t: float, arrival: float) -> None:
        cfg, bank = self.cfg, self.bank
        one = len(rows) == 1
        # Kinect depth noise grows with distance²: σ² scales as (z/2.5 m)², within [0.5, 4]
        if one:
            zr = float(z[0, self.topo.root, 2])
            r2 = self.noise2[out] * min(max(zr * zr * (1.0 / 6.25), 0.5), 4.0)
        else:
            zr2 = z[:, self.topo.root, 2:3] ** 2
            r2 = self.noise2[out] * np.minimum(np.maximum(zr2 * (1.0 / 6.25), 0.5), 4.0)
        new = self.fresh[sel]
        if new.any():  # rare: a body just appeared, or the clock jumped
            # edge does not take a first frame at its word (it may hold a glitch): the start
            # position gets at least INIT_POS of uncertainty, so the next frames can pull it
            r2_0 = np.maximum(r2[new], INIT_POS**2) if self.edge else r2[new]
            bank.start(rows[new], z[new], r2_0)
            self.fresh[rows[new]] = False
            self.blend_x[rows[new]] = 0.0
            self.shown_t[rows[new]] = -np.inf
            self.last_ok[rows[new]] = False
            if new.all():
                self.tf[sel] = t
                self.state[sel] = out
                return
            old = ~new
            sel, z, r2, part = rows[old], z[old], r2[old], out[old]
            one = False
        else:
            part = out
        dt: Array | float
        if one:
            dt = max(t - float(self.tf[sel][0]), 1e-4)
        else:
            dt = np.maximum(t - self.tf[sel], 1e-4)
        q = self.q
        if self.edge and cfg.adapt_speed > 0:  # q (1 + min(|v|²/a², 3)): fast joints may turn
            v = bank.v[sel]  # faster; capped, or noise in v would feed itself through q
            q = np.minimum(np.einsum("kjd,kjd->kj", v, v) * self.q_speed, self.q_cap)
            q += self.q
        bank.predict(sel, dt, q)
        y, S, d2 = bank.innovation(sel, z, r2)
        if self.edge and cfg.gate > 0:
            # soft gate: an innovation beyond ``gate`` σ counts as that much noisier, S' =
            # S max(1, d²/gate²), so its pull k·y shrinks as 1/|y| (a glitch moves nothing, a
            # real move is taken up over a few frames as the prediction grows uncertain);
            # joints pulled less than a quarter of the way are shown as estimated
            far = d2 > self.gate2
            if far.any():
                S *= np.maximum(d2 * (1.0 / self.gate2), 1.0)
                np.copyto(part, E, where=d2 > 4.0 * self.gate2)
        k0, k1 = bank.update(sel, y, S, None)
        if self.edge and cfg.blend > 0:
            # the shown pose would jump by Δ = (k0 + k1 h) y at the next tick; instead it
            # carries −Δ, decaying with time constant ``blend``
            h = min(max(arrival - (self.offset or 0.0) + cfg.lead - t, 0.0), cfg.max_predict)
            blend = self.blend_x[sel]
            if one:
                blend *= math.exp(-max(arrival - float(self.blend_t[sel][0]), 0.0) / cfg.blend)
            else:
                age = np.maximum(arrival - self.blend_t[sel], 0.0)
                blend *= np.exp(-age / cfg.blend)[:, None, None]
            k0 += h * k1
            blend -= k0[..., None] * y
            if not isinstance(sel, slice):
                self.blend_x[sel] = blend
            self.blend_t[sel] = arrival
        if part is not out:
            out[~new] = part
        self.tf[rows] = t
        self.state[rows] = out

    def _limit(self, rows: Selector, pos: Array, now: float) -> Array:
        """Show no joint moving faster than ``max_speed``: a larger step since the last tick
        (a filter taking up a relocated joint, a glitch let through) is spread over frames,
        X = X′ + (X − X′) min(1, v_max Δt / |X − X′|)."""
        last = self.shown[rows]
        dt = now - self.shown_t[rows]
        step = pos - last
        # (K,) reach this tick; a body shown for the first time is not limited
        reach = np.where(np.isfinite(dt), np.minimum(np.maximum(dt, 0.0), 0.1), np.inf)
        reach *= self.cfg.max_speed
        d = np.sqrt(np.einsum("kjd,kjd->kj", step, step))
        over = d > reach[:, None]
        if over.any():
            scale = np.where(over, reach[:, None] / np.maximum(d, 1e-12), 1.0)
            pos = last + step * scale[..., None]
        self.shown[rows] = pos
        self.shown_t[rows] = now
        return pos

    def _pose_one(self, r: int, now: float, target: float) -> tuple[Array, float]:
        """``tick`` for one edge body in slot ``r``, written out: predict to ``target``, add
        the blended corrections, limit the speed, hold the bone lengths. Returns (J,3), t."""
        cfg, bank, tb = self.cfg, self.bank, self.tables
        tf = float(self.tf[r])
        h = min(max(target - tf, 0.0), cfg.max_predict)
        pos = bank.v[r] * h
        pos += bank.x[r]  # x + v h
        if cfg.blend > 0:
            pos += self.blend_x[r] * math.exp(-max(now - float(self.blend_t[r]), 0.0) / cfg.blend)
        last_t = float(self.shown_t[r])
        reach = min(max(now - last_t, 0.0), 0.1) * cfg.max_speed if math.isfinite(last_t) else 0.0
        if cfg.max_speed > 0:
            last = self.shown[r]
            if math.isfinite(last_t):
                step = pos - last
                dd = np.einsum("jd,jd->j", step, step)
                if dd.max() > reach * reach:  # X = X′ + (X − X′) min(1, v Δt / |X − X′|)
                    scale = np.minimum(reach / np.sqrt(np.maximum(dd, 1e-24)), 1.0)
                    pos = last + step * scale[:, None]
            last[...] = pos
            self.shown_t[r] = now
        bones = pos[1:] - pos[tb.parent]
        ln = np.sqrt(np.einsum("bd,bd->b", bones, bones))
        lo = self.hold_lo[r]
        prev = self.last_out[r]
        if self.last_ok[r] and (ln < correct.SHORT * lo).any():
            short = ln < correct.SHORT * lo  # no direction left: keep the one shown last
            old = prev[1:] - prev[tb.parent]
            bones[short] = old[short]
            ln[short] = np.sqrt(np.einsum("bd,bd->b", old[short], old[short]))
        scale = np.minimum(np.maximum(ln, lo), self.hold_hi[r])
        scale /= np.maximum(ln, 1e-12)
        bones *= scale[:, None]
        out = tb.path @ bones  # X = X_root + path · D
        out += pos[0]
        if self.last_ok[r] and reach > 0:
            # the held lengths may swing a bone whose direction was poor: clamp what is shown
            # at twice the speed limit (rarely: it bends the lengths)
            far = 2.0 * reach
            step = out - prev
            dd = np.einsum("jd,jd->j", step, step)
            if dd.max() > far * far:
                out = prev + step * np.minimum(far / np.sqrt(np.maximum(dd, 1e-24)), 1.0)[:, None]
        prev[...] = out
        self.last_ok[r] = True
        return out, tf + h

    # -- output --------------------------------------------------------------------------
    def tick(self, now: float) -> Frame | None:
        """The corrected frame for receiver time ``now``, or None when there is nothing to send."""
        cfg, topo = self.cfg, self.topo
        for row, body_id in enumerate(self.ids):
            if body_id is not None and now - self.arrived[row] > cfg.timeout:
                self._release(body_id, announce=True)
        live = [r for r, i in enumerate(self.ids) if i is not None]
        if not live and not self.pending_lost:
            return None
        bodies: list[Body] = []
        t_out = self.last_t or 0.0
        if live:
            rows = _selector(np.array(live, dtype=np.intp))
            lead = cfg.lead if self.edge else 0.0
            target = now - (self.offset or 0.0) + lead  # the instant on the sensor clock
            if len(live) == 1 and self.fast:
                r = live[0]
                pos, t_out = self._pose_one(r, now, target)
                bodies = [Body(self.ids[r] or "", pos, self.state[r].copy())]
            elif len(live) == 1:
                r = live[0]
                h1 = min(max(target - float(self.tf[r]), 0.0), cfg.max_predict)
                pos = self.bank.x[rows] + self.bank.v[rows] * h1  # x + v h
                t_out = float(self.tf[r]) + h1
                if self.edge and cfg.blend > 0:
                    age = max(now - float(self.blend_t[r]), 0.0)
                    pos += self.blend_x[rows] * math.exp(-age / cfg.blend)
            else:
                h = np.minimum(np.maximum(target - self.tf[rows], 0.0), cfg.max_predict)
                pos = self.bank.extrapolate(rows, h)
                t_out = float(np.max(self.tf[rows] + h))
                if self.edge and cfg.blend > 0:
                    keep = np.exp(-np.maximum(now - self.blend_t[rows], 0.0) / cfg.blend)
                    pos += self.blend_x[rows] * keep[:, None, None]
            if not bodies:
                if self.edge:
                    ok = self.last_ok[rows] & np.isfinite(self.shown_t[rows])
                    far = 2.0 * np.minimum(np.maximum(now - self.shown_t[rows], 0.0), 0.1)
                    if cfg.max_speed > 0:
                        pos = self._limit(rows, pos, now)
                    prev = np.where(self.last_ok[rows][:, None, None], self.last_out[rows], pos)
                    pos = correct.hold_lengths(pos, self.hold_lo[rows], self.hold_hi[rows],
                                               self.tables, prev)
                    if cfg.max_speed > 0 and ok.any():  # as in _pose_one
                        far = np.where(ok, far * cfg.max_speed, np.inf)[:, None]
                        step = pos - prev
                        d = np.sqrt(np.einsum("kjd,kjd->kj", step, step))
                        if (d > far).any():
                            pos = prev + step * np.minimum(far / np.maximum(d, 1e-12), 1.0)[
                                ..., None]
                    self.last_out[rows] = pos
                    self.last_ok[rows] = True
                state = self.state[rows]
                bodies = [Body(self.ids[r] or "", pos[k], state[k].copy())
                          for k, r in enumerate(live)]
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
