"""VRChat OSC trackers from a rig: camera space → Unity play space, positions and Euler angles.

Unity is left-handed (x right, y up, z forward). The rig frame (docs/rig.md) becomes Unity's by
mirroring z: ``p_u = (x, y, −z)``, ``q_u = (w, −x, −y, z)``; the rest T-pose, facing the sensor
(−z), then faces Unity's +z. The play space is that frame turned about y by ``yaw`` and moved so
the floor is y = 0 and the calibration's hips stand over the origin::

    p_play = R_y(yaw) (p_u − (o_x, floor, o_z)),   q_play = q_yaw ⊗ q_u

``unity_euler`` gives the angles Unity's ``Quaternion.Euler(x, y, z)`` takes (it rotates about
z, then x, then y: ``R = R_y R_x R_z``), in degrees, which is what VRChat's
``/tracking/trackers/<n>/rotation`` expects.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge.core import quat, rig

Arr = npt.NDArray[np.float64]

# kind → (tracker number, bone whose world rotation it carries, joint where it sits); the
# numbers are fixed per kind so VRChat's assignment survives changing --trackers.
KINDS: dict[str, tuple[tuple[str, str, str], ...]] = {
    "hip": (("1", "Hips", "SpineBase"),),
    "chest": (("2", "Chest", "SpineShoulder"),),
    "feet": (("3", "LeftFoot", "AnkleLeft"), ("4", "RightFoot", "AnkleRight")),
    "knees": (("5", "LeftLowerLeg", "KneeLeft"), ("6", "RightLowerLeg", "KneeRight")),
    "elbows": (("7", "LeftUpperArm", "ElbowLeft"), ("8", "RightUpperArm", "ElbowRight")),
}
HEAD = ("head", "Head", "Head")
DEFAULT_KINDS = ("hip", "chest", "feet", "knees", "elbows")
FLOOR_JOINTS = ("FootLeft", "FootRight")


def to_unity(p: Arr, q: Arr) -> tuple[Arr, Arr]:
    """Rig-frame positions ``(..., 3)`` and rotations ``(..., 4)`` in Unity's frame (z mirror)."""
    return p * np.array([1.0, 1.0, -1.0]), q * np.array([1.0, -1.0, -1.0, 1.0])


def unity_euler(q: Arr) -> Arr:
    """Unity Euler angles ``(..., 3)`` in degrees (x, y, z) of Unity-frame quaternions, so
    that ``Quaternion.Euler(x, y, z)`` is ``q``: from ``R = R_y R_x R_z``, ``x = asin(−R₁₂)``,
    ``y = atan2(R₀₂, R₂₂)``, ``z = atan2(R₁₀, R₁₁)`` (at x = ±90°: z = 0, y takes it all)."""
    m = quat.to_matrix(quat.normalize(q))
    sx = np.clip(-m[..., 1, 2], -1.0, 1.0)
    x = np.arcsin(sx)
    lock = np.abs(sx) > 0.999999
    y = np.where(lock, np.arctan2(-m[..., 2, 0], m[..., 0, 0]), np.arctan2(m[..., 0, 2],
                                                                            m[..., 2, 2]))
    z = np.where(lock, 0.0, np.arctan2(m[..., 1, 0], m[..., 1, 1]))
    out: Arr = np.degrees(np.stack((x, y, z), axis=-1))
    return out


def yaw_quat(yaw_deg: float) -> Arr:
    """Rotation about Unity's y by ``yaw_deg``."""
    return quat.about(np.array([0.0, 1.0, 0.0]), np.array(np.radians(yaw_deg)))


def facing_yaw(q_hips_unity: Arr) -> float:
    """The yaw (degrees) that turns a body with hips rotation ``q`` (Unity frame) to face +z."""
    f = quat.rotate(q_hips_unity, np.array([0.0, 0.0, 1.0]))
    return float(-np.degrees(np.arctan2(f[0], f[2])))


@dataclass(frozen=True)
class PlaySpace:
    """Unity frame → play space: floor height (camera y, m), the origin's x and z (Unity
    frame, m) and the yaw (degrees)."""

    floor: float = 0.0
    origin_x: float = 0.0
    origin_z: float = 0.0
    yaw: float = 0.0

    def apply(self, p_u: Arr, q_u: Arr) -> tuple[Arr, Arr]:
        """Unity-frame positions and rotations → play space."""
        qy = yaw_quat(self.yaw)
        shifted = p_u - np.array([self.origin_x, self.floor, self.origin_z])
        return quat.rotate(qy, shifted), quat.mul(qy, q_u)


def calibrate(samples: list[tuple[Arr, Arr]], yaw: float | None = None,
              height: float | None = None) -> PlaySpace:
    """The play space from the first seconds of a body: ``samples`` of (joint positions
    ``(J, 3)`` rig frame, hips rotation ``(4,)`` rig frame). The floor is the median of the lower
    foot's height (feet on the floor), the facing the mean hips forward; ``yaw`` (degrees) and
    ``height`` (the sensor's height above the floor, m) override them."""
    tab = rig.table()
    ix = tab.topo.index
    feet = [ix[j] for j in FLOOR_JOINTS]
    hips = ix["SpineBase"]
    xyz = np.stack([s[0] for s in samples])
    floor = float(np.median(xyz[:, feet, 1].min(axis=1))) if height is None else -height
    p_u, q_u = to_unity(xyz[:, hips], np.stack([s[1] for s in samples]))
    if yaw is None:
        fwd = quat.rotate(q_u, np.array([0.0, 0.0, 1.0])).mean(axis=0)
        yaw = float(-np.degrees(np.arctan2(fwd[0], fwd[2])))
    return PlaySpace(floor, float(np.median(p_u[:, 0])), float(np.median(p_u[:, 2])), yaw)


def trackers(kinds: tuple[str, ...], xyz: Arr, g: Arr, space: PlaySpace
             ) -> list[tuple[str, Arr, Arr]]:
    """``(name, position (3,) m, Unity Euler (3,) degrees)`` in play space for each tracker of
    ``kinds`` and the head, from joint positions ``xyz (J, 3)`` and global bone rotations
    ``g (B, 4)`` (rig frame)."""
    tab = rig.table()
    ix = tab.topo.index
    bi = {n: i for i, n in enumerate(rig.NAMES)}
    rows = [r for k in kinds for r in KINDS[k]] + [HEAD]
    p = xyz[[ix[r[2]] for r in rows]]
    q = g[[bi[r[1]] for r in rows]]
    p_play, q_play = space.apply(*to_unity(p, q))
    eul = unity_euler(q_play)
    return [(r[0], p_play[i], eul[i]) for i, r in enumerate(rows)]
