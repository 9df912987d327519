"""Multi-sensor scenes: one room, two or three simulated Kinects, one or two people.

World space is metres, y up, the floor at 0. Each sensor stands at ``height`` m, ``distance`` m
from its aim point, at ``azimuth`` degrees around it, looking at the aim point 1 m above the
floor (rolled by ``roll`` degrees: 180 is mounted upside-down); its camera space is Kinect's
(x to the sensor's left, y up, z forward). Each sees every person through its own
``family.Model`` (independent noise, bias, occlusion from *its* viewpoint — a side-on body hides
its far limbs from that sensor only —, mirrored left/right while a person faces away, its own
latency and clock: offset by seconds to hours, running fast or slow) and through its own
frustum: a person whose torso leaves a sensor's view is lost by it, and found again later under
a new body id, as Kinect does. People also hide each other (a joint behind another person's
limbs or torso is occluded). A sensor may drop out (no frames at all for a while; bodies come
back under new ids) or be *bumped*: at ``bump.t`` its pose turns by ``bump.rotation`` (a
rotation vector, degrees, in its camera space) and moves by ``bump.translation`` (m, camera
space), and stays so.

Public API (stable, for the fusion work and its tests):

* ``scenes(quick=False) -> list[MultiScene]`` — the standard scenes (two sensors 90° apart with
  a walking person; three at 120°; side-on to one sensor; walking out of one sensor's view into
  another's; two people who cross; a sensor that drops out and comes back; a sensor bumped
  mid-recording; a sensor mounted upside-down across the room). Deterministic.
* ``make(setting) -> MultiScene`` for a ``MultiSetting`` (``Rig`` sensors, ``Person`` people).
* ``MultiScene``: ``records`` (``skeleton/raw/<sensor>`` at arrival times, receiver clock,
  sorted), ``t`` (T,) and ``xyz`` (P, T, 25, 3): each person's truth in the *reference* sensor
  ``a``'s camera space on a fine grid; ``truth(person, sensor=None) -> simulate.Truth`` (in a's
  space, or in that sensor's own space for scoring its single-sensor output; states from that
  sensor, or from a); ``extrinsic(sensor, t) -> (4, 4)`` the true transform from the sensor's
  camera space to a's at receiver time ``t`` (changes at a bump); ``bodies[sensor][body_id] ->
  person``; ``calibration_error(sensor, T, t) -> (degrees, mm)``; ``arrays()``/``meta()`` for
  files (``edge.eval.scenes``).
* ``person_track(records, truth, topic=None) -> (metrics.Track, id switches)``: one person
  through a method's output whatever its body ids (the body nearest the truth in each frame),
  ready for ``metrics.with_truth(track, scene.truth(person))``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from edge.core import frame
from edge.core.frame import N
from edge.core.recording import Record
from edge.eval import effects, family, metrics
from edge.eval import simulate as single

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

TOPO = family.TOPO
IX = TOPO.index
GRID = 1.0 / 120.0  # s: the truth's fine grid
_TORSO = [IX[j] for j in ("SpineBase", "SpineMid", "SpineShoulder", "Neck", "ShoulderLeft",
                          "ShoulderRight", "HipLeft", "HipRight")]
_CAP_A = np.array([IX[c[0]] for c in single.CAPSULES])
_CAP_B = np.array([IX[c[1]] for c in single.CAPSULES])
_CAP_R = np.array([c[2] for c in single.CAPSULES]) + 0.03  # clothes, and a margin


@dataclass(frozen=True)
class Bump:
    """At receiver time ``t`` s the sensor turns by ``rotation`` (rotation vector, degrees, in
    its camera space) and moves by ``translation`` (m, camera space)."""

    t: float
    rotation: tuple[float, float, float] = (0.0, 4.0, 1.5)
    translation: tuple[float, float, float] = (0.03, 0.0, -0.02)


@dataclass(frozen=True)
class Rig:
    """One sensor: its place, its model (noise, clock, latency), and what happens to it."""

    name: str
    azimuth: float  # degrees around the aim point, world (0: on +z)
    distance: float = 3.0
    height: float = 1.0
    aim: tuple[float, float] = (0.0, 0.0)  # world x, z it looks at (1 m above the floor)
    roll: float = 0.0  # degrees about its forward axis
    model: family.Model = field(default_factory=lambda: dataclasses.replace(
        family.TYPICAL, mirror_behind=True))
    bump: Bump | None = None
    dropout: tuple[float, float] | None = None  # receiver-clock interval with no frames


@dataclass(frozen=True)
class Person:
    """A mocap take (looped back and forth as long as needed) walked along ``path`` — (t s,
    x m, z m) waypoints, linear between them — facing along it while moving, else ``heading``
    degrees (0: facing +z)."""

    take: family.Take
    path: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 0.0),)
    heading: float = 0.0


@dataclass(frozen=True)
class MultiSetting:
    """A scene: sensors (the first is the reference ``a``), people, length, seed."""

    name: str
    rigs: tuple[Rig, ...]
    people: tuple[Person, ...]
    duration: float = 30.0
    seed: int = 1


def _rotvec(v: Array) -> Array:
    """Rotation vector (radians) → (3, 3) matrix (Rodrigues)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: Array = np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)
    return out


def pose(rig: Rig, bumped: bool = False) -> tuple[Array, Array]:
    """(R, p): the camera's axes as the columns of R (left, up, forward in world space) and its
    position p, before or after its bump. x_camera = Rᵀ (x_world − p)."""
    az = math.radians(rig.azimuth)
    aim = np.array([rig.aim[0], 1.0, rig.aim[1]])
    p = aim + rig.distance * np.array([math.sin(az), 0.0, math.cos(az)])
    p[1] = rig.height
    fwd = (aim - p) / np.linalg.norm(aim - p)
    left = np.cross(np.array([0.0, 1.0, 0.0]), fwd)
    left /= np.linalg.norm(left)
    up = np.cross(fwd, left)
    r = math.radians(rig.roll)
    left, up = math.cos(r) * left + math.sin(r) * up, -math.sin(r) * left + math.cos(r) * up
    R = np.stack([left, up, fwd], axis=1)
    if bumped and rig.bump is not None:
        p = p + R @ np.array(rig.bump.translation)
        R = R @ _rotvec(np.radians(np.array(rig.bump.rotation)))
    return R, p


def _pingpong(world: Array, n: int) -> Array:
    """n frames of a take played forwards, backwards, forwards … (seamless at the turns)."""
    if len(world) >= n:
        return world[:n]
    cycle = np.concatenate([world, world[-2:0:-1]])
    reps = math.ceil(n / len(cycle))
    out: Array = np.concatenate([cycle] * reps)[:n]
    return out


def _person_world(person: Person, t: Array) -> Array:
    """(T, 25, 3) world positions of a person on the grid ``t``: the take in place, turned to
    its heading, carried along its path."""
    world, dt = family.cut(person.take)
    src = np.arange(len(world)) * dt
    span = src[-1]
    n = math.ceil(t[-1] / span) + 1
    # resample the take on the grid, looping it back and forth
    looped = _pingpong(world, len(world) * n)
    ts = np.arange(len(looped)) * dt
    k = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
    w = ((t - ts[k]) / dt)[:, None, None]
    body = (1.0 - w) * looped[k] + w * looped[k + 1]
    body = family.in_place(body, 0.15)
    root = body[:, TOPO.root].copy()
    root[:, 1] = 0.0
    body = body - root.mean(axis=0)  # centred on the origin, the floor where it was
    way = np.array(person.path, dtype=np.float64)
    px = np.interp(t, way[:, 0], way[:, 1])
    pz = np.interp(t, way[:, 0], way[:, 2])
    vx, vz = np.gradient(px, t), np.gradient(pz, t)
    moving = np.hypot(vx, vz) > 0.05
    heading = np.where(moving, np.arctan2(vx, vz), math.radians(person.heading))
    psi = family._facing(body)
    mean_facing = math.atan2(np.sin(psi).mean(), np.cos(psi).mean())
    yaw = heading - mean_facing
    c, s = np.cos(yaw), np.sin(yaw)
    x, z = body[..., 0], body[..., 2]
    turned: Array = body.copy()
    turned[..., 0] = c[:, None] * x + s[:, None] * z
    turned[..., 2] = -s[:, None] * x + c[:, None] * z
    turned[..., 0] += px[:, None]
    turned[..., 2] += pz[:, None]
    return turned


def _hidden_behind(xyz: Array, other: Array) -> Mask:
    """(C, J) joints of ``xyz`` (C, J, 3, camera space) whose image falls inside one of the
    other person's capsules that lies in front of them."""
    z = np.maximum(xyz[..., 2], 0.3)
    uv = xyz[..., :2] / z[..., None]
    zo = np.maximum(other[..., 2], 0.3)
    uvo = other[..., :2] / zo[..., None]
    pa, pb = uvo[:, _CAP_A], uvo[:, _CAP_B]  # (C, K, 2)
    ab = pb - pa
    rel = uv[:, :, None, :] - pa[:, None]
    s = np.clip(np.einsum("cjkd,ckd->cjk", rel, ab)
                / np.maximum(np.einsum("ckd,ckd->ck", ab, ab), 1e-12)[:, None], 0.0, 1.0)
    closest = pa[:, None] + s[..., None] * ab[:, None]
    d = np.linalg.norm(uv[:, :, None, :] - closest, axis=-1)
    zc = (1.0 - s) * zo[:, _CAP_A][:, None] + s * zo[:, _CAP_B][:, None]
    hidden: Mask = np.any((d < _CAP_R / zc) & (z[:, :, None] > zc + 0.1), axis=-1)
    return hidden


def _presence(seen: Mask, rate: float, settle: float = 0.3) -> tuple[Mask, Array]:
    """Kinect's body tracking over (C,) torso-visible flags: a body is found after ``settle`` s
    in view, lost after ``settle`` s out of it. Returns (present (C,), epoch (C,): how many times
    it was found before, for its body id)."""
    need = max(1, round(settle * rate))
    present = np.zeros(len(seen), bool)
    epoch = np.zeros(len(seen))
    on, run_in, run_out, count = False, 0, 0, -1
    for k, v in enumerate(seen):
        run_in, run_out = (run_in + 1, 0) if v else (0, run_out + 1)
        if not on and run_in >= need:
            on, count = True, count + 1
        elif on and run_out >= need:
            on = False
        present[k] = on
        epoch[k] = max(count, 0)
    return present, epoch


def _body_id(sensor: int, person: int, epoch: int) -> str:
    """Kinect-like tracking ids: large, different per sensor, new every time a body is found."""
    return str(72057594037927936 + 1000 * sensor + 10 * epoch + person)


@dataclass(frozen=True)
class SensorTruth:
    """One sensor's side of a scene: capture instants (receiver clock), sensor clock, the pose
    switch time, and per person its true camera-space positions, states and presence."""

    tc: Array
    sensor_t: Array
    capture: Array  # (P, C, J, 3) truth in this sensor's camera space at its captures
    state: npt.NDArray[np.int8]  # (P, C, J)
    present: Mask  # (P, C)
    body: list[list[str]]  # [person][capture] body id ("" when absent)


@dataclass
class MultiScene:
    """A multi-sensor recording and its truth (see the module docstring)."""

    setting: MultiSetting
    records: list[Record]
    t: Array
    xyz: Array  # (P, T, J, 3) in a's camera space
    world: Array  # (P, T, J, 3)
    sensors: dict[str, SensorTruth]
    bodies: dict[str, dict[str, int]]

    @property
    def name(self) -> str:
        return self.setting.name

    @property
    def reference(self) -> str:
        return self.setting.rigs[0].name

    def rig(self, sensor: str) -> Rig:
        return next(r for r in self.setting.rigs if r.name == sensor)

    def extrinsic(self, sensor: str, t: float = 0.0) -> Array:
        """(4, 4): x_a = T x_sensor, homogeneous, at receiver time ``t`` (m)."""
        Ra, pa = pose(self.setting.rigs[0])
        rig = self.rig(sensor)
        Rs, ps = pose(rig, rig.bump is not None and t >= rig.bump.t)
        out = np.eye(4)
        out[:3, :3] = Ra.T @ Rs  # x_a = Raᵀ (Rs x_s + p_s − p_a)
        out[:3, 3] = Ra.T @ (ps - pa)
        return out

    def calibration_error(self, sensor: str, estimate: Array, t: float = 0.0
                          ) -> tuple[float, float]:
        """(degrees, mm) between an estimated (4, 4) sensor → a transform and the truth at t:
        the angle of R_trueᵀ R_est, and the distance between the sensor positions."""
        true = self.extrinsic(sensor, t)
        d = true[:3, :3].T @ estimate[:3, :3]
        angle = math.degrees(math.acos(float(np.clip((np.trace(d) - 1.0) / 2.0, -1.0, 1.0))))
        return angle, 1e3 * float(np.linalg.norm(true[:3, 3] - estimate[:3, 3]))

    def truth(self, person: int = 0, sensor: str | None = None, any_sensor: bool = False
              ) -> single.Truth:
        """A ``simulate.Truth`` for ``metrics.with_truth``: the person in a's camera space (or
        in ``sensor``'s own, following its bump), with the states that sensor (default: a)
        reported at its captures (N where it did not see the person). ``any_sensor``: at a's
        captures, the best state any sensor gave each joint in its newest capture (T if any
        tracked it, as the fused stream's states)."""
        name = sensor or self.reference
        st = self.sensors[name]
        state = np.where(st.present[person][:, None], st.state[person], N).astype(np.int8)
        if any_sensor:
            for other in self.sensors.values():
                k = np.clip(np.searchsorted(other.tc, st.tc, side="right") - 1, 0,
                            len(other.tc) - 1)
                seen = np.where(other.present[person][k][:, None], other.state[person][k], N)
                seen[st.tc < other.tc[0]] = N
                state = np.maximum(state, seen).astype(np.int8)  # N < I < T
        xyz = self.xyz[person]
        if sensor is not None and sensor != self.reference:
            xyz = self._in_sensor(self.world[person], sensor)
        return single.Truth(self.t, xyz, st.tc, state, np.zeros(state.shape, bool))

    def _in_sensor(self, world: Array, sensor: str) -> Array:
        rig = self.rig(sensor)
        R0, p0 = pose(rig)
        out: Array = (world - p0) @ R0
        if rig.bump is not None:
            R1, p1 = pose(rig, True)
            after = self.t >= rig.bump.t
            out[after] = (world[after] - p1) @ R1
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The truth as arrays (``truth.npz``): ``t``, ``xyz`` (P, T, J, 3) in a's space;
        per sensor s: ``tc_s``, ``sensor_t_s``, ``capture_s`` (P, C, J, 3, in s's space),
        ``state_s`` (P, C, J), ``present_s`` (P, C), ``extrinsic_s`` (4, 4) before its bump and
        ``extrinsic_after_s`` after it (the same if never bumped)."""
        out: dict[str, np.ndarray] = {"t": self.t, "xyz": self.xyz}
        for name, st in self.sensors.items():
            rig = self.rig(name)
            out[f"tc_{name}"] = st.tc
            out[f"sensor_t_{name}"] = st.sensor_t
            out[f"capture_{name}"] = st.capture
            out[f"state_{name}"] = st.state
            out[f"present_{name}"] = st.present
            out[f"extrinsic_{name}"] = self.extrinsic(name, -math.inf)
            out[f"extrinsic_after_{name}"] = self.extrinsic(
                name, rig.bump.t if rig.bump else -math.inf)
        return out

    def meta(self) -> dict[str, Any]:
        """What the scene is (``scene.json``)."""
        return {
            "kind": "multi", "name": self.name, "reference": self.reference,
            "sensors": [r.name for r in self.setting.rigs],
            "topics": [f"skeleton/raw/{r.name}" for r in self.setting.rigs],
            "bodies": self.bodies,
            "bumps": {r.name: r.bump for r in self.setting.rigs if r.bump},
            "dropouts": {r.name: r.dropout for r in self.setting.rigs if r.dropout},
            "extrinsics": {r.name: self.extrinsic(r.name, -math.inf)
                           for r in self.setting.rigs},
            "extrinsics_after_bump": {r.name: self.extrinsic(r.name, r.bump.t)
                                      for r in self.setting.rigs if r.bump},
            "setting": self.setting,
        }


def _observe_sensor(i: int, rig: Rig, world: Array, t: Array, duration: float, seed: int
                    ) -> tuple[SensorTruth, list[Record], dict[str, int]]:
    """Everything one sensor sees and sends."""
    m = rig.model
    rng = np.random.default_rng([seed, i])
    rate = m.capture_rate * (1.0 + m.clock_drift)  # its 30 Hz, on the receiver's clock
    tc = rng.uniform(0.0, 1.0 / rate) + np.arange(0.0, duration - 0.05, 1.0 / rate)
    k = np.clip(np.searchsorted(t, tc, side="right") - 1, 0, len(t) - 2)
    w = ((tc - t[k]) / (t[k + 1] - t[k]))[None, :, None, None]
    at = (1.0 - w) * world[:, k] + w * world[:, k + 1]  # (P, C, J, 3) world
    R0, p0 = pose(rig)
    cam = (at - p0) @ R0
    if rig.bump is not None:
        R1, p1 = pose(rig, True)
        after = tc >= rig.bump.t
        cam[:, after] = (at[:, after] - p1) @ R1
    P, C = cam.shape[:2]
    obs, present, ids = [], np.zeros((P, C), bool), []
    for p in range(P):
        others = [q for q in range(P) if q != p]
        behind = np.zeros((C, TOPO.n_joints), bool)
        for q in others:
            behind |= _hidden_behind(cam[p], cam[q])
        o = family.observe(cam[p], m, rng, behind)
        seen = (effects.in_view(cam[p][:, _TORSO]) & ~behind[:, _TORSO]).mean(axis=1) >= 0.5
        if rig.dropout is not None:
            seen &= ~((tc >= rig.dropout[0]) & (tc < rig.dropout[1]))
        present[p], epoch = _presence(seen, m.capture_rate)
        ids.append([_body_id(i, p, int(e)) if on else "" for on, e in zip(present[p], epoch,
                                                                           strict=True)])
        obs.append(o)
    topic = f"skeleton/raw/{rig.name}"
    bodies: dict[str, int] = {}
    records: list[Record] = []
    sent = effects.thin(rng, C, m.capture_rate, m.send_rate, m.drop_p)
    if rig.dropout is not None:
        sent = sent[(tc[sent] < rig.dropout[0]) | (tc[sent] >= rig.dropout[1])]
    arrival = effects.arrivals(rng, tc[sent], m.latency, m.jitter, m.spike_p, m.spike)
    sensor_t = m.clock_offset + tc * (1.0 + m.clock_drift)
    for kk, a in zip(sent, arrival, strict=True):
        body = tuple(frame.Body(ids[p][kk], obs[p].raw[kk], obs[p].state[kk])
                     for p in range(P) if present[p, kk])
        for p in range(P):
            if present[p, kk]:
                bodies[ids[p][kk]] = p
        fr = frame.Frame(int(kk), float(sensor_t[kk]), body)
        records.append(Record(float(a), topic, frame.serialize(fr).decode("ascii")))
    state = np.stack([o.state for o in obs])
    return SensorTruth(tc, sensor_t, cam, state, present, ids), records, bodies


def make(setting: MultiSetting) -> MultiScene:
    """Simulate a multi-sensor scene."""
    t = np.arange(0.0, setting.duration + GRID, GRID)
    world = np.stack([_person_world(p, t) for p in setting.people])
    Ra, pa = pose(setting.rigs[0])
    xyz = (world - pa) @ Ra
    sensors, records, bodies = {}, [], {}
    for i, rig in enumerate(setting.rigs):
        st, recs, ids = _observe_sensor(i, rig, world, t, setting.duration, setting.seed)
        sensors[rig.name] = st
        records.extend(recs)
        bodies[rig.name] = ids
    records.sort(key=lambda r: r.t)
    return MultiScene(setting, records, t, xyz, world, sensors, bodies)


def person_track(records: list[Record], truth: single.Truth, topic: str | None = None,
                 max_error: float = 0.5) -> tuple[metrics.Track, int]:
    """One person's track through output records whatever the body ids: at each frame (on
    ``topic``, default all) the body nearest the person's truth (mean joint distance below
    ``max_error`` m). Returns the track and how often the chosen body id changed."""
    tau, ts, xyz, st, ids = [], [], [], [], []
    for rec in records:
        if topic is not None and rec.topic != topic:
            continue
        fr = frame.parse(rec.payload, max_bodies=64)
        here = [b for b in fr.bodies if b.xyz is not None and b.state is not None
                and np.all(np.isfinite(b.xyz))]
        if not here or not truth.t[0] <= rec.t <= truth.t[-1]:
            continue
        true = truth.at(np.array([rec.t]))[0]
        d = [float(np.linalg.norm(b.xyz - true, axis=-1).mean()) for b in here]
        best = int(np.argmin(d))
        if d[best] > max_error:
            continue
        body = here[best]
        assert body.xyz is not None and body.state is not None
        tau.append(rec.t)
        ts.append(fr.t)
        xyz.append(body.xyz)
        st.append(body.state)
        ids.append(body.id)
    switches = sum(1 for x, y in itertools.pairwise(ids) if x != y)
    J = TOPO.n_joints
    if not xyz:
        return metrics.Track(np.zeros(0), np.zeros(0), np.zeros((0, J, 3)),
                             np.zeros((0, J), np.int8), 0, 0, (0.0, 0.0)), 0
    return metrics.Track(np.array(tau), np.array(ts), np.stack(xyz), np.stack(st), len(tau), 0,
                         (tau[0], tau[-1])), switches


# -- the standard scenes --------------------------------------------------------------------------
def settings(quick: bool = False, take: family.Take | None = None,
             mirror: bool = True) -> list[MultiSetting]:
    """The standard multi-sensor scenes (``quick``: shorter). Every sensor has its own clock
    (offsets of seconds to hours, ±20–100 ppm) and latency (10–25 ms); ``mirror`` False: no
    sensor mirrors a body that turns its back (a sensor better than a Kinect)."""
    def _model(**kw: Any) -> family.Model:
        return dataclasses.replace(family.TYPICAL, mirror_behind=mirror, **kw)

    take = take or family.Take(family.EXCERPT, 0.0, None)
    other = dataclasses.replace(take, start=2.0)
    L = 14.0 if quick else 40.0
    a = Rig("a", 0.0, model=_model(clock_offset=12.5, clock_drift=2e-5, latency=0.012))
    b = Rig("b", 90.0, model=_model(across=0.006, clock_offset=3721.0, clock_drift=-6e-5,
                                    latency=0.022))
    c = Rig("c", -120.0, 3.2, 1.4, model=_model(across=0.007, clock_offset=86.25,
                                                  clock_drift=1e-4, latency=0.017,
                                                  send_rate=30.0))
    circle = tuple((float(s), 0.8 * math.sin(2 * math.pi * s / 20.0),
                    0.8 * math.cos(2 * math.pi * s / 20.0)) for s in range(0, 61, 2))
    walker = Person(take, circle)
    return [
        MultiSetting("two sensors 90° apart, one person walking", (a, b), (walker,), L, 11),
        MultiSetting("three sensors 120° apart", (a, dataclasses.replace(b, azimuth=120.0), c),
                     (walker,), L, 12),
        MultiSetting("side-on to a", (a, dataclasses.replace(b, azimuth=70.0)),
                     (Person(take, ((0.0, 0.0, 0.0),), heading=90.0),), L, 13),
        MultiSetting("walks out of a's view into b's",
                     (dataclasses.replace(a, aim=(-1.0, 0.0)),
                      dataclasses.replace(b, azimuth=100.0, aim=(1.0, 0.0))),
                     (Person(take, ((0.0, -2.8, 0.0), (0.3 * L, -1.4, 0.0), (0.7 * L, 1.4, 0.0),
                                    (L, 2.8, 0.0))),), L, 14),
        MultiSetting("two people cross", (a, dataclasses.replace(b, azimuth=80.0)),
                     (Person(take, ((0.0, -1.4, 0.35), (0.5 * L, 1.4, 0.35), (L, -1.4, 0.35))),
                      Person(other, ((0.0, 1.4, -0.35), (0.5 * L, -1.4, -0.35),
                                     (L, 1.4, -0.35)))), L, 15),
        MultiSetting("b drops out and comes back",
                     (a, dataclasses.replace(b, dropout=(0.4 * L, 0.6 * L))), (walker,), L, 16),
        MultiSetting("b bumped mid-recording",
                     (a, dataclasses.replace(b, azimuth=100.0, bump=Bump(0.4 * L))),
                     (walker,), L if quick else 60.0, 17),
        MultiSetting("b upside-down across the room",
                     (a, dataclasses.replace(b, azimuth=180.0, roll=180.0, height=1.8)),
                     (walker,), L, 18),
    ]


def scenes(quick: bool = False) -> list[MultiScene]:
    """Every standard scene, simulated."""
    return [make(s) for s in settings(quick)]
