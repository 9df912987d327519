"""The paper's correction stage (§3.2–3.3), as a baseline: moving-average fit, Algorithm 2.

State per body slot: a moving window of the accepted lengths of each bone and the last tracked
direction of each bone. ``correct`` takes the K bodies of one frame at once (see
``correct.average_fit`` and ``correct.paper_positions`` for the maths).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import correct, smooth
from edge.core.frame import E, F, T
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
Rows = smooth.Rows


class PaperFit:
    """Moving windows of bone lengths and last tracked directions of every body slot."""

    def __init__(self, slots: int, topo: Topology, cfg: config.Pipeline) -> None:
        B = topo.n_bones
        self.topo = topo
        self.cfg = cfg
        self.ring = np.zeros((slots, B, cfg.window))
        self.count = np.zeros((slots, B), dtype=np.int64)
        self.last_dir = np.zeros((slots, B, 3))
        self.known = np.zeros((slots, B), dtype=bool)

    def configure(self, cfg: config.Pipeline) -> None:
        self.cfg = cfg

    def reset(self, row: int) -> None:
        self.count[row] = 0
        self.known[row] = False

    def correct(self, rows: Rows, xyz: Array, st: npt.NDArray[np.int8]
                ) -> tuple[Array, npt.NDArray[np.int8]]:
        """Fit tracked joints to the moving average, estimate the others (K bodies)."""
        topo, W, tol = self.topo, self.cfg.window, self.cfg.tolerance
        tracked = st == T
        length = correct.lengths(correct.bone_vectors(xyz, topo))
        both = tracked[:, topo.child_sel] & np.take(tracked, topo.bone_parent, axis=1)
        count = self.count[rows]
        n = np.minimum(count, W)
        mean = self.ring[rows].sum(axis=-1) / np.maximum(n, 1)
        accept, _ = correct.average_fit(length, mean, n, W, tol)
        accept &= both
        k, b = np.nonzero(accept)
        ri = smooth.index(rows)
        self.ring[ri[k], b, count[k, b] % W] = length[k, b]  # drop the oldest, append
        self.count[ri[k], b] += 1
        d = correct.unit(correct.bone_vectors(xyz, topo))
        self.last_dir[rows] = np.where(both[..., None], d, self.last_dir[rows])
        self.known[rows] |= both
        count = self.count[rows]
        has = (count > 0) & self.known[rows]
        mean = self.ring[rows].sum(axis=-1) / np.maximum(np.minimum(count, W), 1)
        z, fit, hidden = correct.paper_positions(xyz, tracked, mean, has, count >= W,
                                                 self.last_dir[rows], tol, topo)
        out = st.copy()
        sub = out[:, topo.bone_child]
        sub[fit] = F
        sub[hidden] = E
        out[:, topo.bone_child] = sub
        return z, out
