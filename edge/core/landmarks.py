"""MediaPipe Pose landmarks → one Kinect v2 body in Kinect camera space (pure maths).

MediaPipe Pose gives, per image, 33 landmarks twice: normalised image coordinates ``uv (L,2)``
(x right, y down, 0–1 of the image's width and height) and metric "world" coordinates
``world (L,3)`` in metres, centred between the hips, with the camera's axes (x right, y down,
z away from the camera), plus a visibility ``vis (L,)`` in 0–1. The world landmarks have the
person's shape and size but not where the person stands. ``place`` finds that: the translation
``T`` that makes the pinhole projection of ``world + T`` fall on ``uv``, for a camera of the
given horizontal field of view. The scale between the metric skeleton and its size in pixels
fixes the distance. ``to_kinect`` maps the placed landmarks onto the Kinect v2 joints with the
affine weights of ``edge/core/topologies/mediapipe_pose.toml`` and turns visibility into states.

Kinect camera space (docs/wire-format.md) has +x to the sensor's left, +y up, +z away from the
sensor; the camera's own axes (x right, y down) are turned into it by negating x and y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import numpy.typing as npt

from edge.core import frame, topology
from edge.errors import EdgeError

Array = npt.NDArray[np.float64]

MIN_DEPTH = 0.3  # m: nearer than this the fit is degenerate (a face filling the image)
MAX_DEPTH = 12.0  # m: farther than any webcam sees a body


@dataclass(frozen=True, eq=False)
class Mapping:
    """A landmark set mapped onto a topology.

    Attributes:
        landmarks: the L landmark names in the detector's order.
        target: the topology joints are produced for (``kinect_v2``).
        weights: (J, L) float64; joint j = Σ_l weights[j, l] · landmark l, each row sums to 1.
        cap: (J,) int8, the highest state each joint may have (``I`` for extrapolated joints).
        tracked, inferred: visibility thresholds of the states T and I.
        margin: a landmark this far outside the image (fraction of its size) is not tracked.
    """

    landmarks: tuple[str, ...]
    target: str
    weights: Array
    cap: npt.NDArray[np.int8]
    tracked: float
    inferred: float
    margin: float


@cache
def mapping(name: str = "mediapipe_pose") -> Mapping:
    """Load and check a bundled landmark mapping (cached)."""
    tab = topology.table(name)
    try:
        lms = tuple(tab["landmarks"])
        target = str(tab["target"])
        rows = tab[target]
        vis = tab["visibility"]
    except KeyError as exc:
        raise EdgeError(f"mapping {name}: missing key {exc}") from None
    topo = topology.get(target)
    index = {n: i for i, n in enumerate(lms)}
    W = np.zeros((topo.n_joints, len(lms)))
    for joint, row in rows.items():
        if joint not in topo.index:
            raise EdgeError(f"mapping {name}: {joint!r} is not a {target} joint")
        for lm, w in row.items():
            if lm not in index:
                raise EdgeError(f"mapping {name}: joint {joint} uses unknown landmark {lm!r}")
            W[topo.index[joint], index[lm]] = float(w)
    sums = W.sum(axis=1)
    bad = [topo.joints[j] for j in np.flatnonzero(np.abs(sums - 1.0) > 1e-9)]
    if bad:
        raise EdgeError(f"mapping {name}: weights of {', '.join(bad)} do not sum to 1 "
                        "(every joint needs landmarks)")
    cap = np.full(topo.n_joints, frame.T, dtype=np.int8)
    for joint in tab.get("at_most_inferred", []):
        cap[topo.index[joint]] = frame.I
    return Mapping(lms, target, W, cap, float(vis["tracked"]), float(vis["inferred"]),
                   float(vis["margin"]))


def focal_px(width: int, fov_deg: float) -> float:
    """Focal length in pixels of a pinhole camera ``width`` px wide with horizontal field of
    view ``fov_deg``: f = (W/2) / tan(fov/2)."""
    return 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)


def place(world: Array, uv_px: Array, weight: Array, f: float, cx: float, cy: float
          ) -> Array | None:
    """Translation ``T (3,)`` m (camera axes) putting ``world (L,3)`` where the image sees it.

    Projection u = f (X + tx)/(Z + tz) + cx is linear in T once multiplied out:
        f·tx − (u − cx)·tz = (u − cx)·Z − f·X,   f·ty − (v − cy)·tz = (v − cy)·Z − f·Y,
    two rows per landmark, solved by weighted least squares (weights: visibility). None when
    fewer than 3 landmarks carry weight or the depth comes out outside MIN_DEPTH…MAX_DEPTH.
    """
    use = weight > 0.0
    if int(use.sum()) < 3:
        return None
    X, Y, Z = world[use, 0], world[use, 1], world[use, 2]
    du, dv = uv_px[use, 0] - cx, uv_px[use, 1] - cy
    w = np.sqrt(weight[use])
    n = len(X)
    A = np.zeros((2 * n, 3))
    b = np.empty(2 * n)
    A[:n, 0] = f
    A[:n, 2] = -du
    b[:n] = du * Z - f * X
    A[n:, 1] = f
    A[n:, 2] = -dv
    b[n:] = dv * Z - f * Y
    ww = np.concatenate([w, w])
    T, *_ = np.linalg.lstsq(A * ww[:, None], b * ww, rcond=None)
    if not (MIN_DEPTH <= T[2] <= MAX_DEPTH):
        return None
    return np.asarray(T, dtype=np.float64)


def states(m: Mapping, uv: Array, vis: Array) -> npt.NDArray[np.int8]:
    """Per-landmark states (L,) from visibility and whether the landmark is in the image."""
    out = np.where(vis >= m.tracked, frame.T,
                   np.where(vis >= m.inferred, frame.I, frame.N)).astype(np.int8)
    outside = ((uv < 0.0) | (uv > 1.0)).any(axis=1)
    far = ((uv < -m.margin) | (uv > 1.0 + m.margin)).any(axis=1)
    out[outside] = np.minimum(out[outside], frame.I)
    out[far] = frame.N
    return out


def joint_states(m: Mapping, lm_state: npt.NDArray[np.int8]) -> npt.NDArray[np.int8]:
    """(J,) joint states: the lowest state of the landmarks a joint uses, capped by ``m.cap``."""
    used = m.weights != 0.0  # (J, L)
    lowest = np.where(used, lm_state[None, :], frame.T).min(axis=1)
    out: npt.NDArray[np.int8] = np.minimum(lowest, m.cap).astype(np.int8)
    return out


def to_kinect(m: Mapping, world: Array, uv: Array, vis: Array, width: int, height: int,
              fov_deg: float) -> tuple[Array, npt.NDArray[np.int8]] | None:
    """One body in Kinect camera space: ``xyz (J,3)`` m and ``state (J,)``, or None when it
    cannot be placed (too few landmarks in view).

    ``world (L,3)`` m and ``uv (L,2)`` normalised are MediaPipe's two landmark sets, ``vis (L,)``
    their visibility, ``width × height`` the image in pixels, ``fov_deg`` its horizontal field
    of view.
    """
    lm_state = states(m, uv, vis)
    f = focal_px(width, fov_deg)
    uv_px = uv * np.array([width, height], dtype=np.float64)
    weight = np.where(lm_state == frame.T, vis, 0.0)
    T = place(world, uv_px, weight, f, width / 2.0, height / 2.0)
    if T is None:
        return None
    cam = world + T  # camera axes: x right, y down, z forward
    kin = cam * np.array([-1.0, -1.0, 1.0])  # Kinect: x to the sensor's left, y up
    xyz = m.weights @ kin  # (J,L) @ (L,3)
    return np.ascontiguousarray(xyz), joint_states(m, lm_state)
