"""``edge sensor kinect``: a Kinect v2 through the Kinect for Windows SDK 2.0 (``pykinect2``).

The reader polls pykinect2's ``PyKinectRuntime(FrameSourceTypes_Body)``: when
``has_new_body_frame()`` it takes ``get_last_body_frame()`` (a ``KinectBodyFrameData``: up to six
``bodies`` with ``is_tracked``, ``tracking_id`` and ``joints[j].Position.x/y/z`` /
``joints[j].TrackingState`` in JointType order, plus ``floor_clip_plane`` and the SDK's
``relative_time``) and hands every tracked body to the publisher as one SKEL/1 frame:
``t`` = RelativeTime (the sensor clock, 100 ns ticks) in seconds, body ids = tracking ids, the
SDK's tracking states (0/1/2 = N/I/T, the same codes), and ``floor=x,y,z,w`` (the floor clip
plane: floor height and tilt; all zero while the SDK sees no floor) in the header.

pykinect2 0.1.0 (its last release, 2015) no longer imports on current Python, NumPy and
comtypes; ``load`` imports it from its source with the fixes its users apply by hand
(``PATCHES``), which also make ``has_new_body_frame`` work and keep the frame's RelativeTime.
The reader skips a frame it has already sent all the same (same RelativeTime, or the same body
objects when there is none).

The SDK cannot run on this project's machines (Windows, USB 3 and the sensor are needed):
``Replay`` is a stand-in for the runtime object with the same attributes, fed by a recorded
Kinect v2 CSV (MSR Labanotation format), and is what the tests and ``--replay`` use.
"""

from __future__ import annotations

import ctypes
import importlib.util
import logging
import re
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from edge import config, importers
from edge.core import frame
from edge.errors import EdgeError
from edge.sensors.publish import Publisher, Stats

log = logging.getLogger("edge.sensor")

FRAME_SOURCE_BODY = 32  # PyKinectV2.FrameSourceTypes_Body
JOINT_COUNT = 25  # PyKinectV2.JointType_Count; kinect_v2.toml lists the joints in this order
MAX_BODIES = 6  # KINECT_MAX_BODY_COUNT
TICKS = 1e-7  # s per RelativeTime tick (a TimeSpan: 100 ns)


# ---- pykinect2 on today's Python --------------------------------------------------------------

# (pattern, replacement) per module: the fixes pykinect2's users apply by hand (its issues #37,
# #88, #110), made on the source text at import; the installed files are left as they are.
PATCHES: dict[str, list[tuple[str, str]]] = {
    "pykinect2.PyKinectV2": [
        # a 32-bit structure size asserted; 64-bit Python has 80
        (r"assert sizeof\(tagSTATSTG\) == 72, sizeof\(tagSTATSTG\)",
         "assert sizeof(tagSTATSTG) in (72, 80), sizeof(tagSTATSTG)"),
        # comtypes after 1.1.4 refuses the generated module's version check
        (r"from comtypes import _check_version; _check_version\(''\)",
         "pass  # edge: comtypes' version check of generated code dropped"),
    ],
    "pykinect2.PyKinectRuntime": [
        (r"\btime\.clock\(\)", "time.perf_counter()"),  # removed in Python 3.8
        (r"\bnumpy\.object\b", "object"),  # removed in NumPy 1.24
        # removed from the C API in Python 3.10; only colour surfaces (unused here) need it
        (r"ctypes\.pythonapi\.PyObject_AsWriteBuffer", "_EdgeNoWriteBuffer()"),
        # 0.1.0 sets a local instead of the attribute, so has_new_body_frame stays true
        (r"(?m)^(\s+)_last_body_frame_access = ", r"\1self._last_body_frame_access = "),
        # 0.1.0 drops the frame's RelativeTime; later code keeps it
        (r"(?m)^(\s+)self\.floor_clip_plane = bodyFrame\.FloorClipPlane\n"
         r"(?!\s*self\.relative_time)",
         r"\1self.floor_clip_plane = bodyFrame.FloorClipPlane\n\1self.relative_time = "
         r"bodyFrame.RelativeTime\n"),
        (r"(?m)^(\s+)res\.floor_clip_plane = self\.floor_clip_plane\n(?!\s*res\.relative_time)",
         r"\1res.floor_clip_plane = self.floor_clip_plane\n\1res.relative_time = "
         r"getattr(self, 'relative_time', None)\n"),
    ],
}

_PRELUDE = {
    "pykinect2.PyKinectRuntime": (
        "class _EdgeNoWriteBuffer:  # edge: stands in for PyObject_AsWriteBuffer\n"
        "    def __call__(self, *_a):\n"
        "        raise NotImplementedError('PyObject_AsWriteBuffer is gone since Python 3.10')\n"
    ),
}


def patch_source(name: str, text: str) -> tuple[str, list[str]]:
    """``text`` of pykinect2 module ``name`` with ``PATCHES`` applied, and the patterns that
    matched (a release that already has a fix just does not match it)."""
    applied = []
    for pattern, repl in PATCHES.get(name, []):
        text, n = re.subn(pattern, repl, text)
        if n:
            applied.append(pattern)
    return _PRELUDE.get(name, "") + text, applied


def _import_patched(name: str) -> Any:
    """Import pykinect2 module ``name`` from its patched source (once)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise ImportError(f"{name} not found")
    with open(spec.origin, encoding="utf-8") as fh:
        source, applied = patch_source(name, fh.read())
    log.debug("%s: %d compatibility fixes applied", name, len(applied))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        exec(compile(source, spec.origin, "exec"), module.__dict__)  # its own code, patched
    except BaseException:
        del sys.modules[name]
        raise
    return module


def load() -> Any:
    """A running ``PyKinectRuntime`` reading body frames (raises EdgeError off Windows or
    without the SDK)."""
    if sys.platform != "win32":
        raise EdgeError("edge sensor kinect needs Windows and the Kinect for Windows SDK 2.0 "
                        "(docs/sensors.md); --replay FILE plays a recording instead")
    try:
        _import_patched("pykinect2.PyKinectV2")
        runtime = _import_patched("pykinect2.PyKinectRuntime")
    except ImportError as exc:
        raise EdgeError(f"cannot import pykinect2 ({exc}): pip install 'edge[kinect]'") from None
    try:
        return runtime.PyKinectRuntime(FRAME_SOURCE_BODY)
    except OSError as exc:  # kinect20.dll missing: the SDK is not installed
        raise EdgeError(f"cannot open the Kinect ({exc}): is the Kinect for Windows SDK 2.0 "
                        "installed and the sensor plugged into USB 3?") from None


# ---- one body frame → one SKEL/1 frame --------------------------------------------------------

def convert(data: Any) -> tuple[float | None, tuple[frame.Body, ...], dict[str, str]]:
    """``(t, bodies, extra)`` of one ``KinectBodyFrameData``: ``t`` from RelativeTime in s
    (None when the pykinect2 release does not expose it), every tracked body, and the floor
    clip plane as ``extra["floor"]``."""
    bodies = []
    for body in data.bodies if data.bodies is not None else ():
        if body is None or not body.is_tracked:
            continue
        xyz = np.empty((JOINT_COUNT, 3))
        state = np.empty(JOINT_COUNT, dtype=np.int8)
        joints = body.joints
        for j in range(JOINT_COUNT):
            p = joints[j].Position
            xyz[j] = (p.x, p.y, p.z)
            state[j] = joints[j].TrackingState  # TrackingState_NotTracked/Inferred/Tracked
        bad = ~np.isfinite(xyz).all(axis=1)
        if bad.any():  # the SDK reports an unseen joint as NaN/inf at times: not tracked
            xyz[bad] = 0.0
            state[bad] = frame.N
        bodies.append(frame.Body(str(int(body.tracking_id)), xyz, state))
    extra: dict[str, str] = {}
    plane = data.floor_clip_plane
    if plane is not None:
        extra["floor"] = f"{plane.x:.4f},{plane.y:.4f},{plane.z:.4f},{plane.w:.4f}"
    rel = getattr(data, "relative_time", None)
    return (None if rel is None else int(rel) * TICKS), tuple(bodies[:frame.MAX_BODIES]), extra


def run(cfg: config.Mqtt, topic: str, runtime: Any, rate: float | None = None,
        duration: float | None = None, stop: threading.Event | None = None,
        poll: float = 0.002, wait: float = 0.0) -> Stats:
    """Publish every new body frame of ``runtime`` on ``topic`` until ``stop``/``duration``.
    With ``wait`` > 0, first wait that long for the broker (an error if it does not answer)."""
    stop = stop or threading.Event()
    last: object = None
    with Publisher(cfg, topic, rate) as pub:
        if wait > 0 and not pub.wait_connected(wait):
            raise EdgeError(f"no broker at {cfg.host}:{cfg.port} within {wait:g} s")
        start = time.monotonic()
        while not stop.is_set():
            if duration is not None and time.monotonic() - start >= duration:
                break
            if pub.failed:
                raise pub.failed
            if not runtime.has_new_body_frame():
                stop.wait(poll)
                continue
            data = runtime.get_last_body_frame()
            captured = time.monotonic()
            if data is None:
                stop.wait(poll)
                continue
            t, bodies, extra = convert(data)
            key: object = t if t is not None else tuple(id(b) for b in data.bodies)
            if key == last:  # pykinect2 0.1.0 reports the same frame as new again
                stop.wait(poll)
                continue
            last = key
            pub.offer(captured if t is None else t, bodies, extra, captured)
        return pub.stats


# ---- a stand-in for PyKinectRuntime -----------------------------------------------------------

class _CameraSpacePoint(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float)]


class _Joint(ctypes.Structure):
    _fields_ = [("JointType", ctypes.c_int), ("Position", _CameraSpacePoint),
                ("TrackingState", ctypes.c_int)]


class _Vector4(ctypes.Structure):
    _fields_ = [("x", ctypes.c_float), ("y", ctypes.c_float), ("z", ctypes.c_float),
                ("w", ctypes.c_float)]


class _Body:
    """pykinect2's ``KinectBody``: ``is_tracked``, ``tracking_id``, ``joints`` (ctypes)."""

    def __init__(self, tracking_id: int | None, xyz: Any = None, state: Any = None) -> None:
        self.is_tracked = tracking_id is not None
        self.tracking_id = -1 if tracking_id is None else tracking_id
        if self.is_tracked:
            self.joints = (_Joint * JOINT_COUNT)()
            for j in range(JOINT_COUNT):
                self.joints[j].JointType = j
                self.joints[j].Position = _CameraSpacePoint(*xyz[j])
                self.joints[j].TrackingState = int(state[j])


class _BodyFrameData:
    """pykinect2's ``KinectBodyFrameData``: ``bodies``, ``floor_clip_plane``,
    ``relative_time``."""

    def __init__(self, bodies: list[_Body], plane: _Vector4, relative_time: int) -> None:
        self.bodies = np.empty(MAX_BODIES, dtype=object)
        for i in range(MAX_BODIES):
            self.bodies[i] = bodies[i] if i < len(bodies) else _Body(None)
        self.floor_clip_plane = plane
        self.relative_time = relative_time

    def copy(self) -> _BodyFrameData:
        return _BodyFrameData(list(self.bodies), self.floor_clip_plane, self.relative_time)


class Replay:
    """Stands in for ``PyKinectRuntime(FrameSourceTypes_Body)``: a thread delivers the frames
    of recorded Kinect v2 CSVs (MSR Labanotation format: RelativeTime ticks, then x y z state
    per joint) at their recorded pace, as the SDK's frame thread does; each CSV is one body with
    its own tracking id. ``pause(s)`` holds delivery (a USB stall), ``loop`` repeats."""

    FLOOR = (0.0, 0.9952, 0.0980, 1.1301)  # a plausible plane: sensor 1.13 m up, tilted 5.6°

    def __init__(self, paths: Sequence[str], loop: bool = False, speed: float = 1.0,
                 first_id: int = 72057594037931101) -> None:
        clips = []
        for path in paths:
            with open(path, encoding="utf-8") as fh:  # the recording's own RelativeTime ticks
                first = int(fh.readline().split(",", 1)[0])
            ticks, rows = [], []
            for rec in importers.laban(path, delay=0.0):
                f = frame.parse(rec.payload)
                ticks.append(first + round(f.t / TICKS))
                rows.append(f.bodies[0])
            clips.append((ticks, rows))
        if not clips or not clips[0][0]:
            raise EdgeError("Replay needs at least one recording with frames")
        self.clips = clips
        self.ids = [first_id + i for i in range(len(clips))]
        self.loop, self.speed = loop, speed
        self.max_body_count = MAX_BODIES
        self.delivered = 0
        self._lock = threading.Lock()
        self._last: _BodyFrameData | None = None
        self._last_time = self._last_access = 0.0
        self._closed = threading.Event()
        self._held_until = 0.0
        self.done = threading.Event()
        self._thread = threading.Thread(target=self._frames, name="kinect-replay", daemon=True)
        self._thread.start()

    def _frames(self) -> None:
        ticks = self.clips[0][0]
        period_ticks = (ticks[-1] - ticks[0]) + round(1 / 30 / TICKS)
        start, n, passes = time.monotonic(), 0, 0
        while not self._closed.is_set():
            i = n % len(ticks)
            passes = n // len(ticks)
            if passes and not self.loop:
                break
            rel = ticks[i] - ticks[0] + passes * period_ticks
            due = start + rel * TICKS / self.speed
            if self._closed.wait(max(0.0, due - time.monotonic())):
                break
            while time.monotonic() < self._held_until and not self._closed.is_set():
                time.sleep(0.005)
            bodies = []
            for (_, rows), tid in zip(self.clips, self.ids, strict=True):
                b = rows[min(i, len(rows) - 1)]
                bodies.append(_Body(tid, b.xyz, b.state))
            data = _BodyFrameData(bodies, _Vector4(*self.FLOOR), ticks[0] + rel)
            with self._lock:
                self._last = data
                self._last_time = time.perf_counter()
                self.delivered += 1
            n += 1
        self.done.set()

    def pause(self, seconds: float) -> None:
        """Deliver nothing for ``seconds`` (frames due meanwhile are delivered late, at once)."""
        self._held_until = time.monotonic() + seconds

    def has_new_body_frame(self) -> bool:
        return self._last_time > self._last_access

    def get_last_body_frame(self) -> _BodyFrameData | None:
        with self._lock:
            if self._last is None:
                return None
            self._last_access = time.perf_counter()
            return self._last.copy()

    def close(self) -> None:
        self._closed.set()
        self._thread.join(2.0)

