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

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import correct, smooth
from edge.core.fit import LOOSE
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


@dataclass(frozen=True)
class _Masks:
    """Per bone (K,B), from a frame's states: ``both`` ends tracked; ``ends_seen`` both ends
    tracked or inferred and ``lost`` the child not tracked (N), None when every joint is
    seen; ``when`` (K,B+P,1) ``both`` of what ``Proportions.dirs`` holds. Read only."""

    key: bytes
    both: Mask
    ends_seen: Mask | None
    lost: Mask | None
    when: Mask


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
        # directions in the body frame, one array (one update per frame) in two parts:
        # body_dir[r, b] every bone's last seen direction; snap[r, p] lead bone tb.lead_a[p]'s
        # direction when bone tb.lead_b[p] was last seen
        self.dirs = np.zeros((slots, B + len(self.tb.lead_b), 3))
        self.body_dir, self.snap = self.dirs[:, :B], self.dirs[:, B:]
        self.known = np.zeros((slots, B), dtype=bool)
        self._held: tuple[Rows, Array, Array] | None = None  # held()'s last answer
        self._last_masks: _Masks | None = None
        self.configure(cfg)

    def configure(self, cfg: config.Pipeline) -> None:
        self.cfg = cfg
        self.alpha = 1.0 - 0.5 ** ((1.0 / 30.0) / cfg.bone_halflife)
        self._held = None

    def reset(self, row: int) -> None:
        """Forget slot ``row`` (a new body takes it)."""
        self.length[row] = 0.0
        self.seen[row] = 0.0
        self.first[row] = np.inf
        self.rot[row] = np.eye(3)
        self.known[row] = False
        self._held = None

    def held(self, rows: Rows) -> tuple[Array, Array]:
        """What the output holds each bone to: (length (K,B) m, tolerance σ (K,B) m).

        A bone never seen takes its twin's length once the twin has ``TRUST`` samples; one with
        neither is not held (σ = ``fit.LOOSE``); the tolerance is ``bone_tolerance`` of the
        length. The answer stands until the next ``correct``, ``reset`` or ``configure`` (the
        output ticks faster than frames come): do not write into it."""
        last = self._held
        if last is not None and isinstance(rows, slice) and last[0] == rows:
            return last[1], last[2]
        L, n = self.length[rows], self.seen[rows]
        if np.count_nonzero(n) == n.size:  # every bone has its own length (n ≥ 0: a count)
            sigma = self.cfg.bone_tolerance * L
            if np.count_nonzero(L > 0) < L.size:
                sigma = np.where(L > 0, sigma, LOOSE)
        else:
            m = self.tb.mirror
            twin = (n[:, m] >= TRUST) & (n <= 0)
            L = np.where(twin, L[:, m], L)
            has = (n > 0) | twin
            sigma = np.where(has & (L > 0), self.cfg.bone_tolerance * L, LOOSE)
        if isinstance(rows, slice):
            self._held = rows, L, sigma
        return L, sigma

    def correct(self, rows: Rows, xyz: Array, st: npt.NDArray[np.int8]
                ) -> tuple[Array, npt.NDArray[np.int8]]:
        """Learn from the K bodies of one frame; return positions to filter and states."""
        tb, cfg = self.tb, self.cfg
        child = tb.child_sel
        view = isinstance(rows, slice)  # the slots' rows are views: updated in place
        self._held = None
        pos = np.ascontiguousarray(xyz)  # (the pipeline's are strided: gathers cost more)
        bones = correct.bone_vectors(pos, self.topo)
        length = correct.lengths(bones)
        masks = self._masks(st)
        both = masks.both
        # 1. bone lengths, learned where both ends are seen (tracked or inferred, not bunched)
        use = length > MIN_BONE
        if masks.ends_seen is not None:
            use &= masks.ends_seen
        use &= length < self.max_bone
        L, n, first = self.length[rows], self.seen[rows], self.first[rows]
        had = None if np.count_nonzero(n) == n.size else n > 0  # a length before this frame
        correct.learn_lengths_into(L, n, first, length, use, self.alpha, OUTLIER)
        if not view:
            self.length[rows], self.seen[rows], self.first[rows] = L, n, first
        # 2. the body frame, and each tracked bone's direction in it: u = Rᵀ d (row form)
        hips = tb.hip_bones
        rot = correct.body_axes(pos, st, self.body_dir[rows].take(hips, axis=1),
                                self.known[rows].take(hips, axis=1), self.rot[rows], self.topo)
        self.rot[rows] = rot
        u_now = np.matmul(bones, rot)
        u_now /= np.maximum(length, 1e-9)[..., None]
        # where tracked: body_dir = u_now, and the lead bones' directions as each bone below
        # them is seen, snap[r, p] = u_now[k, a] where both[k, b] for the pairs p = (b, a)
        now = u_now.take(tb.dir_from, axis=1)
        if view:
            np.copyto(self.dirs[rows], now, where=masks.when)
            known = self.known[rows]
            known |= both
        else:
            self.dirs[rows] = np.where(masks.when, now, self.dirs[rows])
            known = self.known[rows] | both
            self.known[rows] = known
        # 3. states: fitted (F) where a tracked bone's measured length is off by more than the
        # paper's tolerance; estimated (E) where a joint is not tracked and can be rebuilt
        out = st.copy()
        off = np.abs(length - L) > cfg.tolerance * L
        off &= both
        if had is not None:
            off &= had
        hid = None
        if masks.lost is not None:  # a joint not tracked (N) may be rebuilt
            body_dir = self.body_dir[rows]
            Lh, has, dir_h, known_h = correct.with_mirror(L, n, body_dir, known, tb, TRUST)
            hid = masks.lost & known_h & has
            if not np.count_nonzero(hid):
                hid = None
        if hid is not None or np.count_nonzero(off):
            sub = out[:, child]
            sub[off] = F
            if hid is not None:
                xyz = self._estimate(rows, xyz, hid, u_now, dir_h, known_h, Lh, rot)
                sub[hid] = E
            if not isinstance(child, slice):  # a slice is a view: already written
                out[:, child] = sub
        return xyz, out

    def _masks(self, st: npt.NDArray[np.int8]) -> _Masks:
        """What the states ``st`` (K,J) say about each bone (K,B); a frame's states are often
        the last frame's (the answer is kept for them)."""
        key = st.tobytes()
        last = self._last_masks
        if last is not None and last.key == key:  # (J per body: the same K)
            return last
        tb = self.tb
        child, parent = tb.child_sel, tb.parent
        tracked = st == T
        both = tracked[:, child] & tracked.take(parent, axis=1)
        seen = st > N
        if np.count_nonzero(seen) == seen.size:  # every joint tracked or inferred
            use, lost = None, None
        else:
            use = seen[:, child] & seen.take(parent, axis=1)
            lost = st[:, child] == N
        when = both.take(tb.dir_from_seen, axis=1)[..., None]
        self._last_masks = _Masks(key, both, use, lost, when)
        return self._last_masks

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
            # the anchor bone when this one was seen
            then = self.snap[rows][k, tb.lead_pair[tb.bones, ab]]
            u = np.where(ok[..., None], correct.swing(then, u_now[k, ab], u), u)
        est = np.matmul(u, np.swapaxes(rot, -1, -2))  # d = R u
        est *= L[..., None]
        return correct.rebuild_hidden(xyz, hidden, est, tb, a)
