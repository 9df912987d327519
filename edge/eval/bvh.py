"""BVH motion capture → Kinect v2 joint positions (ground truth for ``edge eval``).

``load(path)`` parses a BVH file (hierarchy, per-joint channel order, motion) and runs forward
kinematics over all frames at once; ``kinect_joints(motion)`` maps the CMU skeletons (both the
original ``Hips/LeftUpLeg/LeftArm…`` naming and the ``Hips/LeftHip/LeftShoulder…`` naming of the
scaled files) to the 25 Kinect v2 joints, in metres with y up. CMU data: mocap.cs.cmu.edu.

BVH convention: a joint's world transform is its parent's times ``T(offset) · R``, where ``R`` is
the product of the joint's rotation channels in the order listed (``Zrotation Yrotation
Xrotation`` → ``R = Rz · Ry · Rx``, column vectors, degrees).
"""

from __future__ import annotations

import gzip
import os
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge.core import topology
from edge.errors import EdgeError

Array = npt.NDArray[np.float64]

CMU_UNIT = 0.0254 / 0.45  # m: CMU ASF/BVH lengths are inches divided by 0.45


@dataclass(frozen=True)
class Motion:
    """Forward-kinematics result: world positions of every joint and end site.

    Attributes:
        names: joint names; an end site is ``<parent>_End``.
        xyz: (T, N, 3) positions in file units, y up.
        dt: frame time, s.
        scale: metres per file unit (detected from the skeleton's height).
    """

    names: tuple[str, ...]
    xyz: Array
    dt: float
    scale: float


def _rot(axis: str, deg: Array) -> Array:
    """(T,) angles in degrees → (T,3,3) rotations about x, y or z."""
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "Y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.moveaxis(np.array(rows), (0, 1), (-2, -1))


def load(path: str | os.PathLike[str]) -> Motion:
    """Parse a BVH file (``.bvh`` or gzipped ``.bvh.gz``) and compute world positions of all
    joints and end sites."""
    opener = gzip.open if str(path).endswith(".gz") else open
    with opener(path, "rt", encoding="utf-8") as fh:
        tokens = fh.read().split()
    names: list[str] = []
    parent: list[int] = []
    offset: list[list[float]] = []
    channels: list[list[str]] = []
    stack: list[int] = []
    i = 0
    try:
        while tokens[i] != "MOTION":
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                names.append(tokens[i + 1])
                parent.append(stack[-1] if stack else -1)
                offset.append([0.0, 0.0, 0.0])
                channels.append([])
                i += 2
            elif tok == "End":
                names.append(names[stack[-1]] + "_End")
                parent.append(stack[-1])
                offset.append([0.0, 0.0, 0.0])
                channels.append([])
                i += 2
            elif tok == "{":
                stack.append(len(names) - 1)
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                offset[stack[-1]] = [float(t) for t in tokens[i + 1:i + 4]]
                i += 4
            elif tok == "CHANNELS":
                n = int(tokens[i + 1])
                channels[stack[-1]] = tokens[i + 2:i + 2 + n]
                i += 2 + n
            else:
                i += 1
        n_frames = int(tokens[i + 2])
        dt = float(tokens[i + 5])
        n_ch = sum(len(c) for c in channels)
        values = np.array(tokens[i + 6:i + 6 + n_frames * n_ch], dtype=np.float64)
        data = values.reshape(n_frames, n_ch)
    except (IndexError, ValueError) as exc:
        raise EdgeError(f"{path}: not a readable BVH file ({exc})") from None
    N, T = len(names), n_frames
    pos = np.zeros((T, N, 3))
    rot = np.zeros((T, N, 3, 3))
    col = 0
    for j in range(N):
        local_t = np.broadcast_to(np.array(offset[j]), (T, 3)).copy()
        local_r = np.broadcast_to(np.eye(3), (T, 3, 3)).copy()
        for ch in channels[j]:
            v = data[:, col]
            col += 1
            if ch.endswith("position"):
                local_t[:, "XYZ".index(ch[0])] += v
            else:
                local_r = local_r @ _rot(ch[0], v)  # R = R_c1 · R_c2 · R_c3
        p = parent[j]
        if p < 0:
            pos[:, j], rot[:, j] = local_t, local_r
        else:
            pos[:, j] = pos[:, p] + np.einsum("tij,tj->ti", rot[:, p], local_t)
            rot[:, j] = rot[:, p] @ local_r
    return Motion(tuple(names), pos, dt, _detect_scale(pos[0]))


def _detect_scale(rest: Array) -> float:
    """Metres per file unit, from the first frame's height (top to bottom)."""
    height = float(rest[:, 1].max() - rest[:, 1].min())
    if 0.8 <= height <= 2.5:
        return 1.0
    if 8.0 <= height <= 50.0:
        return CMU_UNIT
    if 80.0 <= height <= 250.0:
        return 0.01
    raise EdgeError(f"cannot tell the units of a skeleton {height:g} units tall")


# Kinect v2 joint → (BVH joint, BVH joint, blend): position = (1-w)·a + w·b. The first name
# found among the alternatives (separated by "|") is used.
_MAP: dict[str, tuple[str, str, float]] = {
    "SpineBase": ("Hips", "Hips", 0.0),
    "SpineMid": ("Spine|Chest", "Spine|Chest", 0.0),
    "Neck": ("Neck1|Neck", "Neck1|Neck", 0.0),
    "Head": ("Head", "Head_End", 0.5),
    "ShoulderLeft": ("LeftArm|LeftShoulder", "LeftArm|LeftShoulder", 0.0),
    "ElbowLeft": ("LeftForeArm|LeftElbow", "LeftForeArm|LeftElbow", 0.0),
    "WristLeft": ("LeftHand|LeftWrist", "LeftHand|LeftWrist", 0.0),
    "HandLeft": ("LFingers", "LFingers", 0.0),
    "ShoulderRight": ("RightArm|RightShoulder", "RightArm|RightShoulder", 0.0),
    "ElbowRight": ("RightForeArm|RightElbow", "RightForeArm|RightElbow", 0.0),
    "WristRight": ("RightHand|RightWrist", "RightHand|RightWrist", 0.0),
    "HandRight": ("RFingers", "RFingers", 0.0),
    "HipLeft": ("LeftUpLeg|LeftHip", "LeftUpLeg|LeftHip", 0.0),
    "KneeLeft": ("LeftLeg|LeftKnee", "LeftLeg|LeftKnee", 0.0),
    "AnkleLeft": ("LeftFoot|LeftAnkle", "LeftFoot|LeftAnkle", 0.0),
    "FootLeft": ("LeftToeBase|LeftToe", "LeftToeBase|LeftToe", 0.0),
    "HipRight": ("RightUpLeg|RightHip", "RightUpLeg|RightHip", 0.0),
    "KneeRight": ("RightLeg|RightKnee", "RightLeg|RightKnee", 0.0),
    "AnkleRight": ("RightFoot|RightAnkle", "RightFoot|RightAnkle", 0.0),
    "FootRight": ("RightToeBase|RightToe", "RightToeBase|RightToe", 0.0),
    "SpineShoulder": ("lowerneck|Neck", "lowerneck|Neck", 0.0),
    "HandTipLeft": ("LFingers_End", "LFingers_End", 0.0),
    "ThumbLeft": ("LThumb_End", "LThumb_End", 0.0),
    "HandTipRight": ("RFingers_End", "RFingers_End", 0.0),
    "ThumbRight": ("RThumb_End", "RThumb_End", 0.0),
}


def _find(names: tuple[str, ...], alternatives: str) -> int:
    for name in alternatives.split("|"):
        if name in names:
            return names.index(name)
    raise EdgeError(f"BVH skeleton has none of {alternatives.replace('|', ', ')}")


def kinect_joints(motion: Motion) -> Array:
    """(T, 25, 3) Kinect v2 joint positions in metres (wire order), y up, from a CMU skeleton."""
    topo = topology.get("kinect_v2")
    idx_a = [_find(motion.names, _MAP[j][0]) for j in topo.joints]
    idx_b = [_find(motion.names, _MAP[j][1]) for j in topo.joints]
    w = np.array([_MAP[j][2] for j in topo.joints])[None, :, None]
    xyz: Array = ((1.0 - w) * motion.xyz[:, idx_a] + w * motion.xyz[:, idx_b]) * motion.scale
    return xyz
