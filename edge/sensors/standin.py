"""A sensor stand-in: bundled real Kinect v2 recordings published live as a depth-camera app would.

Each body replays one of the bundled MSR Labanotation recordings (MIT licence, edge/data), side by
side 0.8 m apart and out of phase, played forwards then backwards so the motion never jumps at a
loop. Frames go out at ``rate`` Hz on ``skeleton/raw/<sensor>``, one message per frame with every
body inside, ``t`` on the stand-in's own monotonic clock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from importlib import resources

import numpy as np
import numpy.typing as npt
import paho.mqtt.client as paho

from edge import importers
from edge.core import frame


@dataclass(frozen=True)
class Clip:
    """One recording as arrays: ``t (n,)`` s, ``xyz (n,J,3)`` m, ``state (n,J)``."""

    t: npt.NDArray[np.float64]
    xyz: npt.NDArray[np.float64]
    state: npt.NDArray[np.int8]

    def at(self, tau: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]]:
        """The sample nearest to ``tau`` seconds, playing forwards then backwards (ping-pong)."""
        span = float(self.t[-1])
        phase = tau % (2.0 * span)
        local = phase if phase <= span else 2.0 * span - phase
        i = min(int(np.searchsorted(self.t, local)), len(self.t) - 1)
        return self.xyz[i], self.state[i]


def bundled_clips() -> list[Clip]:
    """The recordings that ship with edge, as Clips."""
    clips = []
    folder = resources.files("edge.data")
    for name in sorted(p.name for p in folder.iterdir() if p.name.endswith(".csv")):
        with resources.as_file(folder.joinpath(name)) as path:
            recs = list(importers.laban(path, delay=0.0))
        frames = [frame.parse(r.payload) for r in recs]
        bodies = [f.bodies[0] for f in frames]
        clips.append(Clip(np.array([f.t for f in frames]),
                          np.stack([b.xyz for b in bodies if b.xyz is not None]),
                          np.stack([b.state for b in bodies if b.state is not None])))
    return clips


class StandIn:
    """Builds the raw frame for any instant, for ``bodies`` people."""

    def __init__(self, bodies: int = 1, spacing: float = 0.8) -> None:
        self.clips = bundled_clips()
        self.bodies = bodies
        self.spacing = spacing
        self.seq = 0

    def frame_at(self, tau: float) -> frame.Frame:
        out = []
        for b in range(self.bodies):
            clip = self.clips[b % len(self.clips)]
            xyz, state = clip.at(tau + 1.7 * b)
            xyz = xyz.copy()
            xyz[:, 0] += (b - (self.bodies - 1) / 2.0) * self.spacing
            out.append(frame.Body(str(b + 1), xyz, state))
        self.seq += 1
        return frame.Frame(self.seq, tau, tuple(out))


def run(client: paho.Client, topic: str, bodies: int = 1, rate: float = 30.0,
        duration: float | None = None, stop: threading.Event | None = None) -> int:
    """Publish the stand-in's frames at ``rate`` Hz until ``stop`` or ``duration``; returns the
    number of frames sent. The schedule is absolute, so the rate does not drift."""
    stop = stop or threading.Event()
    stand_in = StandIn(bodies)
    start = time.monotonic()
    sent = 0
    while not stop.is_set():
        now = time.monotonic() - start
        if duration is not None and now >= duration:
            break
        client.publish(topic, frame.serialize(stand_in.frame_at(now)), qos=0)
        sent += 1
        stop.wait(max(0.0, start + sent / rate - time.monotonic()))
    return sent
