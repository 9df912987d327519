"""Skeleton topologies as data: joint names, the bone tree, and matrices derived from it.

A topology is a table (``edge/topologies/<name>.toml``), not code: each joint names its parent
and its group. Bone ``b`` joins joint ``bone_child[b]`` to its parent ``bone_parent[b]``; every
joint but the root is the child of exactly one bone, so ``B = J - 1``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from typing import Any

import numpy as np
import numpy.typing as npt

from edge.errors import EdgeError, FrameError

GROUPS = ("torso", "head", "arm", "hand", "leg", "foot")


@dataclass(frozen=True, eq=False)
class Topology:
    """One skeleton layout and the index arrays the vectorised core needs.

    Attributes:
        name: table name, e.g. ``kinect_v2``.
        joints: joint names in wire order (J).
        parent: (J,) parent index per joint, -1 for the root.
        group: (J,) group name per joint (one of ``GROUPS``).
        bone_child, bone_parent: (B,) joint indices of each bone's ends.
        path: (J, B) float64, ``path[j, b] = 1`` when bone b lies on the chain root → j, so that
            joint positions are ``X = X[root] + path @ D`` for bone vectors ``D`` (B, 3).
        frame_joints: (origin, up, left, right) joint indices defining the body frame.
    """

    name: str
    joints: tuple[str, ...]
    parent: npt.NDArray[np.intp]
    group: tuple[str, ...]
    frame_joints: tuple[int, int, int, int]
    index: dict[str, int] = field(repr=False)
    bone_child: npt.NDArray[np.intp] = field(repr=False)
    bone_parent: npt.NDArray[np.intp] = field(repr=False)
    path: npt.NDArray[np.float64] = field(repr=False)
    root: int = 0

    @property
    def child_sel(self) -> slice | npt.NDArray[np.intp]:
        """``bone_child`` as a slice when the root is joint 0 (a view instead of a gather)."""
        if self.root == 0:
            return slice(1, None)
        return self.bone_child

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def n_bones(self) -> int:
        return len(self.bone_child)

    def bones_by_name(self) -> list[tuple[str, str]]:
        """(parent, child) joint names of every bone, in bone order."""
        return [
            (self.joints[p], self.joints[c])
            for p, c in zip(self.bone_parent.tolist(), self.bone_child.tolist(), strict=True)
        ]

    def describe(self) -> dict[str, object]:
        """JSON-ready description for ``edge/info``: joints in wire order and bones as pairs."""
        return {"joints": list(self.joints), "bones": self.bones_by_name()}


def build(name: str, rows: list[tuple[str, str, str]], frame: dict[str, str]) -> Topology:
    """Build a Topology from table rows ``(joint, parent or "", group)``; checks it is a tree."""
    joints = tuple(r[0] for r in rows)
    index = {j: i for i, j in enumerate(joints)}
    if len(index) != len(joints):
        raise EdgeError(f"topology {name}: duplicate joint name")
    parent = np.full(len(joints), -1, dtype=np.intp)
    for i, (joint, par, grp) in enumerate(rows):
        if grp not in GROUPS:
            raise EdgeError(f"topology {name}: joint {joint} has group {grp!r}, "
                            f"not one of {GROUPS}")
        if par:
            if par not in index:
                raise EdgeError(f"topology {name}: joint {joint} has unknown parent {par!r}")
            parent[i] = index[par]
    roots = np.flatnonzero(parent < 0)
    if len(roots) != 1:
        raise EdgeError(f"topology {name}: needs exactly one root, has {len(roots)}")
    root = int(roots[0])
    bone_child = np.array([i for i in range(len(joints)) if i != root], dtype=np.intp)
    bone_parent = parent[bone_child]
    bone_of = {int(c): b for b, c in enumerate(bone_child)}
    path = np.zeros((len(joints), len(bone_child)))
    for j in range(len(joints)):
        k, steps = j, 0
        while k != root:
            path[j, bone_of[k]] = 1.0
            k = int(parent[k])
            steps += 1
            if steps > len(joints):
                raise EdgeError(f"topology {name}: cycle through joint {joints[j]}")
    try:
        fj = tuple(index[frame[k]] for k in ("origin", "up", "left", "right"))
    except KeyError as exc:
        raise EdgeError(f"topology {name}: body frame names unknown joint {exc}") from None
    return Topology(
        name=name,
        joints=joints,
        parent=parent,
        group=tuple(r[2] for r in rows),
        frame_joints=(fj[0], fj[1], fj[2], fj[3]),
        index=index,
        bone_child=bone_child,
        bone_parent=bone_parent,
        path=path,
        root=root,
    )


@cache
def get(name: str = "kinect_v2") -> Topology:
    """Load a bundled topology by name (cached)."""
    if name not in names():
        raise EdgeError(f"unknown topology {name!r}; known: {', '.join(names())}")
    text = resources.files("edge.core.topologies").joinpath(f"{name}.toml").read_text()
    table = tomllib.loads(text)
    return build(table["name"], [tuple(r) for r in table["joints"]], table["frame"])


@cache
def names() -> list[str]:
    """Names of the bundled topologies: the tables with ``joints`` (the folder also holds
    landmark mappings such as ``mediapipe_pose``, which are not topologies)."""
    files = resources.files("edge.core.topologies").iterdir()
    return sorted(f.name.removesuffix(".toml") for f in files
                  if f.name.endswith(".toml") and "joints" in tomllib.loads(f.read_text()))


def table(name: str) -> dict[str, Any]:
    """A bundled table of the topologies folder (a topology or a mapping), parsed."""
    try:
        text = resources.files("edge.core.topologies").joinpath(f"{name}.toml").read_text()
    except FileNotFoundError:
        raise EdgeError(f"no bundled table {name!r} in edge/core/topologies") from None
    return tomllib.loads(text)


def get_checked(name: str) -> Topology:
    """``get`` for names that come off the wire: an unknown one is a FrameError."""
    if name not in _known():
        raise FrameError(f"line 1: unknown topology {name[:40]!r}", "header")
    return get(name)


@cache
def _known() -> frozenset[str]:
    return frozenset(names())
