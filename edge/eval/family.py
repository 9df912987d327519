"""The simulator family: one mocap take seen by many different simulated sensors.

``edge/eval/simulate.py`` is one simulated Kinect whose error model was tuned beside the
estimator. This family varies, widely and independently of what the estimator assumes, every
way a depth sensor and its link go wrong (``edge/eval/effects.py`` has one function per effect):

* **noise** across the viewing ray (σ 2–15 mm) and 1.5–2× along it; white and temporally
  correlated (AR(1), τ 0.1–0.5 s); optionally growing with depth and larger on hands and feet;
* **bias**: a slowly drifting offset per joint (a few mm to 2 cm, τ 3–10 s);
* **scale drift** of the whole body about its middle (a few per cent);
* **outliers**: single-frame jumps, a joint (with its children) snapping onto another body part
  for a few frames, left/right arms or legs exchanged for a few frames — all reported tracked;
* **occlusion**: self-occlusion from the viewpoint (capsules, ``single.capsule_occlusion``) and
  joints outside the depth camera's frustum become *inferred* (state I) at Kinect-like biased
  positions (depth pulled towards the camera, the limb shortened towards its parent, pinned to
  the image border when out of view), then *not tracked* (N, garbage near a tracked ancestor);
* **sending**: 15, 20 or 30 Hz thinned from the 30 Hz capture, frames lost at random, arrival
  10–25 ms after capture plus gamma jitter and rare spikes, in order; the sensor's clock may be
  offset (hours) and run fast or slow;
* **viewpoint**: frontal, 45°, side-on, from behind, camera high or low, 2–4 m away.

Public API (stable; the estimator and fusion work call these):

* ``family(quick=False, data=None) -> list[Setting]`` — the settings, deterministic. Quick: 7
  settings on the bundled 8 s excerpt (``edge/data/cmu_01_01_8s.bvh.gz``); full: 24 on the
  shared CMU takes (``../shared/data/mocap/cmu_bvh``) when present, else on the excerpt.
* ``make(setting) -> Scene`` — simulate one setting (seeded by ``setting.seed``).
* ``simulate(world, dt, view, model, seed, …) -> Scene`` — any mocap ``(T, 25, 3)`` m, y up.
* ``observe(xyz, model, rng) -> Observation`` — the sensor effects on one body's true capture
  positions in camera space (used by ``edge.eval.multi`` too).
* ``Scene``: ``records`` (``skeleton/raw/<sensor>`` JSONL records at arrival times, SKEL/1),
  ``truth`` (``single.Truth``: the mocap's fine grid and ``truth.at(τ)`` for any display time τ
  on the receiver clock, the capture instants ``tc`` and the states the sensor reported),
  ``capture`` (the exact truth at each capture), ``raw`` and ``flags`` (which effect hit which
  joint in which capture), ``sent``/``arrival``/``sensor_t`` (the link).

Scoring a method's output records against ``scene.truth`` is ``edge.eval.metrics.with_truth``;
over the whole family it is ``edge.eval.suite``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import numpy as np
import numpy.typing as npt

from edge.core import frame, topology
from edge.core.frame import I, N, T
from edge.core.recording import Record
from edge.eval import bvh, effects
from edge.eval import simulate as single

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]
States = npt.NDArray[np.int8]

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "cmu_01_01_8s.bvh.gz"
TOPO = topology.get("kinect_v2")
_IX = TOPO.index
_EXTREMITIES = ("HandLeft", "HandTipLeft", "ThumbLeft", "HandRight", "HandTipRight",
                "ThumbRight", "FootLeft", "FootRight")
_JUMPERS = tuple(j for j in TOPO.joints if TOPO.group[_IX[j]] != "torso")
_MOVERS = ("ElbowLeft", "WristLeft", "HandLeft", "ElbowRight", "WristRight", "HandRight",
           "KneeLeft", "AnkleLeft", "FootLeft", "KneeRight", "AnkleRight", "FootRight")
_TARGETS = ("SpineMid", "SpineBase", "Head", "HandLeft", "HandRight", "KneeLeft", "KneeRight")
_LIMBS = {
    "arms": (("ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft", "HandTipLeft", "ThumbLeft"),
             ("ShoulderRight", "ElbowRight", "WristRight", "HandRight", "HandTipRight",
              "ThumbRight")),
    "legs": (("HipLeft", "KneeLeft", "AnkleLeft", "FootLeft"),
             ("HipRight", "KneeRight", "AnkleRight", "FootRight")),
}


def _descendants(j: int) -> list[int]:
    """j and every joint below it."""
    out, todo = [], [j]
    while todo:
        k = todo.pop()
        out.append(k)
        todo.extend(int(c) for c in np.flatnonzero(TOPO.parent == k))
    return out


@dataclass(frozen=True)
class Model:
    """One simulated sensor and its link. Lengths in m, times in s, rates in Hz."""

    across: float = 0.005  # white noise σ per axis across the viewing ray
    ratio: float = 1.7  # along the ray ÷ across it (white and correlated noise)
    corr: float = 0.0  # temporally correlated noise σ across the ray
    corr_tau: float = 0.2  # its correlation time
    depth_power: float = 0.0  # noise × (depth ÷ the body's median depth)^p
    extremity: float = 1.0  # hands, tips, thumbs and feet: noise × this
    bias: float = 0.008  # per-joint drifting offset, σ per axis
    bias_tau: float = 5.0
    scale: float = 0.0  # whole-body scale drift about SpineMid, σ (0.02 = 2 %)
    scale_tau: float = 6.0
    jump_rate: float = 0.0  # single-frame jumps per second, one joint each
    jump: tuple[float, float] = (0.15, 0.6)
    snap_rate: float = 0.0  # per second: a joint and its children snapped onto another part
    snap_frames: tuple[int, int] = (3, 10)
    swap_rate: float = 0.0  # per second: left and right arms (or legs) exchanged
    swap_frames: tuple[int, int] = (3, 12)
    occlusion: bool = True  # self-occlusion from the viewpoint
    fov: bool = True  # joints outside the frustum are inferred, then not tracked
    spell: float = 0.5  # hidden this long (×0.5…1.5 per spell): inferred → not tracked
    inferred_pull: float = 0.08  # inferred depth pulled towards the camera, up to (per spell)
    inferred_shrink: float = 0.3  # inferred joint moved towards its parent, up to this fraction
    garbage: float = 0.12  # spread of a not-tracked joint around its tracked ancestor
    mirror_behind: bool = False  # facing away (> 110°): left and right exchanged, whole body
    capture_rate: float = 30.0
    send_rate: float = 20.0
    drop_p: float = 0.0  # captures lost at random
    latency: float = 0.015  # capture → arrival, fixed part
    jitter: float = 0.004  # mean of the gamma (shape 2) part
    spike_p: float = 0.01
    spike: tuple[float, float] = (0.03, 0.12)
    clock_offset: float = 0.0  # sensor clock − receiver clock at the receiver's 0
    clock_drift: float = 0.0  # sensor clock rate − 1 (1e-4 = 100 ppm fast)


@dataclass(frozen=True)
class View:
    """Where the camera stands: ``azimuth`` degrees around the person (0 = facing them, on
    average over the piece), ``distance`` m from the middle of their path, ``height`` m above
    the floor (the camera tilts to aim at 1 m); the person turns by ±``turn`` degrees over
    ``turn_period`` s and keeps ``travel`` of the take's own horizontal travel (0: in place)."""

    azimuth: float = 0.0
    distance: float = 3.0
    height: float = 0.9
    turn: float = 20.0
    turn_period: float = 9.0
    travel: float = 0.3

    def scene(self, seed: int) -> single.Scene:
        tilt = math.degrees(math.atan2(self.height - 1.0, self.distance))
        return single.Scene(self.azimuth, self.distance, self.height, tilt, self.turn,
                              self.turn_period, (0.7 * seed) % (2 * math.pi))


@dataclass(frozen=True)
class Take:
    """A piece of a BVH file: ``start`` s, ``duration`` s (None: to the end)."""

    path: Path
    start: float = 0.0
    duration: float | None = None

    @property
    def name(self) -> str:
        stem = self.path.name.split(".")[0]
        return f"{stem}@{self.start:g}s"


@dataclass(frozen=True)
class Setting:
    """One member of the family: a take, a viewpoint, a sensor model and a seed."""

    name: str
    take: Take
    view: View = field(default_factory=View)
    model: Model = field(default_factory=Model)
    seed: int = 1


@dataclass(frozen=True)
class Observation:
    """One body as the sensor saw it, every capture: ``raw`` (C, J, 3) m, ``state`` (C, J) and
    ``flags`` name → (C, J) bool: ``occluded``, ``out_of_view``, ``inferred``, ``not_tracked``,
    ``jump``, ``snap``, ``swap``."""

    raw: Array
    state: States
    flags: dict[str, Mask]


@dataclass(frozen=True)
class Scene:
    """A simulated recording and its truth (see the module docstring)."""

    setting: Setting | None
    records: list[Record]
    truth: single.Truth
    capture: Array
    raw: Array
    flags: dict[str, Mask]
    sent: npt.NDArray[np.intp]
    arrival: Array
    sensor_t: Array


def observe(xyz: Array, model: Model, rng: np.random.Generator,
            hidden_by_others: Mask | None = None) -> Observation:
    """The sensor effects on one body's true positions ``xyz`` (C, 25, 3) at the captures, in
    camera space, in this order: scale drift, bias, noise, occlusion (inferred, then not
    tracked; ``hidden_by_others`` (C, 25) adds joints hidden behind other people), outliers
    (jumps, snaps, swaps) and, with ``model.mirror_behind``, the whole body mirrored while it
    faces away from the sensor."""
    C, J = xyz.shape[:2]
    dt = 1.0 / model.capture_rate
    unit = effects.rays(xyz)
    s = model.scale * effects.drift(rng, C, (), dt, model.scale_tau)
    x = effects.scale_about(xyz, xyz[:, _IX["SpineMid"]], s)
    bias = model.bias * effects.drift(rng, C, (J, 3), dt, model.bias_tau)
    gain = np.ones((C, J))
    gain[:, [_IX[j] for j in _EXTREMITIES]] = model.extremity
    if model.depth_power:
        depth = xyz[..., 2]
        gain *= (depth / np.median(depth[:, _IX["SpineMid"]])) ** model.depth_power
    noise = effects.ray_noise(unit, model.across, model.ratio,
                              effects.ar1(rng, (C, J, 3), dt, 0.0))
    if model.corr > 0:
        noise += effects.ray_noise(unit, model.corr, model.ratio,
                                   effects.ar1(rng, (C, J, 3), dt, model.corr_tau))
    noise *= gain[..., None]
    raw = x + bias + noise
    state = np.full((C, J), T, dtype=np.int8)

    occluded = single.capsule_occlusion(xyz) if model.occlusion else np.zeros((C, J), bool)
    out = ~effects.in_view(xyz) if model.fov else np.zeros((C, J), bool)
    if hidden_by_others is not None:
        occluded = occluded | hidden_by_others
    hidden = occluded | out
    limit = effects.per_spell(hidden, model.spell * model.capture_rate
                              * rng.uniform(0.5, 1.5, (C, J)))
    lost = hidden & (effects.runs(hidden) > limit)
    inferred = hidden & ~lost
    state[inferred] = I
    state[lost] = N
    # inferred: the depth of what is in front, a limb drawn in towards its parent
    pull = effects.per_spell(hidden, rng.uniform(0.0, model.inferred_pull, (C, J)))
    shrink = effects.per_spell(hidden, rng.uniform(0.0, model.inferred_shrink, (C, J)))
    parent = np.where(TOPO.parent < 0, TOPO.root, TOPO.parent)
    guess = (raw + 0.5 * bias + 0.5 * noise - pull[..., None] * unit
             + shrink[..., None] * (raw[:, parent] - raw))
    guess = np.where(out[..., None], effects.clamp_to_view(guess), guess)
    raw[inferred] = guess[inferred]
    # not tracked: bunched up near the nearest tracked ancestor, offset fixed for the spell
    held = effects.per_spell(lost, rng.normal(0.0, model.garbage, (C, J, 3)))
    anchor = np.repeat(np.arange(J)[None], C, axis=0)
    for _ in range(J):
        climb = (np.take_along_axis(state, anchor, axis=1) != T) & (anchor != TOPO.root)
        anchor = np.where(climb, parent[anchor], anchor)
    base = np.take_along_axis(raw, anchor[..., None], axis=1)
    junk = base + held + rng.normal(0.0, 0.02, (C, J, 3))
    raw[lost] = junk[lost]

    flags = {"occluded": occluded, "out_of_view": out, "inferred": inferred, "not_tracked": lost}
    flags.update(_outliers(raw, state, model, rng, dt))
    mirror = facing_away(xyz) if model.mirror_behind else np.zeros(C, bool)
    raw[mirror] = raw[mirror][:, MIRROR]
    state[mirror] = state[mirror][:, MIRROR]
    flags["mirror"] = np.repeat(mirror[:, None], J, axis=1)
    return Observation(raw, state, flags)


# each joint's left/right twin (itself on the midline)
MIRROR = np.array([_IX[j.replace("Left", "\0").replace("Right", "Left").replace("\0", "Right")]
                   for j in TOPO.joints])


def facing_away(xyz: Array, limit: float = 110.0) -> Mask:
    """(C,) True where the body (C, 25, 3, camera space) faces more than ``limit`` degrees
    away from the camera: its forward (spine up × the hips' left-to-right) against the
    direction from the body to the camera."""
    up = xyz[:, _IX["SpineShoulder"]] - xyz[:, _IX["SpineBase"]]
    hips = xyz[:, _IX["HipRight"]] - xyz[:, _IX["HipLeft"]]
    fwd = effects.rays(np.cross(up, hips))
    to_cam = -effects.rays(xyz[:, _IX["SpineMid"]])
    away: Mask = np.einsum("cd,cd->c", fwd, to_cam) < math.cos(math.radians(limit))
    return away


def _outliers(raw: Array, state: States, model: Model, rng: np.random.Generator, dt: float
              ) -> dict[str, Mask]:
    """Jumps, snaps and swaps, in place on ``raw`` and ``state``; their (C, J) masks."""
    C, J = state.shape
    jump = np.zeros((C, J), bool)
    for k, _ in effects.events(rng, C, model.jump_rate, dt, (1, 1)):
        j = _IX[_JUMPERS[rng.integers(len(_JUMPERS))]]
        raw[k, j] += effects.random_directions(rng, 1)[0] * rng.uniform(*model.jump)
        jump[k, j] = True
    snap = np.zeros((C, J), bool)
    for a, b in effects.events(rng, C, model.snap_rate, dt, model.snap_frames):
        mover = _IX[_MOVERS[rng.integers(len(_MOVERS))]]
        target = _IX[_TARGETS[rng.integers(len(_TARGETS))]]
        if target == mover:
            continue
        kids = _descendants(mover)
        offset = rng.normal(0.0, 0.04, 3)
        shift = raw[a:b, target] + offset - raw[a:b, mover]  # (n, 3)
        raw[a:b, kids] += shift[:, None]
        state[a:b, kids] = np.where(state[a:b, kids] == N, N, T)
        snap[a:b, kids] = True
    swap = np.zeros((C, J), bool)
    for a, b in effects.events(rng, C, model.swap_rate, dt, model.swap_frames):
        left, right = _LIMBS[("arms", "legs")[rng.integers(2)]]
        li, ri = [_IX[j] for j in left], [_IX[j] for j in right]
        raw[a:b, li + ri] = raw[a:b, ri + li].copy()
        state[a:b, li + ri] = state[a:b, ri + li].copy()
        swap[a:b, li + ri] = True
    return {"jump": jump, "snap": snap, "swap": swap}


@cache
def load_world(path: Path) -> tuple[Array, float]:
    """The Kinect v2 joints of a BVH file (T, 25, 3) m, y up, and its frame time (cached)."""
    motion = bvh.load(path)
    return bvh.kinect_joints(motion), motion.dt


def cut(take: Take) -> tuple[Array, float]:
    """The take's piece of its file: (T, 25, 3) m and the frame time."""
    world, dt = load_world(take.path)
    a = min(len(world) - 2, round(take.start / dt))
    b = len(world) if take.duration is None else min(len(world), a + round(take.duration / dt))
    return world[a:b], dt


def in_place(world: Array, keep: float) -> Array:
    """Remove ``1 − keep`` of the root's horizontal travel from every joint."""
    root = world[:, TOPO.root].copy()
    root[:, 1] = 0.0
    moved: Array = world - (1.0 - keep) * (root - root.mean(axis=0))[:, None]
    return moved


def _facing(world: Array) -> Array:
    """(T,) radians: the body's horizontal facing per frame, as ``simulate.to_camera`` reads it
    (forward = up × the hips' right-to-left vector)."""
    hips = world[:, TOPO.frame_joints[3]] - world[:, TOPO.frame_joints[2]]
    fwd = np.cross(np.array([0.0, 1.0, 0.0]), hips)
    out: Array = np.arctan2(fwd[:, 0], fwd[:, 2])
    return out


def facing_correction(world: Array, dt: float) -> float:
    """Degrees to add to a view's azimuth so that it is measured from the way the person faces
    on average over the piece, not in its first second (where ``to_camera`` looks)."""
    psi = _facing(world)
    first = _facing(world[: max(1, int(1.0 / dt))])
    mean = math.atan2(np.sin(psi).mean(), np.cos(psi).mean())
    start = math.atan2(np.sin(first).mean(), np.cos(first).mean())
    return math.degrees(mean - start)


def send(obs: list[tuple[str, Observation, Mask | None]], tc: Array, model: Model,
         rng: np.random.Generator, topic: str
         ) -> tuple[list[Record], npt.NDArray[np.intp], Array, Array]:
    """Thin the captures (receiver clock ``tc``), time their arrival and write the records: one
    SKEL/1 frame per sent capture with every body (id, observation, (C,) present or None:
    always). Returns (records, sent capture indices, their arrival times, sensor clock of every
    capture)."""
    sent = effects.thin(rng, len(tc), model.capture_rate, model.send_rate, model.drop_p)
    arrival = effects.arrivals(rng, tc[sent], model.latency, model.jitter, model.spike_p,
                               model.spike)
    sensor_t = model.clock_offset + tc * (1.0 + model.clock_drift)
    records = []
    for k, at in zip(sent, arrival, strict=True):
        bodies = tuple(frame.Body(body, o.raw[k], o.state[k]) for body, o, present in obs
                       if present is None or present[k])
        fr = frame.Frame(int(k), float(sensor_t[k]), bodies)
        records.append(Record(float(at), topic, frame.serialize(fr).decode("ascii")))
    return records, sent, arrival, sensor_t


def simulate(world: Array, dt: float, view: View, model: Model, seed: int,
             sensor: str = "kinect", body: str = "1", setting: Setting | None = None) -> Scene:
    """Simulate ``model`` watching mocap ``world`` (T, 25, 3) m, y up, every ``dt`` s, from
    ``view``; one body ``body`` on ``skeleton/raw/<sensor>``. The receiver clock is the truth's:
    the capture at receiver time τ shows the truth at τ."""
    rng = np.random.default_rng(seed)
    world = in_place(world, view.travel)
    turned = dataclasses.replace(view, azimuth=view.azimuth + facing_correction(world, dt))
    cam = single.to_camera(world, dt, turned.scene(seed))
    t: Array = np.arange(len(cam), dtype=np.float64) * dt
    tc = np.arange(0.0, t[-1], 1.0 / model.capture_rate)
    C, J = len(tc), TOPO.n_joints
    capture = single.Truth(t, cam, tc, np.zeros((C, J), np.int8), np.zeros((C, J), bool)).at(tc)
    obs = observe(capture, model, rng)
    records, sent, arrival, sensor_t = send([(body, obs, None)], tc, model, rng,
                                            f"skeleton/raw/{sensor}")
    glitch = obs.flags["jump"] | obs.flags["snap"] | obs.flags["swap"]
    truth = single.Truth(t, cam, tc, obs.state, glitch)
    return Scene(setting, records, truth, capture, obs.raw, obs.flags, sent, arrival, sensor_t)


def make(setting: Setting) -> Scene:
    """Simulate one setting of the family."""
    world, dt = cut(setting.take)
    return simulate(world, dt, setting.view, setting.model, setting.seed, setting=setting)


# -- the family -----------------------------------------------------------------------------------
_R = dataclasses.replace
TYPICAL = Model(across=0.005, ratio=1.7, corr=0.003, corr_tau=0.2, bias=0.008, scale=0.01,
                jump_rate=0.2, snap_rate=0.05, swap_rate=0.03)
OUTLIERS = {"jump_rate": 1.0, "snap_rate": 0.3, "swap_rate": 0.2}


def _named() -> list[tuple[str, View, Model]]:
    """The named settings: each moves the typical one along one or two axes; the last is harsh."""
    v, m = View(azimuth=20.0), TYPICAL
    return [
        ("quiet 2 m, 30 Hz", View(distance=2.0), Model(across=0.002, ratio=1.5, bias=0.003,
                                                       send_rate=30.0, latency=0.010)),
        ("typical 3 m", v, m),
        ("noisy 4 m", View(azimuth=-15.0, distance=4.0),
         _R(m, across=0.015, ratio=2.0, corr=0.005, bias=0.012, depth_power=2.0, latency=0.02)),
        ("correlated noise", v, _R(m, across=0.004, corr=0.010, corr_tau=0.5)),
        ("bias 2 cm", v, _R(m, bias=0.020, bias_tau=8.0)),
        ("scale drift 4 %", v, _R(m, scale=0.04, scale_tau=5.0)),
        ("outliers", v, _R(m, **OUTLIERS)),
        ("side-on", View(azimuth=90.0, turn=10.0), m),
        ("45°", View(azimuth=45.0), m),
        ("camera high", View(azimuth=10.0, height=2.0), m),
        ("camera low", View(azimuth=-10.0, distance=2.5, height=0.4), m),
        ("15 Hz", v, _R(m, send_rate=15.0, latency=0.025, jitter=0.006)),
        ("30 Hz", v, _R(m, send_rate=30.0, latency=0.010)),
        ("close: limbs leave the view", View(distance=1.7, height=0.8, travel=0.0), m),
        ("from behind", View(azimuth=160.0), _R(m, swap_rate=0.3)),
        ("clock offset, lost frames", v, _R(m, clock_offset=3725.4, clock_drift=1e-4,
                                           drop_p=0.03)),
        ("noisy hands and feet", v, _R(m, across=0.006, extremity=2.5)),
        ("harsh", View(azimuth=70.0, distance=3.8),
         _R(m, across=0.012, ratio=2.0, corr=0.006, corr_tau=0.3, bias=0.015, scale=0.03,
            send_rate=15.0, latency=0.025, extremity=2.0, **OUTLIERS)),
    ]


def _drawn(rng: np.random.Generator, i: int) -> tuple[str, View, Model]:
    """A setting drawn at random over the family's ranges."""
    u = rng.uniform
    view = View(azimuth=float(u(-180.0, 180.0)), distance=float(u(2.0, 4.0)),
                height=float(u(0.4, 2.0)), turn=float(u(0.0, 40.0)),
                turn_period=float(u(5.0, 12.0)), travel=float(u(0.0, 0.6)))
    model = Model(across=float(u(0.002, 0.015)), ratio=float(u(1.5, 2.0)),
                  corr=float(u(0.0, 0.01)), corr_tau=float(u(0.1, 0.5)),
                  depth_power=float(rng.choice([0.0, 2.0])), extremity=float(u(1.0, 2.5)),
                  bias=float(u(0.002, 0.02)), bias_tau=float(u(3.0, 10.0)),
                  scale=float(u(0.0, 0.04)), jump_rate=float(u(0.0, 1.0)),
                  snap_rate=float(u(0.0, 0.3)), swap_rate=float(u(0.0, 0.2)),
                  send_rate=float(rng.choice([15.0, 20.0, 30.0])), drop_p=float(u(0.0, 0.03)),
                  latency=float(u(0.010, 0.025)), jitter=float(u(0.001, 0.008)),
                  clock_offset=float(u(0.0, 7200.0)), clock_drift=float(u(-1e-4, 1e-4)))
    return f"random {i + 1}", view, model


QUICK = ("typical 3 m", "noisy 4 m", "outliers", "side-on", "15 Hz", "close: limbs leave the view",
         "harsh")


def takes(data: Path | None) -> list[Take]:
    """The mocap pieces the full family cycles through: the shared CMU takes (10 s pieces)
    when present, else two pieces of the bundled excerpt."""
    root = (data / "mocap" / "cmu_bvh") if data else None
    a = root / "cmu_01_01.bvh" if root else None
    b = root / "cmu_scaled_131_01.bvh" if root else None
    if a is not None and b is not None and a.exists() and b.exists():
        return [Take(a, 0.0, 10.0), Take(b, 0.0, None), Take(a, 11.0, 10.0)]
    return [Take(EXCERPT, 0.0, None), Take(EXCERPT, 1.0, 7.0)]


def family(quick: bool = False, data: Path | None = None, drawn: int = 6) -> list[Setting]:
    """The family's settings. ``quick``: the 7 named in ``QUICK``, 6 s of the bundled excerpt
    each; else every named setting plus ``drawn`` random ones, cycling through ``takes(data)``."""
    named = _named()
    if quick:
        chosen = [x for x in named if x[0] in QUICK]
        return [Setting(name, Take(EXCERPT, 1.0 * (i % 3), 6.0), view, model, 1000 + i)
                for i, (name, view, model) in enumerate(chosen)]
    rng = np.random.default_rng(20261216)
    rows = named + [_drawn(rng, i) for i in range(drawn)]
    pieces = takes(data)
    return [Setting(name, pieces[i % len(pieces)], view, model, 2000 + i)
            for i, (name, view, model) in enumerate(rows)]
