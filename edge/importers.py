"""Importers from real Kinect v2 data sets into edge recordings of raw SKEL/1 frames.

* MSR Labanotation CSV (``edge import laban``): one line per frame, a timestamp in 100 ns ticks
  followed by 25 × (x, y, z, state) in Kinect SDK joint order, states 2/1/0.
* NTU RGB+D ``.skeleton`` (``edge import ntu``): a frame count, then per frame a body count and
  per body an info line (body id first, tracking state last), a joint count and one line per
  joint (x y z, depth and colour pixels, orientation, tracking state); captured at 30 Hz.

Arrival time = capture time + ``delay`` (s). No importer keeps a copy of the source data.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from edge.core import frame, topology
from edge.core.recording import Record
from edge.errors import RecordingError


def _record(seq: int, t: float, bodies: tuple[frame.Body, ...], topic: str, delay: float
            ) -> Record:
    payload = frame.serialize(frame.Frame(seq, t, bodies)).decode("ascii")
    return Record(t + delay, topic, payload)


def laban(path: str | os.PathLike[str], topic: str = "skeleton/raw/kinect",
          delay: float = 0.02) -> Iterator[Record]:
    """Records from an MSR Labanotation CSV, on its own timestamps (t = 0 at the first)."""
    J = topology.get("kinect_v2").n_joints
    t0: int | None = None
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            cells = [c for c in line.strip().split(",") if c != ""]
            if not cells:
                continue
            if len(cells) != 1 + 4 * J:
                raise RecordingError(f"{path}:{lineno}: expected {1 + 4 * J} values, "
                                     f"got {len(cells)}")
            try:
                ticks = int(cells[0])
                values = np.array(cells[1:], dtype=np.float64).reshape(J, 4)
            except ValueError:
                raise RecordingError(f"{path}:{lineno}: not a number") from None
            t0 = ticks if t0 is None else t0
            xyz = values[:, :3].copy()
            state = values[:, 3].astype(np.int8)
            body = frame.Body("0", xyz, state)
            yield _record(lineno, (ticks - t0) * 1e-7, (body,), topic, delay)


def ntu(path: str | os.PathLike[str], topic: str = "skeleton/raw/kinect",
        delay: float = 0.02, rate: float = 30.0) -> Iterator[Record]:
    """Records from an NTU RGB+D ``.skeleton`` file, captured at ``rate`` Hz."""
    with open(path, encoding="utf-8") as fh:
        words = fh.read().split("\n")
    lines = iter(enumerate(words, start=1))

    def take() -> tuple[int, list[str]]:
        for lineno, line in lines:
            if line.strip():
                return lineno, line.split()
        raise RecordingError(f"{path}: ends early")

    try:
        n_frames = int(take()[1][0])
        for f in range(n_frames):
            n_bodies = int(take()[1][0])
            bodies = []
            for _ in range(n_bodies):
                info = take()[1]
                n_joints = int(take()[1][0])
                rows = [take()[1] for _ in range(n_joints)]
                xyz = np.array([[float(r[0]), float(r[1]), float(r[2])] for r in rows])
                state = np.array([int(r[-1]) for r in rows], dtype=np.int8)
                if n_joints != 25:
                    raise RecordingError(f"{path}: body with {n_joints} joints, expected 25")
                bodies.append(frame.Body(info[0], xyz, state))
            yield _record(f + 1, f / rate, tuple(bodies[: frame.MAX_BODIES]), topic, delay)
    except (ValueError, IndexError):
        raise RecordingError(f"{path}: malformed NTU skeleton file") from None
