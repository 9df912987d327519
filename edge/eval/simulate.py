"""A simulated Kinect v2: clean mocap in, raw SKEL/1 records out, the truth kept aside.

The model (docs/quality.md gives the numbers and where they come from), applied in this order:

1. **Scene.** The mocap (metres, y up) is turned about the person's own vertical axis by a slow
   sinusoid (``Scene.turn`` degrees, ``Scene.turn_period`` s) so that side-on spells happen, and
   seen by a camera ``Scene.distance`` m from the middle of the walked path, ``Scene.height`` m
   above the floor, at ``Scene.azimuth`` degrees around it, tilted down by ``Scene.tilt``.
   Positions are in Kinect camera space: x to the sensor's left, y up, z away from the sensor.
2. **Capture** at 30 Hz (the truth is linearly interpolated from the mocap's 120 Hz).
3. **Noise**: white, per joint group, growing with depth as ``σ (½ + ½ (z/2.5)²)``, 1.5× larger
   along the viewing ray than across it; and heavy-tailed: in a fraction ``flicker_p`` of frames
   a joint's depth is off by a further ``flicker`` (1 σ, along the ray), as real Kinect v2
   recordings show (a small core, 95th percentiles 10–20× the median).
4. **Bias**: a slowly drifting offset per joint (Ornstein–Uhlenbeck, time constant
   ``bias_tau``, smoothed over 0.3 s), which changes the apparent bone lengths by several per
   cent.
5. **Self-occlusion**: each limb is a capsule; a joint whose image falls inside a capsule that
   lies in front of it is *inferred* (state I: bias and noise ×1.5). Occluded longer than a spell
   of ``spell`` s (varied per joint), it becomes *not tracked* (N) with a garbage position
   bunched up near its nearest tracked ancestor, as the real sensor does.
6. **Glitches**: rare single-frame jumps of 0.3–1 m of a whole hand (hand, tip, thumb),
   still reported as tracked.
7. **Sending**: each frame is ready ``latency`` s after capture; a 20 Hz sender (timer jitter
   2 ms) sends the newest ready frame; the network adds ``net_base`` plus gamma-distributed jitter
   and rare spikes, in order (TCP). The sensor clock and the arrival clock are the same clock.

All randomness comes from one seeded ``np.random.default_rng``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from edge.core import frame, topology
from edge.core.frame import I, N, T
from edge.core.recording import Record

Array = npt.NDArray[np.float64]
States = npt.NDArray[np.int8]

_GROUP_INDEX = {g: i for i, g in enumerate(topology.GROUPS)}
# capsules (joint, joint, radius m) that can hide joints behind them
CAPSULES = (
    ("SpineBase", "SpineShoulder", 0.12), ("Neck", "Head", 0.09),
    ("ShoulderLeft", "ElbowLeft", 0.05), ("ElbowLeft", "WristLeft", 0.04),
    ("WristLeft", "HandTipLeft", 0.04), ("ShoulderRight", "ElbowRight", 0.05),
    ("ElbowRight", "WristRight", 0.04), ("WristRight", "HandTipRight", 0.04),
    ("HipLeft", "KneeLeft", 0.075), ("KneeLeft", "AnkleLeft", 0.055),
    ("AnkleLeft", "FootLeft", 0.04), ("HipRight", "KneeRight", 0.075),
    ("KneeRight", "AnkleRight", 0.055), ("AnkleRight", "FootRight", 0.04),
)
# the spine and head are always seen (the sensor tracks the trunk even behind an arm)
_ALWAYS = ("SpineBase", "SpineMid", "SpineShoulder", "Neck", "Head")
_HANDS = (("HandLeft", "HandTipLeft", "ThumbLeft"), ("HandRight", "HandTipRight", "ThumbRight"))


@dataclass(frozen=True)
class Scene:
    """Where the camera stands and how the person turns."""

    azimuth: float = 0.0  # degrees around the path's middle; 0 faces the person at the start
    distance: float = 3.0  # m from the middle of the path, at least 1.3 m beyond its edge
    height: float = 0.9  # m above the floor
    tilt: float = 5.0  # degrees down
    turn: float = 70.0  # degrees: amplitude of the added turning
    turn_period: float = 9.0  # s
    turn_phase: float = 0.0  # radians


@dataclass(frozen=True)
class Kinect:
    """The sensor and network model; every number is a 1 σ or a mean, in m, s or Hz."""

    capture_rate: float = 30.0
    send_rate: float = 20.0
    latency: float = 0.020  # capture → ready to send
    noise: tuple[float, ...] = (0.0005, 0.0006, 0.0012, 0.004, 0.0008, 0.002)  # per GROUPS
    axial: float = 1.5  # noise along the viewing ray, relative
    flicker_p: tuple[float, ...] = (0.01, 0.01, 0.04, 0.08, 0.02, 0.08)  # per GROUPS
    flicker: tuple[float, ...] = (0.01, 0.01, 0.025, 0.03, 0.02, 0.04)  # per GROUPS
    bias: tuple[float, ...] = (0.006, 0.006, 0.010, 0.010, 0.016, 0.012)  # per group
    bias_tau: float = 2.0
    inferred_bias: float = 1.5
    inferred_noise: float = 1.5
    spell: float = 0.6  # s occluded before a joint is not tracked (×0.5…1.5 per spell)
    garbage: float = 0.12  # spread of a not-tracked joint around its tracked ancestor
    jump_rate: float = 0.12  # glitches per second per hand
    jump: tuple[float, float] = (0.3, 1.0)
    net_base: float = 0.004
    net_jitter: float = 0.004  # mean of the gamma (shape 2) part
    spike_p: float = 0.02
    spike: tuple[float, float] = (0.03, 0.15)


@dataclass(frozen=True)
class Truth:
    """What the simulated person really did, on the sensor clock.

    Attributes:
        t: (T,) s, the mocap's frame times.
        xyz: (T, J, 3) true joint positions in camera space, m.
        tc: (C,) capture times, s.
        state: (C, J) what the sensor reported for each captured frame (N, I, T).
        glitch: (C, J) bool, joints displaced by a jump in that capture.
    """

    t: Array
    xyz: Array
    tc: Array
    state: States
    glitch: npt.NDArray[np.bool_]

    def at(self, tau: Array) -> Array:
        """(n, J, 3) true positions at times ``tau`` (n,), linearly interpolated."""
        tau = np.clip(tau, self.t[0], self.t[-1])
        k = np.clip(np.searchsorted(self.t, tau, side="right") - 1, 0, len(self.t) - 2)
        w = ((tau - self.t[k]) / (self.t[k + 1] - self.t[k]))[:, None, None]
        return (1.0 - w) * self.xyz[k] + w * self.xyz[k + 1]

    def state_at(self, tau: Array) -> States:
        """(n, J) sensor states of the newest capture at or before each of ``tau``."""
        k = np.clip(np.searchsorted(self.tc, tau, side="right") - 1, 0, len(self.tc) - 1)
        return self.state[k]


def _yaw(angle: Array) -> Array:
    """(T,) radians → (T,3,3) rotations about +y."""
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    return np.moveaxis(np.array([[c, z, s], [z, o, z], [-s, z, c]]), (0, 1), (-2, -1))


def to_camera(world: Array, dt: float, scene: Scene) -> Array:
    """Place the mocap (T,J,3) in front of the camera: (T,J,3) in Kinect camera space."""
    topo = topology.get("kinect_v2")
    t = np.arange(len(world)) * dt
    root = world[:, topo.root].copy()
    root[:, 1] = 0.0
    psi = np.radians(scene.turn) * np.sin(2 * math.pi * t / scene.turn_period + scene.turn_phase)
    turned = root[:, None, :] + np.einsum("tij,tkj->tki", _yaw(psi), world - root[:, None, :])
    floor = float(world[..., 1].min())
    centre = root.mean(axis=0)
    reach = float(np.max(np.linalg.norm(root - centre, axis=-1)))
    dist = max(scene.distance, reach + 1.3)
    hips = world[: max(1, int(1.0 / dt)), topo.frame_joints[3]] - world[
        : max(1, int(1.0 / dt)), topo.frame_joints[2]]
    facing = np.cross(np.array([0.0, 1.0, 0.0]), hips.mean(axis=0))  # forward = up × right
    az = math.atan2(facing[0], facing[2]) + math.radians(scene.azimuth)
    away = np.array([math.sin(az), 0.0, math.cos(az)])  # from the centre towards the camera
    cam = centre + dist * away
    cam[1] = floor + scene.height
    fwd = -away  # horizontal, towards the centre
    tilt = math.radians(scene.tilt)
    fwd = math.cos(tilt) * fwd + np.array([0.0, -math.sin(tilt), 0.0])
    left = np.cross(np.array([0.0, 1.0, 0.0]), fwd)
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    rel = turned - cam
    out: Array = np.stack([rel @ left, rel @ up, rel @ fwd], axis=-1)  # x left, y up, z forward
    return out


def capsule_occlusion(xyz: Array) -> npt.NDArray[np.bool_]:
    """(C,J) True where a joint's image lies inside a capsule that is in front of it."""
    topo = topology.get("kinect_v2")
    ix = topo.index
    a = np.array([ix[c[0]] for c in CAPSULES])
    b = np.array([ix[c[1]] for c in CAPSULES])
    r = np.array([c[2] for c in CAPSULES])
    z = np.maximum(xyz[..., 2], 0.3)
    uv = xyz[..., :2] / z[..., None]  # (C,J,2) image coordinates
    pa, pb = uv[:, a], uv[:, b]  # (C,K,2)
    ab = pb - pa
    rel = uv[:, :, None, :] - pa[:, None]  # (C,J,K,2)
    s = np.clip(np.einsum("cjkd,ckd->cjk", rel, ab) / np.maximum(
        np.einsum("ckd,ckd->ck", ab, ab), 1e-12)[:, None], 0.0, 1.0)
    closest = pa[:, None] + s[..., None] * ab[:, None]
    d = np.linalg.norm(uv[:, :, None, :] - closest, axis=-1)
    zc = (1.0 - s) * z[:, a][:, None] + s * z[:, b][:, None]
    inside = d < r / zc
    behind = z[:, :, None] > zc + 0.05
    own = (np.arange(topo.n_joints)[:, None] == a) | (np.arange(topo.n_joints)[:, None] == b)
    hand_of = {ix[h] for hand in _HANDS for h in hand}
    # a hand's own capsule runs from the wrist to the tip: it does not hide the hand joints
    for k, (_, cb, _r) in enumerate(CAPSULES):
        if cb.startswith("HandTip"):
            side = "Left" if cb.endswith("Left") else "Right"
            for h in hand_of:
                if topo.joints[h].endswith(side):
                    own[h, k] = True
    always = np.array([j in _ALWAYS for j in topo.joints])
    hidden: npt.NDArray[np.bool_] = np.any(inside & behind & ~own[None], axis=-1) & ~always
    return hidden


def drift(rng: np.random.Generator, n: int, shape: tuple[int, ...], dt: float, tau: float,
           smooth: float = 0.3) -> Array:
    """(n, *shape) slowly drifting offsets every ``dt`` s, about unit variance: an
    Ornstein–Uhlenbeck process (time constant ``tau``) seen through a first-order low-pass
    (``smooth`` s), so that it drifts without frame-to-frame roughness."""
    a = math.exp(-dt / tau)
    g = 1.0 - math.exp(-dt / smooth)
    ou = rng.standard_normal(shape)
    out = np.empty((n, *shape))
    out[0] = ou
    kick = rng.standard_normal((n, *shape)) * math.sqrt(1.0 - a * a)
    for k in range(1, n):
        ou = a * ou + kick[k]  # b ← a b + √(1−a²) n
        out[k] = out[k - 1] + g * (ou - out[k - 1])
    return out / math.sqrt(tau / (tau + smooth))  # the low-pass took this much variance


def spells(occluded: npt.NDArray[np.bool_], limit: npt.NDArray[np.intp]) -> npt.NDArray[np.bool_]:
    """(C,J) True from the ``limit``-th frame of each occluded run onwards (run length > limit)."""
    C, _ = occluded.shape
    out = np.zeros_like(occluded)
    run = np.zeros(occluded.shape[1], dtype=np.intp)
    for k in range(C):
        run = np.where(occluded[k], run + 1, 0)
        out[k] = run > limit[k]
    return out


def simulate(world: Array, dt: float, seed: int, scene: Scene | None = None,
             kinect: Kinect | None = None, sensor: str = "kinect", body: str = "1"
             ) -> tuple[list[Record], Truth]:
    """Simulate the sensor watching mocap ``world`` (T,25,3) m, y up, sampled every ``dt`` s.

    Returns the raw records (topic ``skeleton/raw/<sensor>``, arrival times) and the truth.
    """
    scene = scene or Scene()
    kin = kinect or Kinect()
    rng = np.random.default_rng(seed)
    topo = topology.get("kinect_v2")
    J = topo.n_joints
    cam = to_camera(world, dt, scene)
    t: Array = np.arange(len(cam), dtype=np.float64) * dt
    truth_xyz = cam
    tc = np.arange(0.0, t[-1], 1.0 / kin.capture_rate)
    C = len(tc)
    partial = Truth(t, truth_xyz, tc, np.zeros((C, J), np.int8), np.zeros((C, J), bool))
    xyz = partial.at(tc)  # (C,J,3) true positions at capture

    group = np.array([_GROUP_INDEX[g] for g in topo.group])
    sigma = np.array(kin.noise)[group]
    bias_sigma = np.array(kin.bias)[group]
    depth = np.maximum(xyz[..., 2], 0.5)
    scale = sigma[None, :] * (0.5 + 0.5 * (depth / 2.5) ** 2)  # σ(z), (C,J)
    ray = xyz / np.linalg.norm(xyz, axis=-1, keepdims=True)
    white = rng.standard_normal((C, J, 3))
    white += (kin.axial - 1.0) * np.einsum("cjd,cjd->cj", white, ray)[..., None] * ray
    noise = white * scale[..., None]
    flick = rng.random((C, J)) < np.array(kin.flicker_p)[group][None]
    amp = rng.standard_normal((C, J)) * np.array(kin.flicker)[group][None] * scale / sigma[None]
    noise += (flick * amp)[..., None] * ray  # depth flicker along the viewing ray
    bias = drift(rng, C, (J, 3), 1.0 / kin.capture_rate, kin.bias_tau) * bias_sigma[None, :, None]

    occluded = capsule_occlusion(xyz)
    limit = np.round(kin.spell * kin.capture_rate * rng.uniform(0.5, 1.5, (C, J))).astype(np.intp)
    lost = spells(occluded, limit)
    state = np.where(occluded, I, T).astype(np.int8)
    state[lost] = N

    raw = xyz + bias + noise
    inferred = state == I
    raw[inferred] = (xyz + kin.inferred_bias * bias + kin.inferred_noise * noise)[inferred]
    # not tracked: bunched up near the nearest tracked ancestor, offset fixed for the spell
    offset = rng.normal(0.0, kin.garbage, (C, J, 3))
    start = np.zeros((C, J), dtype=bool)
    start[0] = lost[0]
    start[1:] = lost[1:] & ~lost[:-1]
    held = offset.copy()
    for k in range(1, C):
        held[k] = np.where(start[k][:, None], offset[k], held[k - 1])
    anchor = np.repeat(np.arange(J)[None], C, axis=0)
    for _ in range(J):  # walk up until the anchor is tracked (or the root)
        par = np.maximum(topo.parent[anchor], 0)
        climb = (np.take_along_axis(state, anchor, axis=1) != T) & (anchor != topo.root)
        anchor = np.where(climb, par, anchor)
    base = np.take_along_axis(raw, anchor[..., None], axis=1)
    junk = base + held + rng.normal(0.0, 0.02, (C, J, 3))
    raw[lost] = junk[lost]

    glitch = np.zeros((C, J), dtype=bool)
    for hand in _HANDS:
        idx = [topo.index[h] for h in hand]
        hit = rng.random(C) < kin.jump_rate / kin.capture_rate
        hit &= state[:, idx[0]] == T
        d = rng.standard_normal((C, 3))
        d *= (rng.uniform(*kin.jump, C) / np.linalg.norm(d, axis=-1))[:, None]
        for j in idx:
            raw[hit, j] += d[hit]
            glitch[hit, j] = True

    # sending: a 20 Hz timer sends the newest ready frame; the network keeps the order
    ready = tc + kin.latency + np.abs(rng.normal(0.0, 0.002, C))
    ticks = np.arange(rng.uniform(0.0, 1.0 / kin.send_rate) + tc[0], ready[-1] + 0.1,
                      1.0 / kin.send_rate)
    ticks += rng.normal(0.0, 0.002, len(ticks))
    records: list[Record] = []
    last_sent, last_arrival = -1, -math.inf
    topic = f"skeleton/raw/{sensor}"
    for s in ticks:
        k = int(np.searchsorted(ready, s, side="right")) - 1
        if k <= last_sent:
            continue
        last_sent = k
        delay = kin.net_base + rng.gamma(2.0, kin.net_jitter / 2.0)
        if rng.random() < kin.spike_p:
            delay += rng.uniform(*kin.spike)
        arrival = max(last_arrival + 1e-4, s + delay)
        last_arrival = arrival
        fr = frame.Frame(k, float(tc[k]), (frame.Body(body, raw[k], state[k]),))
        records.append(Record(arrival, topic, frame.serialize(fr).decode("ascii")))
    truth = Truth(t, truth_xyz, tc, state, glitch)
    return records, truth
