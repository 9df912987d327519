"""The filters people would otherwise use, run on the same 60 Hz grid as ``edge clean``.

* ``Hold``: sample-and-hold, the newest raw frame as it came (what a viewer without edge shows).
* ``Holt``: the Kinect SDK's double-exponential joint filter (``KinectJointFilter``, Microsoft's
  Kinect v2 samples): jitter radius, Holt smoothing and trend, prediction, a cap on the
  deviation from the raw position; radii doubled for inferred joints; runs once per raw frame.
* ``OneEuro``: the 1€ filter (Casiez, Roussel, Vogel, CHI 2012) per coordinate, on the frames'
  capture times, derivative taken against the previous filtered value as in the reference code.

Each is a *sensor filter* with ``push(frame, arrival)`` and ``tick(now) -> Frame | None`` like
``SensorPipeline``; ``run`` drives any of them (or ``SensorPipeline``) exactly as
``edge.core.clean.run`` drives the pipeline. The pure update functions work on one body's
``(J,3)`` arrays, vectorised over joints.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import clean
from edge.core.clean import SensorFilter, Stats
from edge.core.frame import Body, Frame, I
from edge.core.recording import Record
from edge.core.topology import Topology

Array = npt.NDArray[np.float64]
States = npt.NDArray[np.int8]


# -- Holt double exponential (Kinect SDK) ---------------------------------------------------
@dataclass(frozen=True)
class HoltParams:
    """``TRANSFORM_SMOOTH_PARAMETERS``; defaults are the Kinect v2 sample's."""

    smoothing: float = 0.25  # [0, 1]: higher is smoother
    correction: float = 0.25  # [0, 1]: higher follows the trend faster
    prediction: float = 0.25  # frames predicted ahead
    jitter_radius: float = 0.03  # m
    max_deviation: float = 0.05  # m


@dataclass
class HoltState:
    """Per joint: last raw and filtered positions, trend (J,3), frames seen (J,)."""

    raw: Array
    filtered: Array
    trend: Array
    count: npt.NDArray[np.int64]

    @classmethod
    def empty(cls, J: int) -> HoltState:
        z = np.zeros((J, 3))
        return cls(z.copy(), z.copy(), z.copy(), np.zeros(J, dtype=np.int64))


def holt_update(s: HoltState, raw: Array, state: States, p: HoltParams) -> tuple[HoltState, Array]:
    """One raw frame through the SDK filter: (new state, output positions (J,3))."""
    inferred = (state == I)[:, None]
    jitter = np.where(inferred, 2.0 * p.jitter_radius, max(p.jitter_radius, 1e-4))
    max_dev = np.where(inferred, 2.0 * p.max_deviation, p.max_deviation)
    valid = np.any(raw != 0.0, axis=-1)
    count = np.where(valid, s.count, 0)[:, None]  # an all-zero joint resets its filter
    # frame 2: the mean of the first two raw positions, trend from the first filtered one
    f1 = 0.5 * (raw + s.raw)
    t1 = (f1 - s.filtered) * p.correction + s.trend * (1.0 - p.correction)
    # frame 3 on: jitter filter, then Holt: f = (1−a) x + a (f′ + b′);  b = c (f − f′) + (1−c) b′
    d = np.linalg.norm(raw - s.filtered, axis=-1, keepdims=True)
    w = d / jitter
    f2 = np.where(d <= jitter, raw * w + s.filtered * (1.0 - w), raw)
    f2 = f2 * (1.0 - p.smoothing) + (s.filtered + s.trend) * p.smoothing
    t2 = (f2 - s.filtered) * p.correction + s.trend * (1.0 - p.correction)
    filtered = np.where(count == 0, raw, np.where(count == 1, f1, f2))
    trend = np.where(count == 0, 0.0, np.where(count == 1, t1, t2))
    out = filtered + trend * p.prediction
    dev = np.linalg.norm(out - raw, axis=-1, keepdims=True)
    k = max_dev / np.maximum(dev, 1e-12)
    out = np.where(dev > max_dev, out * k + raw * (1.0 - k), out)  # stay near the raw data
    new = HoltState(raw.copy(), filtered, trend, np.minimum(count[:, 0] + 1, 2))
    return new, out


# -- 1€ filter ------------------------------------------------------------------------------
@dataclass(frozen=True)
class OneEuroParams:
    """The reference defaults: min cutoff 1 Hz, β 0, derivative cutoff 1 Hz."""

    min_cutoff: float = 1.0  # Hz
    beta: float = 0.0  # s/m: cutoff grows by β·|speed|
    d_cutoff: float = 1.0  # Hz


@dataclass
class OneEuroState:
    """Filtered position and speed (J,3), and the previous sample's time (s)."""

    x: Array
    dx: Array
    t: float | None = None


def _alpha(cutoff: Array | float, te: float) -> Array:
    """Smoothing factor of a first-order low-pass at ``cutoff`` Hz for a step ``te`` s."""
    tau = 1.0 / (2.0 * math.pi * np.asarray(cutoff, dtype=np.float64))
    return np.asarray(1.0 / (1.0 + tau / te), dtype=np.float64)


def one_euro_update(s: OneEuroState | None, x: Array, t: float, p: OneEuroParams
                    ) -> OneEuroState:
    """One sample ``x`` (J,3) at ``t`` s: x̂ = α(fc) x + (1−α) x̂′ with fc = f_min + β|dx̂|."""
    if s is None or s.t is None or t <= s.t:
        return OneEuroState(x.copy(), np.zeros_like(x), t)
    te = t - s.t
    dx = (x - s.x) / te
    ad = _alpha(p.d_cutoff, te)
    edx = ad * dx + (1.0 - ad) * s.dx
    a = _alpha(p.min_cutoff + p.beta * np.abs(edx), te)
    return OneEuroState(a * x + (1.0 - a) * s.x, edx, t)


# -- the sensor filters -----------------------------------------------------------------------
@dataclass
class _Track:
    xyz: Array
    state: States
    arrived: float
    holt: HoltState | None = None
    euro: OneEuroState | None = None


@dataclass
class _Base:
    """Body bookkeeping shared by the baselines: timeouts, lost bodies, output frames."""

    topo: Topology
    timeout: float = 0.5
    tracks: dict[str, _Track] = field(default_factory=dict)
    pending_lost: list[str] = field(default_factory=list)
    last_t: float | None = None
    last_src: int = -1
    out_seq: int = 0

    def push(self, fr: Frame, arrival: float) -> str | None:
        if self.last_t is not None and fr.t <= self.last_t:
            return "stale"
        self.last_t, self.last_src = fr.t, fr.seq
        for body in fr.bodies:
            if body.xyz is None or body.state is None:
                if self.tracks.pop(body.id, None) is not None:
                    self.pending_lost.append(body.id)
                continue
            track = self.tracks.get(body.id)
            if track is None:
                track = _Track(body.xyz, body.state, arrival)
                self.tracks[body.id] = track
            track.arrived = arrival
            track.xyz, track.state = self.filter(track, body.xyz, body.state, fr.t)
        return None

    def filter(self, _track: _Track, xyz: Array, state: States, _t: float
               ) -> tuple[Array, States]:
        """The baseline's filter on one body's new frame; the base class holds it as is."""
        return xyz, state

    def tick(self, now: float) -> Frame | None:
        for body_id, track in list(self.tracks.items()):
            if now - track.arrived > self.timeout:
                del self.tracks[body_id]
                self.pending_lost.append(body_id)
        if not self.tracks and not self.pending_lost:
            return None
        bodies = [Body(i, tr.xyz.copy(), tr.state.copy()) for i, tr in self.tracks.items()]
        bodies += [Body(i) for i in self.pending_lost]
        self.pending_lost = []
        self.out_seq += 1
        extra = {"src": str(self.last_src)}
        if self.topo.name != "kinect_v2":
            extra["topo"] = self.topo.name
        return Frame(self.out_seq, self.last_t or 0.0, tuple(bodies), extra)


class Hold(_Base):
    """Sample-and-hold: the newest raw frame, unchanged."""


@dataclass
class Holt(_Base):
    """The Kinect SDK double-exponential filter, once per raw frame."""

    params: HoltParams = field(default_factory=HoltParams)

    def filter(self, track: _Track, xyz: Array, state: States, _t: float
               ) -> tuple[Array, States]:
        s = track.holt or HoltState.empty(self.topo.n_joints)
        track.holt, out = holt_update(s, xyz, state, self.params)
        return out, state


@dataclass
class OneEuro(_Base):
    """The 1€ filter on every coordinate of every joint."""

    params: OneEuroParams = field(default_factory=OneEuroParams)

    def filter(self, track: _Track, xyz: Array, state: States, t: float
               ) -> tuple[Array, States]:
        track.euro = one_euro_update(track.euro, xyz, t, self.params)
        return track.euro.x.copy(), state


# -- the 60 Hz runner ---------------------------------------------------------------------------
def run(records: Iterable[Record], cfg: config.Config,
        make: Callable[[Topology], SensorFilter], stats: Stats | None = None
        ) -> Iterator[Record]:
    """``edge.core.clean.run`` with any sensor filter: the same grid, the same push/tick order."""
    return clean.run(records, cfg, stats, make)


def makers(cfg: config.Config) -> dict[str, Callable[[Topology], SensorFilter]]:
    """The baselines by name, each with the defaults its users would pick."""
    timeout = cfg.pipeline.timeout
    return {
        "hold": lambda topo: Hold(topo, timeout),
        "holt": lambda topo: Holt(topo, timeout),
        "1euro": lambda topo: OneEuro(topo, timeout),
    }
