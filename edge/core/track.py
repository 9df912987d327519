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

from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import smooth
from edge.core.frame import E, F, I, N, T
from edge.core.topology import GROUPS, Topology

Array = npt.NDArray[np.float64]
Rows = smooth.Rows
Codes = npt.NDArray[np.signedinteger[Any]]  # joint states (int8 or intp)

INIT_POS = 0.05  # m: edge's uncertainty of a body's first position
ADAPT_CAP = 3.0  # speed raises the process noise to at most 1 + this many times
NOISE_TAU = 1.5  # s: time constant of the learned measurement noise
CLIP = 9.0  # a noise sample counts for at most this many times the current estimate
WANDER0 = 0.01  # m²/s: the readings' wander before anything is learned (10 cm/√s)
WANDER_MAX = 1.0  # m²/s
VEL_GATE = 10.0  # the velocity's gate is this many times tighter than the position's
GAIN_MIN = 0.0  # the prediction gain stays within [GAIN_MIN, 1]
GAIN0 = 0.5  # the prediction gain before anything is learned
NOISE_MIN, NOISE_MAX = 0.001, 0.05  # m: the learned σ of a tracked joint stays within
JUMP = 0.35  # m: most of a body's seen joints this far off their prediction (at least
JUMP_MIN = 4  # this many of them): the sensor put the body somewhere else as a whole
JUMP_VEL = 0.01  # m²/s²: the velocity variance a body starts again with (0.1 m/s σ)


class _Spread(NamedTuple):
    """Index tables that spread K bodies' values to their joints without broadcasting (a
    broadcast, or a gather along a second axis, costs numpy several times a plain
    element-wise pass on arrays this small): ``a[joint]`` (K,J), ``a[joint3]`` (K,J,3) and
    ``a[group2]`` (2,K,G) (twice (K,G)) for a (K,) array ``a``; ``b.ravel()[flat3]`` (K,J,3)
    for a contiguous (K,J) array ``b``; ``c.ravel()[flat_j]`` (K,J) = ``c[:, gi]`` (each
    joint's group's value) for a contiguous (K,G) array ``c``."""

    joint: npt.NDArray[np.intp]
    joint3: npt.NDArray[np.intp]
    group2: npt.NDArray[np.intp]
    flat3: npt.NDArray[np.intp]
    flat_j: npt.NDArray[np.intp]


class _Ahead(NamedTuple):
    """The K bodies' filters predicted at full velocity over ``dt`` (K,) s, unchanged."""

    dt: Array
    at: _Spread  # the index tables for K bodies
    steps: Array  # (2,K,J,3): the step into the measurement z − x and the step v dt
    pair: Array  # (2,K,J,3): v dt twice (``steps``·``pair``: (v dt)·(z − x), |v dt|²)
    x: Array  # (K,J,3) x + v dt
    y: Array  # (K,J,3) the innovation z − (x + v dt)
    yy: Array  # (K,J) |y|²
    exact: bool  # dt is also min(max(t − t_f, 0), 1): no slot's was below 10⁻⁴ s or over 1 s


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
        self.t_last = np.zeros((slots, J))  # 1 where tracked in the newest frame
        self.t_prev_ = np.zeros((slots, J))  # and in the one before
        self.g_sums = np.zeros((2, slots, len(GROUPS)))  # (Σ num, Σ den)
        self.g_num, self.g_den = self.g_sums
        self.gain = np.zeros((slots, len(GROUPS)))
        # r2g and gain spread to the joints (S,J): kept beside the groups' values, so the
        # hot path reads them as views instead of gathering them every frame
        self.r2j = np.zeros((slots, J))
        self.gain_j = np.zeros((slots, J))
        self._spreads: dict[int, _Spread] = {}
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
        slots = len(self.fresh)  # (S,J) copies for K ≤ S bodies: element-wise, no broadcast
        self.q_t, self.q_speed_t, self.q_cap_t = (np.tile(a, (slots, 1))
                                                  for a in (self.q, self.q_speed, self.q_cap))
        self.gate2 = max(3.0 * cfg.gate**2, 1e-300)  # d² is χ² with 3 dof: gate σ per axis
        # by state code (N, I, T, F, E): r² = max(scale · own, floor), ``_noise``'s choice
        # without its masks: own for T or F, max(σ_I², 4 own) for I, σ_E² otherwise
        ne2, ni2 = cfg.noise_estimated**2, cfg.noise_inferred**2
        by_state = np.zeros((2, 5))
        by_state[:, [N, I, T, F, E]] = [[0.0, 4.0, 1.0, 1.0, 0.0], [ne2, ni2, 0.0, 0.0, ne2]]
        self.r2_scale, self.r2_floor = by_state
        self.seen_of: Array = np.isin(np.arange(5), [T, F]).astype(np.float64)  # (5,) 1: T or F
        self.tracked_of: Array = (np.arange(5) == T).astype(np.float64)  # (5,) 1: T
        self.r2_paper = np.maximum(cfg.noise_tracked**2 * self.r2_scale, self.r2_floor)

    def reset(self, row: int) -> None:
        self.fresh[row] = True
        self.r2g[row] = self.cfg.noise_tracked**2
        self.wg[row] = WANDER0
        self.blend_x[row] = 0.0
        self.t_last[row] = 0.0
        self.t_prev_[row] = 0.0
        self.g_num[row] = 0.0
        self.g_den[row] = 0.0
        self.gain[row] = GAIN0 if self.edge else 1.0
        self.r2j[row] = self.cfg.noise_tracked**2
        self.gain_j[row] = self.gain[row, 0]

    def noise(self, rows: Rows, state: Codes) -> Array:
        """Measurement variance per axis (K,J), m², by corrected state."""
        return self._noise(rows, state)[0]

    def _noise(self, rows: Rows, state: Codes) -> tuple[Array, Array | None, Array]:
        """``noise``, with the learned tracked-joint variance per joint (K,J) (None for the
        paper) and the joints the sensor saw (T or F) it was made from (K,J), 1 where seen,
        else 0."""
        seen: Array = self.seen_of[state]
        if not self.edge:  # one tracked-joint noise: the variance is a table look-up
            paper: Array = self.r2_paper[state]
            return paper, None, seen
        own = self.r2j[rows]
        # T or F: own;  I: max(σ_I², 4 own);  else σ_E² (own > 0, so max(0, σ_E²) = σ_E²)
        r2: Array = np.maximum(own * self.r2_scale[state], self.r2_floor[state])
        return r2, own, seen

    def update(self, rows: Rows, z: Array, state: npt.NDArray[np.int8], t: float,
               arrival: float, offset: float) -> npt.NDArray[np.int8]:
        """Filter the K bodies' measurements ``z`` (K,J,3) captured at ``t``; returns the
        states to show (a joint the gate refused is shown as estimated)."""
        bank = self.bank
        code = state.astype(np.intp)  # (the look-up tables index fastest by intp)
        r2, own, seen = self._noise(rows, code)
        ahead = None
        if self.edge:
            ahead = self._ahead(rows, z, t)
            if self._jumped(rows, z, seen, r2, t, ahead):
                ahead = None  # those filters started again: predict them anew
        new = self.fresh[rows]
        if np.count_nonzero(new):
            ahead = None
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
            rows, z, r2, part = smooth.index(rows)[old], z[old], r2[old], state[old]
            seen, code = seen[old], code[old]
            own = None if own is None else own[old]
        else:
            old = None
            part = state  # (the states change only where the gate refuses: copied then)
        if self.edge:
            assert own is not None
            if ahead is None:
                ahead = self._ahead(rows, z, t)
            part = self._filter(rows, z, r2, part, code, t, arrival, offset, own, seen, ahead)
        else:
            dt = np.maximum(t - self.tf[rows], 1e-4)
            bank.predict(rows, dt, self.q)
            y, S, _ = bank.innovation(rows, z, r2)
            bank.update(rows, y, S, None)
        self.tf[rows] = t
        if old is None:
            return part
        out = state.copy()
        out[old] = part
        return out

    def _spread(self, k: int) -> _Spread:
        """The index tables that spread K bodies' values to their joints (``_Spread``)."""
        tables = self._spreads.get(k)
        if tables is None:
            J, G = self.topo.n_joints, len(GROUPS)
            body = np.arange(k, dtype=np.intp)
            tables = self._spreads[k] = _Spread(
                np.repeat(body, J).reshape(k, J), np.repeat(body, J * 3).reshape(k, J, 3),
                np.tile(np.repeat(body, G).reshape(k, G), (2, 1, 1)),
                np.repeat(np.arange(k * J, dtype=np.intp), 3).reshape(k, J, 3),
                body[:, None] * G + self.gi)
        return tables

    def _ahead(self, rows: Rows, z: Array, t: float) -> _Ahead:
        """The prediction of the K bodies' filters at full velocity over dt = max(t − t_f,
        10⁻⁴) s, without changing them (``_Ahead``)."""
        bank = self.bank
        raw = t - self.tf[rows]  # (K,) s since each slot's newest measurement
        dt = np.maximum(raw, 1e-4)
        at = self._spread(len(dt))
        x = bank.x[rows]
        steps = np.empty((3, *z.shape))  # (3,K,J,3)
        np.subtract(z, x, out=steps[0])  # z − x, before the prediction moves x
        vdt = np.multiply(bank.v[rows], dt[at.joint3], out=steps[1])
        steps[2] = vdt
        x = x + vdt  # x + v dt
        y = z - x
        span = raw.tolist()
        return _Ahead(dt, at, steps[:2], steps[1:], x, y, smooth.dot(y, y),
                      min(span) >= 1e-4 and max(span) <= 1.0)

    def _jumped(self, rows: Rows, z: Array, seen: Array, r2: Array, t: float,
                ahead: _Ahead) -> bool:
        """Start again, from this frame, the bodies the sensor has put somewhere else as a
        whole: most of their seen joints (T or F, at least ``JUMP_MIN``) are more than ``JUMP``
        off where their filters predicted them. A Kinect does this when two people merge or it
        hands an id to someone else, sometimes several times a second: a soft gate and a
        speed limit made for one glitching joint would then show the body dragged between the
        places, and a velocity learned from the jump would carry it past both. The restarted
        filter takes the frame at its word (its own noise, velocity σ 0.1 m/s), and the
        pipeline shows it there at once (``restarted``). ``seen`` (K,J): 1 where T or F, from
        ``_noise``; ``ahead``: the filters' prediction, whose |y|² is the offset's when its dt
        is this one, min(max(t − t_f, 0), 1). True when some body started again."""
        bank = self.bank
        if ahead.exact:
            off2 = ahead.yy  # (K,J) m²
        else:
            dt = np.minimum(np.maximum(t - self.tf[rows], 0.0), 1.0)[:, None, None]
            off = z - (bank.x[rows] + bank.v[rows] * dt)
            off2 = smooth.dot(off, off)
        far = off2 > JUMP**2
        if not np.count_nonzero(far):  # no joint that far off: no body moved as a whole
            return False
        on = seen > 0.0
        n = np.count_nonzero(on, axis=1)
        cand = (n >= JUMP_MIN) & ~self.fresh[rows]
        jump = cand & (2 * np.count_nonzero(on & far, axis=1) > n)
        if not np.count_nonzero(jump):
            return False
        r = smooth.index(rows)[jump]
        bank.start(r, z[jump], r2[jump], JUMP_VEL)
        self.tf[r] = t
        self.blend_x[r] = 0.0
        self.restarted = r  # read and cleared by the pipeline after each update
        return True

    def _filter(self, rows: Rows, z: Array, r2: Array, part: npt.NDArray[np.int8],
                code: Codes, t: float, arrival: float, offset: float, own: Array,
                seen: Array, ahead: _Ahead) -> npt.NDArray[np.int8]:
        """edge's predict → learn → gate → update → blend of the K bodies not starting now
        (``own`` (K,J) the learned tracked-joint variance, ``seen`` 1 at the joints tracked or
        fitted, ``ahead`` their prediction)."""
        cfg, bank = self.cfg, self.bank
        dt, at, y, yy = ahead.dt, ahead.at, ahead.y, ahead.yy
        k = len(dt)
        e = dt[at.joint]  # (K,J) dt of each joint
        q = self.q_t[:k]
        if cfg.adapt_speed > 0:  # q (1 + min(|v|²/a², 3)): fast joints turn faster; capped,
            # or noise in v would feed itself through q
            v = bank.v[rows]
            q = np.minimum(smooth.dot(v, v) * self.q_speed_t[:k], self.q_cap_t[:k]) + q
        tr = self.tracked_of[code]  # (K,J) 1 where T
        # (K,J) the wander over dt, of what the sensor tracks: an estimate does not wander
        own_w = self.wg[rows].ravel()[at.flat_j] * e
        w = own_w * seen
        self._predict(rows, ahead.x, e, q, w)
        S = bank.pp[rows] + r2
        d2 = yy / S
        far = d2 > self.gate2 if cfg.gate > 0 else np.zeros(d2.shape, bool)
        gated = np.count_nonzero(far)  # (rare: the gate is many σ wide)
        dt2 = dt[at.group2]  # (2,K,G) each group's dt, twice
        a0 = 1.0 - np.exp(dt2 / -NOISE_TAU)  # 1 − e^(−dt/τ)
        use = np.where(far, 0.0, tr) if gated else tr  # 1 where tracked and not gated
        # the three learners' per-joint samples (6,K,J), summed per group by one product:
        # the noise's samples and joints, the wander's joints (twice: they mask the gain's
        # pair without a broadcast), the gain's (v dt)·(z − x) and |v dt|²
        per = np.empty((6, *d2.shape))
        d, use_n = self._noise_samples(rows, z, tr, own, per[:2])
        per[2] = use
        per[3] = use
        np.multiply(smooth.dot(ahead.steps, ahead.pair), per[2:4], out=per[4:])
        sums = per @ self.onehot  # (6,K,G)
        n = sums[1:3]  # (2,K,G) the noise's and the wander's joints per group
        a = a0
        if np.count_nonzero(n) < n.size:  # a group without any follows nothing
            a = a0 * (n > 0)
            n = np.maximum(n, 1.0)
        self._learn_noise(rows, z, d, tr, use_n, sums[0], n[0], a[0], at)
        self._learn_wander(rows, yy, S - r2 - w, use, dt2[0], own_w, a[1], n[1])
        self._learn_gain(rows, sums[4:], a0, at)
        if gated:
            # soft gate: an innovation beyond ``gate`` σ counts as that much noisier,
            # S' = S max(1, d²/gate²), so its pull k·y shrinks as 1/|y| (a glitch moves
            # nothing, a real move is taken up over a few frames as the prediction grows
            # uncertain); joints pulled less than a quarter of the way are shown as estimated
            S = S * np.maximum(d2 * (1.0 / self.gate2), 1.0)
            part = part.copy()
            part[d2 > 4.0 * self.gate2] = E
        if cfg.gate > 0:
            # a jump far beyond the noise is followed but not extrapolated: the velocity takes
            # it as if VEL_GATE times further off (the velocity's own soft gate)
            k0, k1 = self._update(rows, y, S, np.maximum(d2 * (VEL_GATE**2 / self.gate2), 1.0),
                                  at)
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

    def _update(self, rows: Rows, y: Array, S: Array, slow: Array, at: _Spread
                ) -> tuple[Array, Array]:
        """``KalmanBank.update`` with the velocity gain divided by ``slow`` (K,J):
        x = x + k0 y,  v = v + k1 y / slow,  P = (I − K H) P."""
        bank = self.bank
        pp, pv, vv = bank.pp[rows], bank.pv[rows], bank.vv[rows]
        k0 = pp / S
        k1 = pv / S / slow
        x, v = bank.x[rows], bank.v[rows]
        x += k0.ravel()[at.flat3] * y  # (the gains spread to the axes by index: no broadcast)
        v += k1.ravel()[at.flat3] * y
        vv -= k1 * pv
        keep = 1.0 - k0
        pv *= keep
        pp *= keep
        if not isinstance(rows, slice):  # an index array gathered copies: write them back
            bank.pp[rows], bank.pv[rows], bank.vv[rows] = pp, pv, vv
            bank.x[rows], bank.v[rows] = x, v
        return k0, k1

    def _predict(self, rows: Rows, x: Array, e: Array, q: Array, w: Array) -> None:
        """Predict over dt, ``e = dt`` (K,J), to ``x`` = x + v dt (``_ahead``'s):
        F = [[1, dt], [0, 1]]; P = F P Fᵀ + Q, where Q adds the readings' wander ``w`` (K,J)
        m² to the position. (The learned gain applies to the display, ``pose``: the filter
        predicts at full velocity.)"""
        bank = self.bank
        pp, pv, vv = bank.pp[rows], bank.pv[rows], bank.vv[rows]
        qd = q * e
        qde = qd * e
        ev = e * vv
        pp += e * ((pv + pv) + ev)  # + 2 dt P_pv + dt² P_vv (pv + pv: 2 P_pv)
        pp += qde * e / 3.0  # + q dt³/3
        pp += w
        pv += ev  # + dt P_vv
        pv += 0.5 * qde  # + q dt²/2
        vv += qd  # + q dt
        if not isinstance(rows, slice):  # an index array gathered copies: write them back
            bank.pp[rows], bank.pv[rows], bank.vv[rows] = pp, pv, vv
        bank.x[rows] = x

    def _learn_gain(self, rows: Rows, sums: Array, a: Array, at: _Spread) -> None:
        """The prediction gain per group that would have predicted the new measurements
        best: g = Σ (v dt)·(z − x) / Σ |v dt|², over the group's tracked joints (``sums``
        (2,K,G) this frame's two), followed with time constant ``NOISE_TAU`` (``a`` (2,K,G) =
        1 − e^(−dt/τ)), within [0, 1]. Where the sensor's reading wanders more than it moves
        (feet of a person standing) g falls to 0 and the last reading is the best guess;
        where people move it rises."""
        g_sums = self.g_sums[:, rows]  # (2,K,G) Σ num, Σ den
        g_sums += a * (sums - g_sums)
        if not isinstance(rows, slice):  # an index array gathered a copy: write it back
            self.g_sums[:, rows] = g_sums
        gn, gd = g_sums[0], g_sums[1]
        g = np.minimum(np.maximum(gn / np.maximum(gd, 1e-30), GAIN_MIN), 1.0)  # clip
        learned = gd > 1e-12  # (elsewhere nothing is learned yet: the gain stands)
        if np.count_nonzero(learned) < learned.size:
            g = np.where(learned, g, self.gain[rows])
        self.gain[rows] = g
        self.gain_j[rows] = g.ravel()[at.flat_j]

    def _learn_wander(self, rows: Rows, yy: Array, prior: Array, use: Array, dt: Array,
                      own: Array, a: Array, n: Array) -> None:
        """How fast the readings wander beyond the motion model, per group (covariance
        matching): for a filter that fits its data E[|y|²/3] = P⁻ + r², so the excess
        |y|²/3 − r² − P⁻(without wander) over dt is a sample of the wander rate, m²/s,
        followed with time constant ``NOISE_TAU`` (clipped like the noise). A Kinect's reading
        of a joint drifts by centimetres over seconds, slowly enough that the withheld frame
        shares it: the filter must follow it, not average it away. ``yy`` (K,J) is |y|²,
        ``use`` (K,J) 1 at the joints that count, ``own`` (K,J) the current wander over dt,
        ``dt`` (K,G), ``a`` (K,G) 1 − e^(−dt/τ) where the group has joints in ``use`` (else 0),
        ``n`` (K,G) how many (at least 1)."""
        wg = self.wg[rows]
        r2 = self.r2j[rows]
        excess = yy * (1.0 / 3.0) - r2 - prior
        sample = np.minimum(np.maximum(excess, 0.0), CLIP * np.maximum(own, r2)) * use
        mean = (sample @ self.onehot) / n / dt
        wg += a * (mean - wg)
        np.minimum(wg, WANDER_MAX, out=wg)
        if not isinstance(rows, slice):  # an index array gathered a copy: write it back
            self.wg[rows] = wg

    def _noise_samples(self, rows: Rows, z: Array, tracked: Array, own: Array, out: Array
                       ) -> tuple[Array, Array]:
        """``_learn_noise``'s samples: the step d_k = z_k − z_{k−1} (K,J,3) and the joints
        tracked (``tracked`` 1) in this frame and the one before (K,J), with into ``out``
        (2,K,J) the samples −d_k · d_{k−1}/3 (each clipped to ``CLIP`` r², ``own`` (K,J)) of
        the joints tracked in all three frames, and those joints (1). The masks are 0/1
        floats: their products are the logical and."""
        d = z - self.z_last[rows]
        use = self.t_last[rows] * tracked
        both = np.multiply(use, self.t_prev_[rows], out=out[1])
        sample = smooth.dot(d, self.d_last[rows]) * (-1.0 / 3.0)
        np.multiply(np.minimum(np.maximum(sample, 0.0), CLIP * own), both, out=out[0])
        return d, use

    def _learn_noise(self, rows: Rows, z: Array, d: Array, tracked: Array,
                     use: Array, sums: Array, n: Array, a: Array,
                     at: _Spread) -> None:
        """The white part of the measurement noise, per group, from the steps between
        measurements: for a reading that is motion (or slow wander) plus white noise of
        variance r² per axis, two successive steps d_k = z_k − z_{k−1} share one noise sample
        with opposite signs, so E[d_k · d_{k−1}] = −3 r² + (motion, which only raises it):
        r² ≈ −mean(d_k · d_{k−1})/3 over the group's joints tracked in all three frames,
        followed with time constant ``NOISE_TAU`` (each sample clipped to ``CLIP`` r²; ``a``
        (K,G) = 1 − e^(−dt/τ) where the group has samples, else 0). Motion makes it err low,
        towards following the sensor, never towards lag. ``d``, ``use`` and ``sums``, ``n``
        (K,G) (the samples' sums and how many, at least 1) from ``_noise_samples``."""
        r2g = self.r2g[rows]  # (K,G)
        r2g += a * (sums / n - r2g)
        np.minimum(np.maximum(r2g, NOISE_MIN**2, out=r2g), NOISE_MAX**2, out=r2g)
        if not isinstance(rows, slice):  # an index array gathered a copy: write it back
            self.r2g[rows] = r2g
        self.r2j[rows] = r2g.ravel()[at.flat_j]
        self.z_last[rows] = z
        # the step, for the next frame's samples: those of a joint not in ``use`` are masked
        # there (its t_prev is 0), so it is kept as it is
        self.d_last[rows] = d
        self.t_prev_[rows] = use
        self.t_last[rows] = tracked

    def t_prev(self, rows: Rows) -> npt.NDArray[np.bool_]:
        return self.t_prev_[rows] > 0.0

    def pose(self, rows: Rows, target: float, now: float) -> tuple[Array, Array, Array]:
        """Positions (K,J,3) predicted to sensor time ``target`` (at most ``max_predict``
        past each slot's newest frame), the step taken, e = g h (K,J) s (for ``variance``),
        and the pose times (K,)."""
        cfg, bank = self.cfg, self.bank
        tf = self.tf[rows]
        h = np.minimum(np.maximum(target - tf, 0.0), cfg.max_predict)
        if self.edge:
            at = self._spread(len(h))
            e = h[at.joint] * self.gain_j[rows]
            pos = bank.x[rows] + bank.v[rows] * e.ravel()[at.flat3]  # x + g v h
        else:
            e = h[:, None] * 1.0
            pos = bank.x[rows] + bank.v[rows] * e[..., None]  # x + v h
        if self.edge and cfg.blend > 0:
            keep = np.exp(-np.maximum(now - self.blend_t[rows], 0.0) / cfg.blend)
            pos += self.blend_x[rows] * keep[:, None, None]
        return pos, e, tf + h

    def variance(self, rows: Rows, e: Array) -> Array:
        """The variances (K,J) m² of the positions ``pose`` gave for step ``e``:
        P_pp(h) = P_pp + 2h P_pv + h² P_vv + q h³/3."""
        bank = self.bank
        pv = bank.pv[rows]
        q = self.q_t[:len(e)]  # (K,J): no broadcast
        var: Array = bank.pp[rows] + e * ((pv + pv) + e * (bank.vv[rows] + q * e / 3.0))
        return var

    def sigma(self, rows: Rows) -> Array:
        """(K,J) the learned measurement σ of each joint's group, m."""
        return np.sqrt(self.r2j[rows])


