"""edge's correction stage: learn each person's bones, estimate the joints the sensor lost.

State per body slot (S slots, B bones): learned lengths ``L (S,B)`` and how many samples made
them, the body frame, and the last body-frame direction of every bone. ``correct`` takes the K
bodies of one sensor frame at once (``xyz (K,J,3)``, ``state (K,J)`` for slots ``rows (K,)``)
and returns the positions to filter and their corrected states: a tracked joint keeps its
measurement (it is marked fitted, F, when its bone is off its learned length by more than
``tolerance``); a hidden one (not tracked) is rebuilt from its nearest seen ancestor along each
hidden bone's last seen direction, turned with the body and with the swing of the anchor bone
(E).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import correct, smooth
from edge.core.frame import E, F, N, T
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
Rows = smooth.Rows

TRUST = 3.0  # a twin lends its length once it has this many samples
MIN_BONE = 0.01  # m: a shorter measured bone is two joints bunched up, not a sample
# m: the longest a bone can be, by the group of its child joint (a thigh is about 0.45, a
# Kinect hand bone under 0.1): a longer one is a glitch
MAX_BONE = {"torso": 0.6, "head": 0.4, "arm": 0.5, "hand": 0.15, "leg": 0.6, "foot": 0.3}
OUTLIER = 0.2  # once learned, a length sample pulls by at most this (relative) × rate


class Proportions:
    """Bone statistics and last seen directions of every body slot of one sensor."""

    def __init__(self, slots: int, topo: Topology, cfg: config.Pipeline) -> None:
        B = topo.n_bones
        self.topo = topo
        self.tb = correct.tables(topo)
        self.max_bone = np.array([MAX_BONE[topo.group[c]] for c in topo.bone_child.tolist()])
        self.length = np.zeros((slots, B))
        self.seen = np.zeros((slots, B))
        self.first = np.full((slots, B, cfg.bone_samples), np.inf)
        self.rot = np.broadcast_to(np.eye(3), (slots, 3, 3)).copy()
        self.body_dir = np.zeros((slots, B, 3))
        self.snap = np.zeros((slots, B, B, 3))  # every bone's direction when each was seen
        self.known = np.zeros((slots, B), dtype=bool)
        self.configure(cfg)

    def configure(self, cfg: config.Pipeline) -> None:
        self.cfg = cfg
        self.alpha = 1.0 - 0.5 ** ((1.0 / 30.0) / cfg.bone_halflife)

    def reset(self, row: int) -> None:
        """Forget slot ``row`` (a new body takes it)."""
        self.length[row] = 0.0
        self.seen[row] = 0.0
        self.first[row] = np.inf
        self.rot[row] = np.eye(3)
        self.known[row] = False

    def held(self, rows: Rows) -> tuple[Array, Array]:
        """What the output holds each bone to: (length (K,B) m, tolerance σ (K,B) m).

        A bone never seen takes its twin's length once the twin has ``TRUST`` samples; one with
        neither is not held (σ = ``fit.LOOSE``); the tolerance is ``bone_tolerance`` of the
        length."""
        from edge.core.fit import LOOSE

        L, n = self.length[rows], self.seen[rows]
        if n.min() > 0:  # every bone has its own length
            return L, np.where(L > 0, self.cfg.bone_tolerance * L, LOOSE)
        m = self.tb.mirror
        twin = (n[:, m] >= TRUST) & (n <= 0)
        L = np.where(twin, L[:, m], L)
        has = (n > 0) | twin
        sigma = self.cfg.bone_tolerance * L
        return L, np.where(has & (L > 0), sigma, LOOSE)

    def correct(self, rows: Rows, xyz: Array, st: npt.NDArray[np.int8]
                ) -> tuple[Array, npt.NDArray[np.int8]]:
        """Learn from the K bodies of one frame; return positions to filter and states."""
        tb, cfg, topo = self.tb, self.cfg, self.topo
        child = tb.child_sel
        bones = correct.bone_vectors(xyz, topo)
        length = correct.lengths(bones)
        sc, sp = st[:, child], np.take(st, tb.parent, axis=1)  # the states at both ends
        both = (sc == T) & (sp == T)
        # 1. bone lengths, learned where both ends are seen (tracked or inferred, not bunched)
        use = (sc > N) & (sp > N)
        use &= (length > MIN_BONE) & (length < self.max_bone)
        L0, n0 = self.length[rows], self.seen[rows].copy()  # n0: before this frame
        first = self.first[rows]
        L, n = correct.learn_lengths(L0, n0, first, length, use, self.alpha, OUTLIER)
        self.length[rows], self.seen[rows], self.first[rows] = L, n, first
        # 2. the body frame, and each tracked bone's direction in it: u = Rᵀ d (row form)
        rot = correct.body_axes(xyz, st, self.body_dir[rows][:, tb.hips],
                                self.known[rows][:, tb.hips], self.rot[rows], topo)
        self.rot[rows] = rot
        u_now = np.matmul(bones, rot)
        u_now /= np.maximum(length, 1e-9)[..., None]
        body_dir = np.where(both[..., None], u_now, self.body_dir[rows])
        # every bone's direction as this one is seen: snap[r, b] = u_now[k] where both[k, b]
        if isinstance(rows, slice):
            np.copyto(self.snap[rows], u_now[:, None], where=both[:, :, None, None])
        else:
            k, b = np.nonzero(both)
            self.snap[rows[k], b] = u_now[k]
        known = self.known[rows] | both
        self.body_dir[rows], self.known[rows] = body_dir, known
        # 3. states: fitted (F) where a tracked bone's measured length is off by more than the
        # paper's tolerance; estimated (E) where a joint is not tracked and can be rebuilt
        out = st.copy()
        sub = out[:, child]
        sub[both & (n0 > 0) & (np.abs(length - L) > cfg.tolerance * L)] = F
        Lh, has, dir_h, known_h = correct.with_mirror(L, n, body_dir, known, tb, TRUST)
        hid = (sc == N) & known_h & has
        if np.count_nonzero(hid):
            xyz = self._estimate(rows, xyz, hid, u_now, dir_h, known_h, Lh, rot)
            sub[hid] = E
        out[:, child] = sub
        return xyz, out

    def _estimate(self, rows: Rows, xyz: Array, hid: Mask, u_now: Array, body_dir: Array,
                  known: Mask, L: Array, rot: Array) -> Array:
        """Rebuild the hidden joints ``hid`` (K,B, by bone): each hidden bone takes its last
        seen body-frame direction, turned by the swing its anchor bone (the bone into the
        nearest seen ancestor) has made since, back into camera axes at its learned length."""
        tb = self.tb
        hidden = np.zeros(xyz.shape[:2], dtype=bool)
        hidden[:, tb.child_sel] = hid
        a = correct.anchors(hidden, tb)
        ab = tb.bone_of[a[:, tb.child_sel]]  # (K,B) anchor bone of each bone, -1 at the root
        k = np.arange(len(ab))[:, None]
        # the anchor bone must be a limb bone (not the root), seen before, its parent end seen
        ok = tb.leads[ab] & hid & known[k, ab] & ~hidden[k, tb.parent[ab]]
        u = body_dir
        if np.count_nonzero(ok):
            then = self.snap[rows][k, tb.bones, ab]  # the anchor bone when this one was seen
            u = np.where(ok[..., None], correct.swing(then, u_now[k, ab], u), u)
        est = np.matmul(u, np.swapaxes(rot, -1, -2))  # d = R u
        est *= L[..., None]
        return correct.rebuild_hidden(xyz, hidden, est, tb, a)
