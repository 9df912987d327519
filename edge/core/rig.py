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

from edge.core import frame, quat, rigone, topology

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
FLOAT_BODIES = 4  # up to this many bodies a frame, rigone's plain floats beat the array path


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


def _norm(v: Arr) -> Arr:
    out: Arr = np.sqrt(np.einsum("...i,...i->...", v, v))
    return out


def _unit(v: Arr) -> tuple[Arr, Arr]:
    n = _norm(v)
    return v / np.maximum(n, 1e-12)[..., None], n


def _smoothstep(x: Arr) -> Arr:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)  # 3x² − 2x³


def _frame_quat(d: Arr, s: Arr, a: Arr, c: Arr) -> Arr:
    """The rotation taking rest axes (a, c ⊥ a) onto live axes (d, s ⊥ d), all unit: the arc
    a → d, then the twist about d that turns the arc's image of c onto s,
    ``θ = atan2(((q₁c) × s)·d, (q₁c)·s)``."""
    q1 = quat.arc(a, d)
    c1 = quat.rotate(q1, c)
    theta = np.arctan2(np.einsum("...i,...i->...", quat.cross(c1, s), d),
                       np.einsum("...i,...i->...", c1, s))
    return quat.mul(quat.about(d, theta), q1)


def solve(tab: Table, xyz: Arr, prev: Arr | None = None, dt: Arr | None = None,
          max_twist_speed: float = 20.0, twist_smoothing: float = 0.03) -> Arr:
    """Global bone rotations ``(N, B, 4)`` for joint positions ``xyz (N, J, 3)`` (metres).

    ``prev (N, B, 4)``: the previous frame's global rotations (NaN rows: no previous frame), for
    the hold and the twist-speed limit; ``dt (N,)`` s since it. ``max_twist_speed`` rad/s;
    ``twist_smoothing`` τ (s) of the one-pole low-pass on the cues' twist (0: none).

    Bones with cues are solved all at once (their hold needs no parent); the bones without
    cues then take their parent's rotation swung onto their direction, level by level.
    """
    nb = xyz.shape[0]
    b = len(NAMES)
    has_prev = np.zeros(nb, dtype=bool) if prev is None else np.isfinite(prev[:, 0, 0])
    tail = np.where(tab.tail >= 0, tab.tail, tab.head)
    d, length = _unit(xyz[:, tail] - xyz[:, tab.head])  # (N, B, 3) live directions, (N, B)
    a = np.broadcast_to(tab.rest, d.shape)
    # the hold: last frame's rotation swung onto today's direction (first frame: the rest's)
    ident = np.zeros((nb, b, 4))
    ident[..., 0] = 1.0
    pv = ident if prev is None else np.where(has_prev[:, None, None], prev, ident)
    hold = quat.mul(quat.arc(quat.rotate(pv, a), d), pv)
    # -- bones with cues, all at once: the candidates from the cues ---------------------
    cb = tab.cued
    dc, ac = d[:, cb], a[:, cb]
    v = xyz[:, tab.cue_to[cb]] - xyz[:, tab.cue_from[cb]]  # (N, K, C, 3)
    has_axis = tab.cue_axis[cb] >= 0
    if has_axis.any():  # v − (v·h) h, h the unit vector from → axis joint
        h, _ = _unit(xyz[:, np.maximum(tab.cue_axis[cb], 0)] - xyz[:, tab.cue_from[cb]])
        v = np.where(has_axis[..., None], v - np.sum(v * h, -1, keepdims=True) * h, v)
    dd = np.broadcast_to(dc[:, :, None], v.shape)
    s = v - np.sum(v * dd, -1, keepdims=True) * dd  # s = v − (v·d) d
    s_unit, s_norm = _unit(s)
    sin = s_norm / np.maximum(_norm(v), 1e-9)
    conf = _smoothstep((sin - tab.cue_lo[cb]) / (tab.cue_hi[cb] - tab.cue_lo[cb]))
    conf = np.where(s_norm > 1e-4, conf * tab.cue_share[cb], 0.0)
    conf = np.where((length[:, cb] > 1e-6)[..., None], conf, 0.0)
    cue_raw = _frame_quat(dd, s_unit, np.broadcast_to(ac[:, :, None], v.shape),
                          np.broadcast_to(tab.cue_rest[cb], v.shape))
    # smoothing gain α = 1 − exp(−dt/τ), and the largest twist this frame
    gain = np.ones((nb, 1))
    if dt is not None and twist_smoothing > 0:
        gain = np.where(has_prev, 1.0 - np.exp(-np.clip(dt, 0.0, 1.0) / twist_smoothing),
                        1.0)[:, None]
    step = np.inf if dt is None else max_twist_speed * np.clip(dt, 0.0, 0.25)
    lim = np.where(has_prev, step, np.inf)[:, None]
    limit = tab.limit[cb][None, :, None]
    gated = np.flatnonzero(tab.limit[cb] < np.pi)  # cue bones whose cues can be refused
    all_prev = bool(has_prev.all())
    cue_parent = tab.parent[cb]
    rooted = (cue_parent < 0)[None, :, None]

    def cued(hp: Arr) -> Arr:
        """The cue bones' rotations, given their parents' (``hp``, for the gate and, on a
        body's first frame, the fallback)."""
        # the parent's rotation swung onto d: the gate's reference, and the first frame's hold;
        # with every body past its first frame only the gated bones need it
        sel = slice(None) if not all_prev else gated
        ref = quat.mul(quat.arc(quat.rotate(hp[:, sel], ac[:, sel]), dc[:, sel]), hp[:, sel])
        hc = hold[:, cb] if all_prev else np.where(has_prev[:, None, None], hold[:, cb], ref)
        cue_q = quat.align(cue_raw, hc[:, :, None])
        # the gate: a cue too far in twist from the parent's swing is ignored
        off = np.abs(quat.twist_angle(quat.mul(cue_q[:, sel], quat.conj(ref)[:, :, None]),
                                      dd[:, sel]))
        cf = conf.copy()
        cf[:, sel] = np.where(off <= limit[:, sel], conf[:, sel], 0.0)
        # priority blend: cue k takes its confidence of what earlier cues left (times α);
        # the hold keeps the rest
        total = np.zeros_like(hc)
        left = np.ones(dc.shape[:-1])
        for k in range(MAX_CUES):
            w = cf[:, :, k] * left
            total += (gain * w)[..., None] * cue_q[:, :, k]
            left = left - w
        total += (1.0 - gain * (1.0 - left))[..., None] * hc
        q = np.where(_norm(total)[..., None] > 0.3,
                     quat.normalize(total), hc)
        # the twist speed limit: turn from the hold by at most max_twist_speed·dt about d
        tw = quat.twist_angle(quat.mul(q, quat.conj(hc)), dc)
        q = np.where((np.abs(tw) > lim)[..., None],
                     quat.mul(quat.about(dc, np.clip(tw, -lim, lim)), hc), q)
        return quat.align(q, hc)

    def swing(g: Arr) -> None:
        """The bones without cues: the parent's rotation swung onto the bone, in place."""
        for lvl in tab.swing_levels:
            gp = g[:, tab.parent[lvl]]
            pa = quat.rotate(gp, a[:, lvl])
            short = (length[:, lvl] < 1e-6) | (tab.tail[lvl] < 0)[None, :]
            dl = np.where(short[..., None], pa, d[:, lvl])
            g[:, lvl] = quat.align(quat.mul(quat.arc(pa, dl), gp), hold[:, lvl])

    # parents: last frame's, swung (a body's first frame: the rest's, then twice refined
    # from this frame's own solution, so a cue bone's fallback sits on its solved parent)
    g = ident.copy()
    hp = np.where(rooted, ident[:, cb], hold[:, np.maximum(cue_parent, 0)])
    g[:, cb] = cued(hp)
    swing(g)
    for _ in range(0 if has_prev.all() else 2):
        solved = np.where(has_prev[:, None, None], hold[:, np.maximum(cue_parent, 0)],
                          g[:, np.maximum(cue_parent, 0)])
        g[:, cb] = cued(np.where(rooted, ident[:, cb], solved))
        swing(g)
    return g


def local(tab: Table, g: Arr) -> Arr:
    """Local rotations ``q_b = G_p* ⊗ G_b`` (Hips: its global rotation), ``(N, B, 4)``."""
    gp = np.where((tab.parent >= 0)[None, :, None], g[:, np.maximum(tab.parent, 0)],
                  np.array([1.0, 0.0, 0.0, 0.0]))
    return quat.mul(quat.conj(gp), g)


def measure(tab: Table, xyz: Arr, g: Arr) -> tuple[Arr, Arr]:
    """Per-frame bone lengths ``(N, B)`` (0 for Head) and head offsets ``(N, B, 3)`` in the
    parent's frame (Hips: its position in camera space; zero for chain bones)."""
    tail = np.where(tab.tail >= 0, tab.tail, tab.head)
    length = np.linalg.norm(xyz[:, tail] - xyz[:, tab.head], axis=-1)
    par = np.maximum(tab.parent, 0)
    rel = xyz[:, tab.head] - np.where((tab.parent >= 0)[None, :, None],
                                      xyz[:, tab.head[par]], 0.0)
    gp = np.where((tab.parent >= 0)[None, :, None], g[:, par], np.array([1.0, 0.0, 0.0, 0.0]))
    off = quat.rotate(quat.conj(gp), rel)  # offset = G_pᵀ (head − head_p)
    return length, np.where(tab.offset[None, :, None], off, 0.0)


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
    """One RIG/1 message: all bodies of one corrected frame (``extra``: header keys)."""

    seq: int
    t: float
    bodies: tuple[RigBody, ...] = ()
    extra: dict[str, str] = field(default_factory=dict)


# worst first: a bone is as good as its worst joint (estimated < inferred < fitted < tracked)
_RANK = np.array([0, 2, 4, 3, 1], dtype=np.int8)  # rank of N, I, T, F, E
_BY_RANK = np.array([frame.N, frame.E, frame.I, frame.F, frame.T], dtype=np.int8)


@dataclass
class Rig:
    """Rig frames from corrected frames, keeping each body's last rotations (hold, sign and
    speed continuity). ``update`` is the only entry point; bodies absent or lost are forgotten."""

    max_twist_speed: float = 20.0
    twist_smoothing: float = 0.03
    state: dict[str, tuple[float, Arr, Arr]] = field(default_factory=dict)

    def update(self, fr: frame.Frame) -> RigFrame | None:
        """The rig of one corrected frame, or None when its topology lacks a rig joint."""
        if not supports(fr.topology):
            return None
        tab = table(fr.topology)
        live = [b for b in fr.bodies if b.xyz is not None and b.state is not None]
        out: dict[str, RigBody] = {b.id: RigBody(b.id) for b in fr.bodies if b.lost}
        keep: dict[str, tuple[float, Arr, Arr]] = {}
        if live:
            xyz = np.stack([b.xyz for b in live if b.xyz is not None])
            nb = len(live)
            prev = np.full((nb, len(NAMES), 4), np.nan)
            prev_local = np.full_like(prev, np.nan)
            dt = np.zeros(nb)
            for i, b in enumerate(live):
                st = self.state.get(b.id)
                if st is not None and abs(fr.t - st[0]) < 1.0:  # a stalled clock too
                    dt[i], prev[i], prev_local[i] = max(fr.t - st[0], 0.0), st[1], st[2]
            if nb <= FLOAT_BODIES:  # plain floats: numpy's call overhead is most of the cost
                g = np.array([rigone.solve(tab, xyz[i].tolist(),
                                           prev[i].tolist() if np.isfinite(prev[i, 0, 0])
                                           else None, float(dt[i]), self.max_twist_speed,
                                           self.twist_smoothing) for i in range(nb)])
            else:
                g = solve(tab, xyz, prev, dt, self.max_twist_speed, self.twist_smoothing)
            q = local(tab, g)
            # sign continuity: nearest the last frame's, else w >= 0
            q = np.where(np.isfinite(prev_local[..., :1]), quat.align(q, prev_local),
                         np.where(q[..., :1] < 0, -q, q))
            length, offset = measure(tab, xyz, g)
            states = np.stack([b.state for b in live if b.state is not None])
            rank = _RANK[states]
            tails = np.where(tab.tail >= 0, tab.tail, tab.head)
            worst = np.minimum(rank[:, tab.head], rank[:, tails])
            for i, b in enumerate(live):
                out[b.id] = RigBody(b.id, q[i], length[i], offset[i], _BY_RANK[worst[i]])
                keep[b.id] = (fr.t, g[i], q[i])
        self.state = keep
        bodies = tuple(out[b.id] for b in fr.bodies)
        extra = {k: v for k, v in fr.extra.items() if k == "src"}
        return RigFrame(fr.seq, fr.t, bodies, extra)
