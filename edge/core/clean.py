"""Offline batch correction: a recording in, the live pipeline's output out, byte for byte.

Raw records (topic ``<raw_prefix>/<sensor>``) are pushed into one SensorPipeline per sensor at
their recorded arrival time; each sensor ticks on its own grid ``anchor + k/rate`` (anchor = its
first arrival), exactly as the daemon ticks on its monotonic clock. A tick at time τ includes
every frame that arrived at or before τ.

With ``[fusion]`` on and two or more sensors, every accepted raw frame of a fused sensor also
goes to one ``fuse.Fusion``, whose stream ``<corrected_prefix>/<fusion.name>`` ticks on the
reference sensor's grid from its first frame on, at the same instants as the reference's own
stream, as every stream of the daemon ticks on its one clock. (What a 60 Hz tick shows depends on
how long before it the newest frame came: on a grid of its own, the fused stream and the
reference's differed by up to a tenth in error at display time by that alone.)
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Protocol

from edge import config
from edge.core import frame, fuse, sanity, topology
from edge.core.pipeline import SensorPipeline
from edge.core.recording import Record
from edge.core.topology import Topology
from edge.errors import FrameError, RecordingError


class SensorFilter(Protocol):
    """What the runner drives: SensorPipeline's interface (the baselines of edge.eval have it)."""

    def push(self, frame: frame.Frame, arrival: float) -> str | None: ...

    def tick(self, now: float) -> frame.Frame | None: ...


@dataclass
class Sensor:
    """A sensor's filter, its topology, its place on the output grid and its sanity gate."""

    pipe: SensorFilter
    topo: Topology
    anchor: float
    k: int = 0
    gate: sanity.Tracker = field(default_factory=sanity.Tracker)

    def at(self, k: int, rate: float) -> float:
        return self.anchor + k / rate

    def first_at(self, t: float, rate: float) -> int:
        """The first tick of the grid at or after ``t``."""
        return math.ceil((t - self.anchor) * rate - 1e-9)


@dataclass
class Stats:
    """What a run did: frames in and out, and drops by reason."""

    frames_in: int = 0
    frames_out: int = 0
    dropped: Counter[str] = field(default_factory=Counter)
    errors: list[str] = field(default_factory=list)


def sensor_of(topic: str, prefix: str) -> str | None:
    """``<prefix>/<sensor>`` → sensor name, else None."""
    head, sep, name = topic.rpartition("/")
    return name if sep and head == prefix and name else None


def run(records: Iterable[Record], cfg: config.Config, stats: Stats | None = None,
        make: Callable[[Topology], SensorFilter] | None = None,
        ordered: bool = False) -> Iterator[Record]:
    """Yield corrected records for ``records`` (sorted by time first, stably; with ``ordered``
    they already are, and are taken as they come, never held: a recording read lazily).

    ``make(topology)`` builds each sensor's filter: edge's pipeline by default, a baseline in
    ``edge eval`` — the same grid and the same push/tick order for every method."""
    stats = stats if stats is not None else Stats()
    pc, dc = cfg.pipeline, cfg.daemon
    rate = pc.rate
    sensors: dict[str, Sensor] = {}
    raw = records if ordered else sorted(records, key=lambda r: r.t)
    last = -math.inf
    fusion = fuse.Fusion(cfg) if cfg.fusion.enabled and make is None else None

    def emit_until(limit: float, inclusive: bool) -> Iterator[Record]:
        for name, s in sorted(sensors.items()):
            while True:
                tau = s.at(s.k, rate)
                if tau > limit or (tau == limit and not inclusive):
                    break
                out = s.pipe.tick(tau)
                if out is None:  # idle: jump the grid to the next arrival
                    s.k = max(s.k + 1, s.first_at(limit, rate))
                    break
                s.k += 1
                stats.frames_out += 1
                yield Record(tau, f"{dc.corrected_prefix}/{name}",
                             frame.serialize(out).decode("ascii"))

    for rec in raw:
        if ordered and rec.t < last:
            raise RecordingError(f"records out of time order at t={rec.t}")
        last = rec.t
        name = sensor_of(rec.topic, dc.raw_prefix)
        if name is None:
            continue
        yield from emit_until(rec.t, inclusive=False)
        stats.frames_in += 1
        try:
            fr = frame.parse(rec.payload, max_bodies=pc.max_bodies)
        except FrameError as exc:
            stats.dropped[exc.reason] += 1
            stats.errors.append(f"t={rec.t:.3f} {rec.topic}: {exc}")
            continue
        s = sensors.get(name)
        topo = topology.get(fr.topology)
        if s is None or s.topo is not topo:
            s = Sensor(make(topo) if make else SensorPipeline(pc, topo), topo, rec.t)
            sensors[name] = s
        verdict = s.gate.check(fr, rec.t)  # as the daemon does: no poison frame gets in
        if verdict.reset:
            s.pipe = make(topo) if make else SensorPipeline(pc, topo)
        if verdict.restart:
            s.pipe.push(sanity.restart_frame(fr, verdict.restart), rec.t)
        if verdict.reason:
            stats.dropped[verdict.reason] += 1
            continue
        reason = s.pipe.push(fr, rec.t)
        if reason:
            stats.dropped[reason] += 1
        elif fusion is not None and fusion.wants(name):
            fusion.push(name, fr, rec.t)
            fname = cfg.fusion.name
            if fusion.active and fname not in sensors:
                ref = sensors[fusion.reference]  # (active: the reference has been pushed)
                # on the reference's grid, from its next tick on
                sensors[fname] = Sensor(fuse.FusedOutput(fusion), fusion.topo, ref.anchor,
                                        max(ref.k, ref.first_at(rec.t, rate)))
    end = (last if math.isfinite(last) else 0.0) + pc.timeout + 2.0 / rate
    yield from emit_until(end, inclusive=True)
    if fusion is not None:
        stats.errors += fusion_notes(fusion)


def fusion_notes(fusion: fuse.Fusion) -> list[str]:
    """Why the fused stream has less in it than the recording's sensors could give: the
    reference sensor never seen, or a sensor never calibrated against it (no person in both
    views), in words for the user."""
    seen = sorted(fusion.streams)
    if len(seen) < 2:
        return []
    if not fusion.active:  # (two or more sensors seen, but not the reference)
        return [f"fusion: the reference sensor {fusion.reference!r} never appeared (sensors "
                f"seen: {', '.join(seen)}), so there is no fused stream; set [fusion] "
                "reference to one of them, or leave it empty"]
    return [f"fusion: sensor {name!r} was never calibrated against {fusion.reference!r} (no "
            "person seen by both long enough), so the fused stream has nothing of it"
            for name, st in sorted(fusion.streams.items())
            if st.calib is not None and st.calib.pose is None]
