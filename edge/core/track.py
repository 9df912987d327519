"""Track every joint of every body of one sensor: the Kalman bank with its noise learned online.

``Tracker.update`` takes the K corrected bodies of one frame at once and runs predict → gate →
update over all their joints (``smooth.KalmanBank``); ``Tracker.pose`` predicts them to a display
time. The measurement noise of a tracked joint is not a constant: it is estimated per body and
per joint group from the innovations, whose variance per axis is E[y²] = P⁻ + r² for a filter
that fits its data, so r² ≈ mean(|y|²/3 − P⁻) over the group's tracked joints, followed with a
time constant ``NOISE_TAU`` (each sample clipped to ``CLIP`` times the estimate, so a glitch
barely moves it). A quiet sensor at 2 m and a noisy one at 4 m then get the filter each needs.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import smooth
from edge.core.frame import E, F, I, T
from edge.core.topology import GROUPS, Topology

Array = npt.NDArray[np.float64]
Rows = smooth.Rows

INIT_POS = 0.05  # m: edge's uncertainty of a body's first position
ADAPT_CAP = 3.0  # speed raises the process noise to at most 1 + this many times
NOISE_TAU = 1.5  # s: time constant of the learned measurement noise
CLIP = 9.0  # a noise sample counts for at most this many times the current estimate
WANDER0 = 0.01  # m²/s: the readings' wander before anything is learned (10 cm/√s)
WANDER_MAX = 1.0  # m²/s
VEL_GATE = 10.0  # the velocity's gate is this many times tighter than the position's
FULL_CV = True  # the filter predicts at full velocity; the gain applies to the display
GAIN_MIN = 0.0  # the prediction gain stays within [GAIN_MIN, 1]
GAIN0 = 0.5  # the prediction gain before anything is learned
NOISE_MIN, NOISE_MAX = 0.001, 0.05  # m: the learned σ of a tracked joint stays within
JUMP = 0.35  # m: most of a body's seen joints this far off their prediction (at least
JUMP_MIN = 4  # this many of them): the sensor put the body somewhere else as a whole
JUMP_VEL = 0.01  # m²/s²: the velocity variance a body starts again with (0.1 m/s σ)


class Tracker:
    """Per slot: the Kalman filters of its joints, the learned noise, the correction blend."""

    def __init__(self, slots: int, topo: Topology, cfg: config.Pipeline) -> None:
        J = topo.n_joints
        self.topo = topo
        self.gi = np.array([GROUPS.index(g) for g in topo.group])  # (J,) group of each joint
        self.onehot = np.eye(len(GROUPS))[self.gi]  # (J,G)
        self.bank = smooth.KalmanBank(slots, J)
        self.tf = np.zeros(slots)  # time of each slot's newest measurement (sensor clock)
        self.fresh = np.ones(slots, dtype=bool)  # started by the next measurement
        self.restarted = np.zeros(0, dtype=np.intp)  # slots started again, for the caller
        self.r2g = np.zeros((slots, len(GROUPS)))  # learned tracked-joint noise, m² per axis
        self.wg = np.zeros((slots, len(GROUPS)))  # learned wander of the readings, m²/s per axis
        self.blend_x = np.zeros((slots, J, 3))
        self.blend_t = np.zeros(slots)
        # the learned prediction gain per group: sums of (v dt)·(z − x) and |v dt|²
        self.z_last = np.zeros((slots, J, 3))  # the newest measurement and the step into it
        self.d_last = np.zeros((slots, J, 3))
        self.t_last = np.zeros((slots, J), dtype=bool)  # tracked in the newest frame
        self.t_prev_ = np.zeros((slots, J), dtype=bool)  # and in the one before
        self.g_num = np.zeros((slots, len(GROUPS)))
        self.g_den = np.zeros((slots, len(GROUPS)))
        self.gain = np.zeros((slots, len(GROUPS)))
        # r2g and gain spread to the joints (S,J): kept beside the groups' values, so the
        # hot path reads them as views instead of gathering them every frame
        self.r2j = np.zeros((slots, J))
        self.gain_j = np.zeros((slots, J))
        self.configure(cfg)
        self.r2g[:] = cfg.noise_tracked**2
        self.wg[:] = WANDER0
        self.gain[:] = GAIN0 if self.edge else 1.0
        self.r2j[:] = cfg.noise_tracked**2
        self.gain_j[:] = self.gain[0, 0]

    def configure(self, cfg: config.Pipeline) -> None:
        self.cfg = cfg
        self.edge = cfg.method == "edge"
        if self.edge:  # per joint group; the paper's Kalman filter has one process noise
            factor = np.array([getattr(cfg, f"{g}_noise") for g in GROUPS])
            self.q = cfg.process_noise * factor[self.gi]
        else:
            self.q = np.full(self.topo.n_joints, cfg.process_noise)
        self.q_speed = self.q / max(cfg.adapt_speed, 1e-9) ** 2
        self.q_cap = ADAPT_CAP * self.q
        self.gate2 = max(3.0 * cfg.gate**2, 1e-300)  # d² is χ² with 3 dof: gate σ per axis

    def reset(self, row: int) -> None:
        self.fresh[row] = True
        self.r2g[row] = self.cfg.noise_tracked**2
        self.wg[row] = WANDER0
        self.blend_x[row] = 0.0
        self.t_last[row] = False
        self.t_prev_[row] = False
        self.g_num[row] = 0.0
        self.g_den[row] = 0.0
        self.gain[row] = GAIN0 if self.edge else 1.0
        self.r2j[row] = self.cfg.noise_tracked**2
        self.gain_j[row] = self.gain[row, 0]

    def noise(self, rows: Rows, state: npt.NDArray[np.int8]) -> Array:
        """Measurement variance per axis (K,J), m², by corrected state."""
        return self._noise(rows, state)[0]

    def _noise(self, rows: Rows, state: npt.NDArray[np.int8]
               ) -> tuple[Array, Array | None, npt.NDArray[np.bool_]]:
        """``noise``, with the learned tracked-joint variance per joint (K,J) (None for the
        paper) and the mask of joints the sensor saw (T or F) it was made from."""
        cfg = self.cfg
        own = self.r2j[rows] if self.edge else None
        tracked = own if own is not None else np.full(state.shape, cfg.noise_tracked**2)
        seen = (state == T) | (state == F)
        r2 = np.where(seen, tracked, cfg.noise_estimated**2)
        return np.where(state == I, np.maximum(cfg.noise_inferred**2, 4.0 * tracked), r2), own, seen

    def update(self, rows: Rows, z: Array, state: npt.NDArray[np.int8], t: float,
               arrival: float, offset: float) -> npt.NDArray[np.int8]:
        """Filter the K bodies' measurements ``z`` (K,J,3) captured at ``t``; returns the
        states to show (a joint the gate refused is shown as estimated)."""
        bank = self.bank
        r2, own, seen = self._noise(rows, state)
        if self.edge:
            self._jumped(rows, z, seen, r2, t)
        new = self.fresh[rows]
        if np.count_nonzero(new):
            new = new.copy()  # a body just appeared, or the clock jumped
            # edge does not take a first frame at its word (it may hold a glitch): the start
            # position gets at least INIT_POS of uncertainty, so the next frames can pull it
            r = smooth.index(rows)[new]
            bank.start(r, z[new], np.maximum(r2[new], INIT_POS**2) if self.edge else r2[new])
            self.fresh[r] = False
            self.blend_x[r] = 0.0
            self.blend_t[r] = arrival
            self.tf[r] = t
            if np.count_nonzero(new) == new.size:
                return state
            old = ~new
            rows, z, r2, part = smooth.index(rows)[old], z[old], r2[old], state[old].copy()
            seen = seen[old]
            own = None if own is None else own[old]
        else:
            old = None
            part = state.copy()
        dt = np.maximum(t - self.tf[rows], 1e-4)
        if self.edge:
            assert own is not None
            part = self._filter(rows, z, r2, part, dt, t, arrival, offset, own, seen)
        else:
            bank.predict(rows, dt, self.q)
            y, S, _ = bank.innovation(rows, z, r2)
            bank.update(rows, y, S, None)
        self.tf[rows] = t
        if old is None:
            return part
        out = state.copy()
        out[old] = part
        return out

    def _jumped(self, rows: Rows, z: Array, seen: npt.NDArray[np.bool_], r2: Array,
                t: float) -> None:
        """Start again, from this frame, the bodies the sensor has put somewhere else as a
        whole: most of their seen joints (T or F, at least ``JUMP_MIN``) are more than ``JUMP``
        off where their filters predicted them. A Kinect does this when two people merge or it
        hands an id to someone else, sometimes several times a second: a soft gate and a
        speed limit made for one glitching joint would then show the body dragged between the
        places, and a velocity learned from the jump would carry it past both. The restarted
        filter takes the frame at its word (its own noise, velocity σ 0.1 m/s), and the
        pipeline shows it there at once (``restarted``). ``seen`` (K,J): T or F, from
        ``_noise``."""
        n = np.count_nonzero(seen, axis=1)
        cand = (n >= JUMP_MIN) & ~self.fresh[rows]
        if not np.count_nonzero(cand):
            return
        bank = self.bank
        dt = np.minimum(np.maximum(t - self.tf[rows], 0.0), 1.0)[:, None, None]
        off = z - (bank.x[rows] + bank.v[rows] * dt)
        far = np.count_nonzero(seen & (smooth.dot(off, off) > JUMP**2), axis=1)
        jump = cand & (2 * far > n)
        if np.count_nonzero(jump):
            r = smooth.index(rows)[jump]
            bank.start(r, z[jump], r2[jump], JUMP_VEL)
            self.tf[r] = t
            self.blend_x[r] = 0.0
            self.restarted = r  # read and cleared by the pipeline after each update

    def _filter(self, rows: Rows, z: Array, r2: Array, part: npt.NDArray[np.int8], dt: Array,
                t: float, arrival: float, offset: float, own: Array, seen: npt.NDArray[np.bool_]
                ) -> npt.NDArray[np.int8]:
        """edge's predict → learn → gate → update → blend of the K bodies not starting now
        (``own`` (K,J) the learned tracked-joint variance, ``seen`` the joints tracked or
        fitted)."""
        cfg, bank, gi = self.cfg, self.bank, self.gi
        q = self.q
        v = bank.v[rows]
        if cfg.adapt_speed > 0:  # q (1 + min(|v|²/a², 3)): fast joints turn faster; capped,
            # or noise in v would feed itself through q
            q = np.minimum(smooth.dot(v, v) * self.q_speed, self.q_cap) + self.q
        e = dt[:, None]
        vdt = v * e[..., None]  # the step at full velocity, v dt
        moved = z - bank.x[rows]  # z − x, before the prediction moves x
        tr = part == T
        # (K,J) the wander over dt, of what the sensor tracks: an estimate does not wander
        own_w = self.wg[rows][:, gi] * e
        w = own_w * seen
        self._predict(rows, e, q, None if FULL_CV else self.gain[rows][:, gi] * e, w)
        y = z - bank.x[rows]
        S = bank.pp[rows] + r2
        yy = smooth.dot(y, y)
        d2 = yy / S
        far = d2 > self.gate2 if cfg.gate > 0 else np.zeros(d2.shape, bool)
        a0 = (1.0 - np.exp(-dt / NOISE_TAU))[:, None]
        self._learn_noise(rows, z, tr, a0, own)
        use = tr & ~far
        self._learn_wander(rows, yy, S - r2 - w, use, dt, own_w, a0)
        self._learn_gain(rows, vdt, moved, use, a0)
        if np.count_nonzero(far):
            # soft gate: an innovation beyond ``gate`` σ counts as that much noisier,
            # S' = S max(1, d²/gate²), so its pull k·y shrinks as 1/|y| (a glitch moves
            # nothing, a real move is taken up over a few frames as the prediction grows
            # uncertain); joints pulled less than a quarter of the way are shown as estimated
            S = S * np.maximum(d2 * (1.0 / self.gate2), 1.0)
            part[d2 > 4.0 * self.gate2] = E
        if cfg.gate > 0:
            # a jump far beyond the noise is followed but not extrapolated: the velocity takes
            # it as if VEL_GATE times further off (the velocity's own soft gate)
            k0, k1 = self._update(rows, y, S, np.maximum(d2 * (VEL_GATE**2 / self.gate2), 1.0))
        else:
            k0, k1 = bank.update(rows, y, S, None)
        if cfg.blend > 0:
            # the shown pose would jump by Δ = (k0 + k1 h) y at the next tick; instead it
            # carries −Δ, decaying with time constant ``blend``
            h = min(max(arrival - offset + cfg.lead - t, 0.0), cfg.max_predict)
            age = np.maximum(arrival - self.blend_t[rows], 0.0)
            blend = self.blend_x[rows] * np.exp(-age / cfg.blend)[:, None, None]
            gh = h * self.gain_j[rows]
            blend -= (k0 + gh * k1)[..., None] * y
            self.blend_x[rows] = blend
            self.blend_t[rows] = arrival
        return part

    def _update(self, rows: Rows, y: Array, S: Array, slow: Array) -> tuple[Array, Array]:
        """``KalmanBank.update`` with the velocity gain divided by ``slow`` (K,J):
        x = x + k0 y,  v = v + k1 y / slow,  P = (I − K H) P."""
        bank = self.bank
        pp, pv, vv = bank.pp[rows], bank.pv[rows], bank.vv[rows]
        k0 = pp / S
        k1 = pv / S / slow
        bank.x[rows] += k0[..., None] * y
        bank.v[rows] += k1[..., None] * y
        bank.vv[rows] = vv - k1 * pv
        bank.pv[rows] = pv * (1.0 - k0)
        bank.pp[rows] = pp * (1.0 - k0)
        return k0, k1

    def _predict(self, rows: Rows, e: Array, q: Array, ge: Array | None, w: Array) -> None:
        """Predict with the velocity taken at gain g (K,J) over dt, ``e = dt`` (K,1) and
        ``ge = g dt`` (None: g = 1): F = [[1, g dt], [0, 1]], x = x + g v dt;
        P = F P Fᵀ + Q, where Q adds the readings' wander ``w`` (K,J) m² to the position."""
        bank = self.bank
        if ge is None:
            ge = e
        pp, pv, vv = bank.pp[rows], bank.pv[rows], bank.vv[rows]
        qd = q * e
        bank.pp[rows] = pp + ge * (2.0 * pv + ge * vv) + qd * e * e / 3.0 + w
        bank.pv[rows] = pv + ge * vv + 0.5 * qd * e
        bank.vv[rows] = vv + qd
        x = bank.x[rows]
        x += bank.v[rows] * ge[..., None]
        if not isinstance(rows, slice):
            bank.x[rows] = x

    def _learn_gain(self, rows: Rows, unit: Array, moved: Array, use: npt.NDArray[np.bool_],
                    a: Array) -> None:
        """The prediction gain per group that would have predicted the new measurements
        best: g = Σ (v dt)·(z − x) / Σ |v dt|², over the group's tracked joints, followed with
        time constant ``NOISE_TAU`` (``a`` (K,1) = 1 − e^(−dt/τ)), within [0, 1]. Where the
        sensor's reading wanders more than it moves (feet of a person standing) g falls to 0
        and the last reading is the best guess; where people move it rises."""
        num = smooth.dot(unit, moved) * use @ self.onehot
        den = smooth.dot(unit, unit) * use @ self.onehot
        gn0, gd0 = self.g_num[rows], self.g_den[rows]
        gn = gn0 + a * (num - gn0)
        gd = gd0 + a * (den - gd0)
        self.g_num[rows], self.g_den[rows] = gn, gd
        g = np.minimum(np.maximum(gn / np.maximum(gd, 1e-30), GAIN_MIN), 1.0)  # clip
        self.gain[rows] = np.where(gd > 1e-12, g, self.gain[rows])
        self.gain_j[rows] = self.gain[rows][:, self.gi]

    def _learn_wander(self, rows: Rows, yy: Array, prior: Array, use: npt.NDArray[np.bool_],
                      dt: Array, own: Array, a0: Array) -> None:
        """How fast the readings wander beyond the motion model, per group (covariance
        matching): for a filter that fits its data E[|y|²/3] = P⁻ + r², so the excess
        |y|²/3 − r² − P⁻(without wander) over dt is a sample of the wander rate, m²/s,
        followed with time constant ``NOISE_TAU`` (clipped like the noise). A Kinect's reading
        of a joint drifts by centimetres over seconds, slowly enough that the withheld frame
        shares it: the filter must follow it, not average it away. ``yy`` (K,J) is |y|²,
        ``own`` (K,J) the current wander over dt, ``a0`` (K,1) = 1 − e^(−dt/τ)."""
        wg = self.wg[rows]
        r2 = self.r2j[rows]
        excess = yy * (1.0 / 3.0) - r2 - prior
        sample = np.minimum(np.maximum(excess, 0.0), CLIP * np.maximum(own, r2)) * use
        n = use @ self.onehot
        mean = (sample @ self.onehot) / np.maximum(n, 1.0) / dt[:, None]
        a = a0 * (n > 0)
        wg += a * (mean - wg)
        self.wg[rows] = np.minimum(wg, WANDER_MAX)

    def _learn_noise(self, rows: Rows, z: Array, tracked: npt.NDArray[np.bool_], a0: Array,
                     own: Array) -> None:
        """The white part of the measurement noise, per group, from the steps between
        measurements: for a reading that is motion (or slow wander) plus white noise of
        variance r² per axis, two successive steps d_k = z_k − z_{k−1} share one noise sample
        with opposite signs, so E[d_k · d_{k−1}] = −3 r² + (motion, which only raises it):
        r² ≈ −mean(d_k · d_{k−1})/3 over the group's joints tracked in all three frames,
        followed with time constant ``NOISE_TAU`` (each sample clipped to ``CLIP`` r²; ``a0``
        (K,1) = 1 − e^(−dt/τ)). Motion makes it err low, towards following the sensor, never
        towards lag."""
        d = z - self.z_last[rows]
        use = tracked & self.t_last[rows]
        both = use & self.t_prev_[rows]
        r2g = self.r2g[rows]  # (K,G); own (K,J) is it by joint
        sample = -smooth.dot(d, self.d_last[rows]) * (1.0 / 3.0)
        sample = np.minimum(np.maximum(sample, 0.0), CLIP * own) * both
        n = both @ self.onehot  # (K,G) joints per group
        mean = (sample @ self.onehot) / np.maximum(n, 1.0)
        a = a0 * (n > 0)
        r2g += a * (mean - r2g)
        self.r2g[rows] = np.minimum(np.maximum(r2g, NOISE_MIN**2), NOISE_MAX**2)
        self.r2j[rows] = self.r2g[rows][:, self.gi]
        self.z_last[rows] = z
        self.d_last[rows] = np.where(use[..., None], d, 0.0)
        self.t_prev_[rows] = use
        self.t_last[rows] = tracked

    def t_prev(self, rows: Rows) -> npt.NDArray[np.bool_]:
        return self.t_prev_[rows]

    def pose(self, rows: Rows, target: float, now: float) -> tuple[Array, Array, Array]:
        """Positions (K,J,3) predicted to sensor time ``target`` (at most ``max_predict``
        past each slot's newest frame), the step taken, e = g h (K,J) s (for ``variance``),
        and the pose times (K,)."""
        cfg, bank = self.cfg, self.bank
        h = np.minimum(np.maximum(target - self.tf[rows], 0.0), cfg.max_predict)
        e = h[:, None] * self.gain_j[rows] if self.edge else h[:, None] * 1.0
        pos = bank.x[rows] + bank.v[rows] * e[..., None]  # x + g v h
        if self.edge and cfg.blend > 0:
            keep = np.exp(-np.maximum(now - self.blend_t[rows], 0.0) / cfg.blend)
            pos += self.blend_x[rows] * keep[:, None, None]
        return pos, e, self.tf[rows] + h

    def variance(self, rows: Rows, e: Array) -> Array:
        """The variances (K,J) m² of the positions ``pose`` gave for step ``e``:
        P_pp(h) = P_pp + 2h P_pv + h² P_vv + q h³/3."""
        bank = self.bank
        var: Array = bank.pp[rows] + e * (2.0 * bank.pv[rows]
                                          + e * (bank.vv[rows] + self.q * e / 3.0))
        return var

    def sigma(self, rows: Rows) -> Array:
        """(K,J) the learned measurement σ of each joint's group, m."""
        return np.sqrt(self.r2j[rows])


