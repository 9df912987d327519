"""Several simulated Kinects watching the same person, and how well edge fuses them.

``scene`` runs ``simulate.simulate`` once per sensor on the same mocap, each from its own
viewpoint (``azimuth`` degrees apart), with its own noise seed, latency and clock offset (the
sensor's frame times are shifted; arrivals stay on the receiver clock), optionally mounted
upside-down, labelling left and right the other way round while it sees the person's back (as
a Kinect does), and bumped (turned and shifted) at some time. The truth is in the first sensor's
camera space, on the receiver clock; ``extrinsic`` is each sensor's true pose in it.

``calibration_error`` compares an estimated pose with the true one (degrees, mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from edge.core import frame, topology
from edge.core.calibrate import Pose, angle_deg, kabsch, mirror_index
from edge.core.recording import Record
from edge.eval import simulate

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class View:
    """One sensor of a multi-sensor scene."""

    name: str
    azimuth: float = 0.0  # degrees around the path's middle, relative to the first sensor's
    distance: float = 3.0
    height: float = 0.9
    latency: float = 0.02
    clock: float = 0.0  # s added to this sensor's frame times (its own clock)
    upside_down: bool = False
    swap_behind: bool = False  # left/right labels swapped while the person turns their back
    bump_at: float | None = None  # s: the sensor is knocked at this time
    bump_deg: float = 8.0  # turned this much about its vertical axis
    bump_shift: tuple[float, float, float] = (0.15, 0.0, 0.05)  # m, in its own space


@dataclass
class Scene:
    """The records of every sensor (one list, by arrival), the truth, the true extrinsics."""

    records: list[Record]
    truth: simulate.Truth  # first sensor's camera space, receiver clock
    truths: dict[str, simulate.Truth]
    extrinsic: dict[str, Pose]  # x_first = R x_sensor + t, before any bump
    bumped: dict[str, Pose] = field(default_factory=dict)  # the pose after its bump


def _flip(xyz: Array) -> Array:
    """Upside-down: 180° about the optical axis (x → −x, y → −y)."""
    out = xyz.copy()
    out[..., 0] *= -1.0
    out[..., 1] *= -1.0
    return out


def _yaw_deg(deg: float) -> Array:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def scene(world: Array, dt: float, views: list[View], seed: int = 1,
          base: simulate.Scene | None = None, kinect: simulate.Kinect | None = None) -> Scene:
    """Simulate every view of ``world`` (T,25,3) mocap; see the module docstring."""
    base = base or simulate.Scene()
    kin = kinect or simulate.Kinect()
    topo = topology.get("kinect_v2")
    mirror = mirror_index(topo)
    records: list[Record] = []
    truths: dict[str, simulate.Truth] = {}
    first_truth: simulate.Truth | None = None
    extrinsic: dict[str, Pose] = {}
    bumped: dict[str, Pose] = {}
    for i, v in enumerate(views):
        sc = replace(base, azimuth=base.azimuth + v.azimuth, distance=v.distance,
                     height=v.height)
        recs, truth = simulate.simulate(world, dt, seed * 100 + i, sc,
                                        replace(kin, latency=v.latency), sensor=v.name)
        own = _flip(truth.xyz) if v.upside_down else truth.xyz
        truths[v.name] = replace(truth, xyz=own)
        if first_truth is None:
            first_truth = truths[v.name]
        flat_a = first_truth.xyz.reshape(-1, 3)
        r, t = kabsch(own.reshape(-1, 3), flat_a, np.ones(len(flat_a)))
        extrinsic[v.name] = Pose(r, t)
        bump = None
        if v.bump_at is not None:  # the sensor turns: it now sees x' = B (x − s)
            b = _yaw_deg(v.bump_deg)
            shift = np.array(v.bump_shift)
            bump = (b, shift)
            # x_first = R x + t = R Bᵀ x' + R s + t
            bumped[v.name] = Pose(r @ b.T, r @ shift + t)
        for rec in recs:
            fr = frame.parse(rec.payload)
            bodies = []
            for body in fr.bodies:
                assert body.xyz is not None and body.state is not None
                xyz, st = body.xyz, body.state
                if v.upside_down:
                    xyz = _flip(xyz)
                if v.swap_behind and _back_turned(truth, fr.t, topo):
                    xyz, st = xyz[mirror], st[mirror]
                if bump is not None and v.bump_at is not None and fr.t >= v.bump_at:
                    xyz = (xyz - bump[1]) @ bump[0].T
                bodies.append(frame.Body(body.id, xyz, st))
            out = frame.Frame(fr.seq, fr.t + v.clock, tuple(bodies), fr.extra)
            records.append(Record(rec.t, rec.topic, frame.serialize(out).decode("ascii")))
    records.sort(key=lambda r: r.t)
    assert first_truth is not None
    return Scene(records, first_truth, truths, extrinsic, bumped)


def _back_turned(truth: simulate.Truth, t: float, topo: topology.Topology) -> bool:
    """Whether the person shows the sensor their back at ``t`` (true pose, sensor space)."""
    x = truth.at(np.array([t]))[0]
    fj = topo.frame_joints
    across = x[fj[3]] - x[fj[2]]  # left hip → right hip
    up = x[fj[1]] - x[fj[0]]
    forward = np.cross(up, across)  # the way the chest faces (x left, y up, z away)
    toward = -x[fj[0]]  # from the body to the sensor
    return float(forward @ toward) < 0.0


def calibration_error(est: Pose, true: Pose, points: Array | None = None
                      ) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm). The translation error is the mean
    displacement of ``points`` (N,3, the sensor's own space; default: its origin)."""
    deg = angle_deg(est.rotation @ true.rotation.T)
    pts = np.zeros((1, 3)) if points is None else points
    mm = 1e3 * float(np.mean(np.linalg.norm(est.apply(pts) - true.apply(pts), axis=-1)))
    return deg, mm
