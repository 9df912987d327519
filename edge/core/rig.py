"""Bone rotations from joint positions: the humanoid rig of a corrected frame (docs/rig.md).

Frame: Kinect camera space, right-handed, metres — x to the sensor's left (the right hand of a
person facing the sensor), y up, z from the sensor into the room. Rest pose: a T-pose facing
the sensor (−z), arms along ±x (right hand +x), palms down, thumbs forward (−z), feet forward.
In the rest pose every bone's rotation is the identity, so a bone's *global* rotation ``G`` maps
its rest direction ``a`` onto the live direction head → tail: ``G a = (tail − head)/|tail − head|``.

Each bone's rotation on the wire is *local*, relative to its parent: ``q = G_parentᵀ G``
(Hips: relative to the camera frame). Forward kinematics (``fk``) rebuilds the joints from the
local rotations, the per-frame bone lengths and, for the bones whose head is not their parent's
tail (Hips, shoulders, upper legs), the head's offset in the parent's frame::

    G_b    = G_p ⊗ q_b
    head_b = tail_p                         (chain bones)
    head_b = head_p + G_p · offset_b        (offset bones; Hips: offset = position)
    tail_b = head_b + length_b · G_b a_b

Twist (the rotation about the bone's own axis, which positions alone do not fix) comes from
*cues* (``BONES``): the child bone's plane for upper arms and legs (an elbow bends forward, a
knee backward), the foot for a straight leg, the thumb for the forearm, the hip and shoulder
lines for the trunk. A cue's weight falls smoothly to 0 as it degenerates (a straight elbow);
the rest of the weight goes to the previous frame's rotation swung onto the new direction (the
rotation *holds*), or on a body's first frame to the parent's rotation swung (no twist). The
twist never turns faster than ``max_twist_speed`` (no flips), and a leg's cue more than 90°
from its hip is ignored (a hyper-extended knee would otherwise read as a half turn).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np
import numpy.typing as npt

from edge.core import frame, quat, rigsolve, topology

Arr = npt.NDArray[np.float64]

_AXES = {"+X": (1.0, 0.0, 0.0), "-X": (-1.0, 0.0, 0.0), "+Y": (0.0, 1.0, 0.0),
         "-Y": (0.0, -1.0, 0.0), "+Z": (0.0, 0.0, 1.0), "-Z": (0.0, 0.0, -1.0)}

# Cue kinds: where the weight ramps from 0 to 1 in sin(angle between the cue vector and the bone).
_RAMP = {"side": (0.2, 0.5), "bend": (0.14, 0.42), "thumb": (0.1, 0.3), "foot": (0.2, 0.5)}

# The bone table (Unity HumanBodyBones names), parents before children:
# (bone, parent, head joint, tail joint ("": none), rest direction, twist limit °, cues).
# A cue (from joint, to joint, kind, rest direction, share, axis joint): the component of the
# vector from → to perpendicular to the bone points along the rest direction in the rest pose.
# With an axis joint the vector is first made perpendicular to from → axis: the thumb taken
# across the hand (wrist → hand tip), so a flexed wrist does not read as a twisted forearm.
BONES: tuple[tuple[str, str, str, str, str, float,
                   tuple[tuple[str, str, str, str, float, str], ...]], ...] = (
    ("Hips", "", "SpineBase", "SpineMid", "+Y", 180,
     (("HipLeft", "HipRight", "side", "+X", 1.0, ""),)),
    ("Spine", "Hips", "SpineMid", "SpineShoulder", "+Y", 180,
     (("HipLeft", "HipRight", "side", "+X", 0.5, ""),
      ("ShoulderLeft", "ShoulderRight", "side", "+X", 1.0, ""))),
    ("Chest", "Spine", "SpineShoulder", "Neck", "+Y", 180,
     (("ShoulderLeft", "ShoulderRight", "side", "+X", 1.0, ""),)),
    ("Neck", "Chest", "Neck", "Head", "+Y", 180, ()),
    ("Head", "Neck", "Head", "", "+Y", 180, ()),
    ("LeftShoulder", "Chest", "SpineShoulder", "ShoulderLeft", "-X", 180, ()),
    ("LeftUpperArm", "LeftShoulder", "ShoulderLeft", "ElbowLeft", "-X", 180,
     (("ElbowLeft", "WristLeft", "bend", "-Z", 1.0, ""),)),
    ("LeftLowerArm", "LeftUpperArm", "ElbowLeft", "WristLeft", "-X", 180,
     (("WristLeft", "ThumbLeft", "thumb", "-Z", 1.0, "HandTipLeft"),)),
    ("LeftHand", "LeftLowerArm", "WristLeft", "HandLeft", "-X", 180, ()),
    ("LeftThumbProximal", "LeftHand", "WristLeft", "ThumbLeft", "-Z", 180, ()),
    ("LeftMiddleProximal", "LeftHand", "HandLeft", "HandTipLeft", "-X", 180, ()),
    ("RightShoulder", "Chest", "SpineShoulder", "ShoulderRight", "+X", 180, ()),
    ("RightUpperArm", "RightShoulder", "ShoulderRight", "ElbowRight", "+X", 180,
     (("ElbowRight", "WristRight", "bend", "-Z", 1.0, ""),)),
    ("RightLowerArm", "RightUpperArm", "ElbowRight", "WristRight", "+X", 180,
     (("WristRight", "ThumbRight", "thumb", "-Z", 1.0, "HandTipRight"),)),
    ("RightHand", "RightLowerArm", "WristRight", "HandRight", "+X", 180, ()),
    ("RightThumbProximal", "RightHand", "WristRight", "ThumbRight", "-Z", 180, ()),
    ("RightMiddleProximal", "RightHand", "HandRight", "HandTipRight", "+X", 180, ()),
    ("LeftUpperLeg", "Hips", "HipLeft", "KneeLeft", "-Y", 90,
     (("KneeLeft", "AnkleLeft", "bend", "+Z", 1.0, ""),
      ("AnkleLeft", "FootLeft", "foot", "-Z", 1.0, ""))),
    ("LeftLowerLeg", "LeftUpperLeg", "KneeLeft", "AnkleLeft", "-Y", 180, ()),
    ("LeftFoot", "LeftLowerLeg", "AnkleLeft", "FootLeft", "-Z", 180, ()),
    ("RightUpperLeg", "Hips", "HipRight", "KneeRight", "-Y", 90,
     (("KneeRight", "AnkleRight", "bend", "+Z", 1.0, ""),
      ("AnkleRight", "FootRight", "foot", "-Z", 1.0, ""))),
    ("RightLowerLeg", "RightUpperLeg", "KneeRight", "AnkleRight", "-Y", 180, ()),
    ("RightFoot", "RightLowerLeg", "AnkleRight", "FootRight", "-Z", 180, ()),
)
NAMES: tuple[str, ...] = tuple(b[0] for b in BONES)
MAX_CUES = 2


@dataclass(frozen=True, eq=False)
class Table:
    """``BONES`` as index arrays over a topology's joints (B bones, C = MAX_CUES cue slots)."""

    topo: topology.Topology
    parent: npt.NDArray[np.intp]  # (B,) parent bone, -1 for Hips
    head: npt.NDArray[np.intp]  # (B,) joint index
    tail: npt.NDArray[np.intp]  # (B,) joint index, -1 for none (Head)
    rest: Arr  # (B, 3) rest direction a
    limit: Arr  # (B,) largest cue twist from the parent's swing, rad
    offset: npt.NDArray[np.bool_]  # (B,) head is not the parent's tail: an offset is sent
    has_cues: npt.NDArray[np.bool_]  # (B,) twist from cues (else the parent's swing)
    cue_from: npt.NDArray[np.intp]  # (B, C) joint indices (0 where unused)
    cue_to: npt.NDArray[np.intp]
    cue_axis: npt.NDArray[np.intp]  # (B, C) joint: v is first made ⊥ from → axis; -1: none
    cue_rest: Arr  # (B, C, 3)
    cue_share: Arr  # (B, C), 0 where unused
    cue_lo: Arr
    cue_hi: Arr
    levels: tuple[npt.NDArray[np.intp], ...]  # bones by depth: parents in earlier levels
    cued: npt.NDArray[np.intp]  # bones with cues
    swing_levels: tuple[npt.NDArray[np.intp], ...]  # the others, parents in earlier levels
    joints: npt.NDArray[np.intp] = field(repr=False)  # the joints fk rebuilds


@cache
def table(topo_name: str = "kinect_v2") -> Table:
    """The bone table for a topology (KeyError naming the joint when it lacks one)."""
    topo = topology.get(topo_name)
    ix = topo.index
    bi = {b[0]: i for i, b in enumerate(BONES)}
    n = len(BONES)
    parent = np.array([bi[b[1]] if b[1] else -1 for b in BONES], dtype=np.intp)
    head = np.array([ix[b[2]] for b in BONES], dtype=np.intp)
    tail = np.array([ix[b[3]] if b[3] else -1 for b in BONES], dtype=np.intp)
    cf = np.zeros((n, MAX_CUES), dtype=np.intp)
    ca = np.full((n, MAX_CUES), -1, dtype=np.intp)
    ct = np.zeros((n, MAX_CUES), dtype=np.intp)
    cr = np.zeros((n, MAX_CUES, 3))
    cs = np.zeros((n, MAX_CUES))
    lo = np.zeros((n, MAX_CUES))
    hi = np.ones((n, MAX_CUES))
    for i, b in enumerate(BONES):
        cr[i] = np.roll(_AXES[b[4]], 1)  # unused slots: any axis ⊥ the rest direction
        for k, (j0, j1, kind, rest, share, ax) in enumerate(b[6]):
            cf[i, k], ct[i, k], cr[i, k], cs[i, k] = ix[j0], ix[j1], _AXES[rest], share
            ca[i, k] = ix[ax] if ax else -1
            lo[i, k], hi[i, k] = _RAMP[kind]
    depth = np.zeros(n, dtype=np.intp)
    for i in range(n):
        depth[i] = 0 if parent[i] < 0 else depth[parent[i]] + 1
    offset = np.array([p < 0 or tail[p] != head[i] for i, p in enumerate(parent)])
    cued = np.array([i for i, b in enumerate(BONES) if b[6]], dtype=np.intp)
    sdepth = np.zeros(n, dtype=np.intp)  # depth counted in bones without cues
    for i, bone in enumerate(BONES):
        if not bone[6]:
            sdepth[i] = 1 + (sdepth[parent[i]] if parent[i] >= 0 else 0)
    if parent[cued].min() >= 0 or BONES[0][6] == ():
        raise AssertionError("the root bone must have cues")
    used = sorted({int(j) for j in head} | {int(j) for j in tail if j >= 0})
    return Table(
        topo=topo, parent=parent, head=head, tail=tail,
        rest=np.array([_AXES[b[4]] for b in BONES]),
        limit=np.radians([b[5] for b in BONES]), offset=offset,
        has_cues=np.array([bool(b[6]) for b in BONES]),
        cue_from=cf, cue_to=ct, cue_axis=ca, cue_rest=cr, cue_share=cs, cue_lo=lo, cue_hi=hi,
        levels=tuple(np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)),
        cued=cued,
        swing_levels=tuple(np.flatnonzero(sdepth == d) for d in range(1, int(sdepth.max()) + 1)),
        joints=np.array(used, dtype=np.intp),
    )


@cache
def supports(topo_name: str) -> bool:
    """Whether the topology has every joint the bone table names."""
    try:
        table(topo_name)
    except KeyError:
        return False
    return True


def fk(tab: Table, rot: Arr, length: Arr, offset: Arr) -> Arr:
    """Forward kinematics: joint positions ``(N, J, 3)`` from local rotations ``(N, B, 4)``,
    lengths ``(N, B)`` and offsets ``(N, B, 3)``. Joints no bone reaches are NaN."""
    nb = rot.shape[0]
    out = np.full((nb, tab.topo.n_joints, 3), np.nan)
    g = np.zeros_like(rot)
    heads = np.zeros((nb, len(NAMES), 3))
    tails = np.zeros((nb, len(NAMES), 3))
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    for lvl in tab.levels:
        par = tab.parent[lvl]
        root = (par < 0)[None, :, None]
        pp = np.maximum(par, 0)
        gp = np.where(root, ident, g[:, pp])
        g[:, lvl] = quat.mul(gp, rot[:, lvl])  # G_b = G_p ⊗ q_b
        base = np.where(root, 0.0, heads[:, pp]) + quat.rotate(gp, offset[:, lvl])
        heads[:, lvl] = np.where(tab.offset[lvl][None, :, None], base, tails[:, pp])
        tails[:, lvl] = heads[:, lvl] + length[:, lvl, None] * quat.rotate(g[:, lvl],
                                                                         tab.rest[lvl])
    out[:, tab.head] = heads
    has_tail = tab.tail >= 0
    out[:, tab.tail[has_tail]] = tails[:, has_tail]
    return out


def world(tab: Table, rot: Arr) -> Arr:
    """Global rotations ``(N, B, 4)`` from local ones: ``G_b = G_p ⊗ q_b`` down the tree."""
    g = np.zeros_like(rot)
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    for lvl in tab.levels:
        par = tab.parent[lvl]
        gp = np.where((par < 0)[None, :, None], ident, g[:, np.maximum(par, 0)])
        g[:, lvl] = quat.mul(gp, rot[:, lvl])
    return g


# -- the stream: one rig frame per corrected frame, state per body -------------------------
@dataclass(frozen=True, eq=False)
class RigBody:
    """One person's rig: local ``rot (B, 4)`` (w, x, y, z), ``length (B,)`` m, ``offset (B, 3)``
    m (Hips: position), ``state (B,)`` the worst joint state of each bone; or ``lost``."""

    id: str
    rot: Arr | None = None
    length: Arr | None = None
    offset: Arr | None = None
    state: npt.NDArray[np.int8] | None = None

    @property
    def lost(self) -> bool:
        return self.rot is None


@dataclass(frozen=True, eq=False)
class RigFrame:
    """One RIG/1 message: all bodies of one corrected frame (``extra``: header keys).

    ``pose (L, B, 8)`` (rot, length, offset) and ``states (L, B)``, when set, are the tracked
    bodies' numbers stacked in body order, as ``Rig.update`` makes them: the serialiser's input.
    """

    seq: int
    t: float
    bodies: tuple[RigBody, ...] = ()
    extra: dict[str, str] = field(default_factory=dict)
    pose: Arr | None = field(default=None, repr=False)
    states: npt.NDArray[np.int8] | None = field(default=None, repr=False)


# worst first: a bone is as good as its worst joint (estimated < inferred < fitted < tracked)
_RANK = np.array([0, 2, 4, 3, 1], dtype=np.int8)  # rank of N, I, T, F, E
_BY_RANK = np.array([frame.N, frame.E, frame.I, frame.F, frame.T], dtype=np.int8)
_NO_SIGN = np.zeros((0, 0, 4))


@dataclass
class Rig:
    """Rig frames from corrected frames, keeping each body's last frames (hold, sign and speed
    continuity). ``update`` is the only entry point; bodies absent or lost are forgotten.

    The last frame's bodies are kept stacked (``state``: body id → row), so a frame with the
    same bodies as the last one costs no per-body work but making its RigBody views.
    """

    max_twist_speed: float = 20.0
    twist_smoothing: float = 0.03
    state: dict[str, int] = field(default_factory=dict)
    _ids: tuple[str, ...] = ()
    _t: Arr = field(default_factory=lambda: np.zeros(0))
    _frames: Arr = field(default_factory=lambda: np.zeros((0, 0, 2, 3)))
    _rot: Arr = field(default_factory=lambda: _NO_SIGN)

    def _previous(self, ids: tuple[str, ...], b: int) -> tuple[Arr, Arr, Arr]:
        """The last frame's time, frames and local rotations for ``ids`` (NaN time: none)."""
        if ids == self._ids:
            return self._t, self._frames, self._rot
        n = len(ids)
        t, frames, rot = np.full(n, np.nan), np.zeros((n, b, 2, 3)), np.zeros((n, b, 4))
        for i, bid in enumerate(ids):
            row = self.state.get(bid)
            if row is not None:
                t[i], frames[i], rot[i] = self._t[row], self._frames[row], self._rot[row]
        return t, frames, rot

    def update(self, fr: frame.Frame) -> RigFrame | None:
        """The rig of one corrected frame, or None when its topology lacks a rig joint."""
        if not supports(fr.topology):
            return None
        tab = table(fr.topology)
        live = [b for b in fr.bodies if b.xyz is not None and b.state is not None]
        extra = {k: v for k, v in fr.extra.items() if k == "src"}
        if not live:
            self.state, self._ids = {}, ()
            return RigFrame(fr.seq, fr.t, tuple(RigBody(b.id) for b in fr.bodies), extra)
        b = len(NAMES)
        ids = tuple(x.id for x in live)
        xyz = np.stack([x.xyz for x in live])  # type: ignore[misc]
        states = np.stack([x.state for x in live])  # type: ignore[misc]
        t_prev, prev, prev_rot = self._previous(ids, b)
        has_prev = np.abs(fr.t - t_prev) < 1.0  # NaN: a new body; a stalled clock too
        dt = np.maximum(fr.t - t_prev, 0.0)
        frames, length, out = rigsolve.solve(tab, xyz, prev, has_prev, dt,
                                             self.max_twist_speed, self.twist_smoothing)
        q = rigsolve.from_matrix(out[..., :9])
        # sign continuity: nearest the last frame's, else w >= 0
        ref = np.where(has_prev[:, None], np.vecdot(q, prev_rot), q[..., 0])
        q = np.where((ref < 0)[..., None], -q, q)
        pose = np.concatenate((q, length[..., None], out[..., 9:] * _offset_mask(tab)), axis=-1)
        rank = _RANK.take(states).take(rigsolve.plan(tab).ht, axis=1)
        worst = _BY_RANK.take(np.minimum(rank[:, :b], rank[:, b:]))
        self.state = {bid: i for i, bid in enumerate(ids)}
        self._ids, self._t, self._rot = ids, np.full(len(ids), fr.t), q
        self._frames = frames[:, :b, :2].copy()
        rows = iter(range(len(live)))
        bodies = tuple(RigBody(x.id) if x.xyz is None or x.state is None else
                       _body(x.id, pose, worst, next(rows)) for x in fr.bodies)
        return RigFrame(fr.seq, fr.t, bodies, extra, pose, worst)


def _body(bid: str, pose: Arr, worst: npt.NDArray[np.int8], i: int) -> RigBody:
    p = pose[i]
    return RigBody(bid, p[:, :4], p[:, 4], p[:, 5:], worst[i])


@cache
def _offset_mask(tab: Table) -> Arr:
    return tab.offset[:, None].astype(np.float64)
