"""``edge sensor webcam``: a webcam or a video file through MediaPipe Pose, published as a
Kinect v2 body.

Frames come from OpenCV (``--device N`` or ``--video FILE``); MediaPipe Pose's legacy solution
API (``mediapipe.solutions.pose``, model complexity 1: the "full" landmark model, the one that
ships inside the mediapipe 0.10.14 wheel, so nothing is downloaded at run time) finds one person
and gives 33 landmarks; ``edge.core.landmarks`` maps them onto the 25 Kinect v2 joints in Kinect
camera space. ``t`` is the capture time on this machine's monotonic clock: when the camera
delivered the frame, or for a video the instant its frame is due (the file plays in real time;
frames the estimator cannot keep up with are skipped, never queued).

MediaPipe Pose tracks one person: frames carry one body or none. The body's id changes each
time the person is found again after being lost, as a Kinect's tracking id would.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import frame, landmarks
from edge.errors import EdgeError
from edge.sensors.publish import Publisher, Stats

log = logging.getLogger("edge.sensor")

DEFAULT_FOV = 65.0  # degrees, horizontal: typical of 720p/1080p webcams (C920: 70°, laptops ~60°)
MODEL_COMPLEXITY = 1  # the only pose landmark model inside the wheel (0 and 2 are downloaded)

Image = npt.NDArray[np.uint8]


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:
        raise EdgeError(f"cannot import OpenCV ({exc}): pip install 'edge[webcam]'") from None
    return cv2


@dataclass(frozen=True)
class Captured:
    """One image: ``t`` capture time (``time.monotonic``), ``bgr (H,W,3)``."""

    t: float
    bgr: Image


def capture(device: int | None = None, video: str | None = None, loop: bool = False,
            stop: threading.Event | None = None, realtime: bool = True) -> Iterator[Captured]:
    """Images from a camera (``device``) or a file (``video``), newest first when behind.

    A camera's frame is stamped when ``read`` returns it; a thread keeps reading so the one
    taken is always the newest (``_newest``). A video plays at its own frame rate from the
    first ``next``: frame k is due at start + k/fps and stamped with that instant; frames
    already a period late are skipped. ``realtime=False`` reads a video as fast as the
    consumer takes it (offline use; stamps are still start + k/fps).
    """
    cv2 = _cv2()
    stop = stop or threading.Event()
    if (device is None) == (video is None):
        raise EdgeError("give a camera (--device N) or a file (--video FILE), not both")
    cap = cv2.VideoCapture(video if video is not None else device)
    if not cap.isOpened():
        what = f"video {video}" if video is not None else f"camera {device}"
        raise EdgeError(f"cannot open {what} with OpenCV")
    try:
        if video is None:
            yield from _newest(cap, device, stop)
            return
        fps = cap.get(cv2.CAP_PROP_FPS)
        fps = fps if 1.0 <= fps <= 240.0 else 30.0
        start: float | None = None
        k = 0
        while not stop.is_set():
            start = time.monotonic() if start is None else start
            due = start + k / fps
            if realtime:
                late = time.monotonic() - due
                if late < 0 and stop.wait(-late):
                    return
                while late > 1.0 / fps:  # behind: skip frames instead of queueing them
                    if not cap.grab():
                        break
                    k += 1
                    due = start + k / fps
                    late = time.monotonic() - due
            ok, img = cap.read()
            if not ok:
                if not loop or k == 0:
                    return
                cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                ok, img = cap.read()
                if not ok:
                    return
            yield Captured(due, img)
            k += 1
    finally:
        cap.release()


def _newest(cap: Any, device: int | None, stop: threading.Event) -> Iterator[Captured]:
    """A camera's frames, newest only: a thread reads every frame the driver delivers (so
    none waits in its buffer) and keeps the last; the consumer takes whichever is newest when
    it is ready for one, and never the same one twice."""
    cv2 = _cv2()
    cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
    cond = threading.Condition()
    slot: list[Captured | None] = [None]
    failed: list[str] = []
    done = threading.Event()

    def grab() -> None:
        while not stop.is_set() and not done.is_set():
            ok, img = cap.read()
            with cond:
                if not ok:
                    failed.append(f"camera {device} stopped delivering frames")
                    cond.notify_all()
                    return
                slot[0] = Captured(time.monotonic(), img)
                cond.notify_all()

    reader = threading.Thread(target=grab, name="camera-grab", daemon=True)
    reader.start()
    try:
        while not stop.is_set():
            with cond:
                while slot[0] is None and not failed and not stop.is_set():
                    cond.wait(0.1)
                if failed:
                    raise EdgeError(failed[0])
                item, slot[0] = slot[0], None
            if item is not None:
                yield item
    finally:
        done.set()
        reader.join(2.0)


class Estimator:
    """MediaPipe Pose on BGR images → one Kinect v2 body in Kinect camera space, or None."""

    def __init__(self, fov: float = DEFAULT_FOV, smooth: bool = False,
                 min_confidence: float = 0.5) -> None:
        try:
            from mediapipe.python.solutions import pose as mp_pose
        except ImportError as exc:
            raise EdgeError(f"cannot import mediapipe ({exc}): pip install 'edge[webcam]' "
                            "(mediapipe 0.10.14 has wheels for Python 3.9–3.12)") from None
        self.fov = fov
        self.mapping = landmarks.mapping("mediapipe_pose")
        self._cv2 = _cv2()
        self._pose = mp_pose.Pose(static_image_mode=False, model_complexity=MODEL_COMPLEXITY,
                                  smooth_landmarks=smooth, enable_segmentation=False,
                                  min_detection_confidence=min_confidence,
                                  min_tracking_confidence=min_confidence)

    def landmarks(self, bgr: Image) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64],
                                             npt.NDArray[np.float64]] | None:
        """MediaPipe's ``world (33,3)`` m, ``uv (33,2)`` normalised and ``vis (33,)``."""
        rgb = self._cv2.cvtColor(bgr, self._cv2.COLOR_BGR2RGB)
        rgb.flags.writeable = False
        res = self._pose.process(rgb)
        if res.pose_landmarks is None or res.pose_world_landmarks is None:
            return None
        img = res.pose_landmarks.landmark
        world = np.array([(p.x, p.y, p.z) for p in res.pose_world_landmarks.landmark])
        uv = np.array([(p.x, p.y) for p in img])
        vis = np.array([p.visibility for p in img])
        return world, uv, vis

    def body(self, bgr: Image) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]] | None:
        """``xyz (25,3)`` m and ``state (25,)`` of the person in ``bgr``, or None."""
        found = self.landmarks(bgr)
        if found is None:
            return None
        world, uv, vis = found
        h, w = bgr.shape[:2]
        return landmarks.to_kinect(self.mapping, world, uv, vis, w, h, self.fov)

    def close(self) -> None:
        self._pose.close()


class Tracker:
    """Turns per-image bodies into SKEL/1 bodies with ids: a new id after each loss."""

    def __init__(self) -> None:
        self.next_id = 1
        self.present = False

    def bodies(self, found: tuple[npt.NDArray[np.float64], npt.NDArray[np.int8]] | None
               ) -> tuple[frame.Body, ...]:
        if found is None:
            if self.present:
                self.next_id += 1
            self.present = False
            return ()
        self.present = True
        return (frame.Body(str(self.next_id), found[0], found[1]),)


def frames(images: Iterator[Captured], estimator: Estimator
           ) -> Iterator[tuple[Captured, tuple[frame.Body, ...]]]:
    """Each image with the bodies found in it."""
    tracker = Tracker()
    for img in images:
        yield img, tracker.bodies(estimator.body(img.bgr))


def run(cfg: config.Mqtt, topic: str, device: int | None = None, video: str | None = None,
        fov: float = DEFAULT_FOV, rate: float | None = None, loop: bool = False,
        duration: float | None = None, stop: threading.Event | None = None,
        smooth: bool = False, on_frame: Callable[[int], None] | None = None,
        connect_timeout: float = 10.0) -> Stats:
    """Publish the person seen by the camera (or in the video) on ``topic`` until the video
    ends, ``stop`` or ``duration``; returns the publisher's stats."""
    stop = stop or threading.Event()
    estimator = Estimator(fov, smooth)
    try:
        with Publisher(cfg, topic, rate) as pub:
            # a video waits for the broker so that it is not played to no one
            if video is not None and not pub.wait_connected(connect_timeout):
                raise EdgeError(f"no broker at {cfg.host}:{cfg.port} within "
                                f"{connect_timeout:g} s")
            start = time.monotonic()
            images = capture(device, video, loop, stop)
            for n, (img, bodies) in enumerate(frames(images, estimator), start=1):
                pub.offer(img.t, bodies, captured=img.t)
                if on_frame:
                    on_frame(n)
                if duration is not None and time.monotonic() - start >= duration:
                    break
            return pub.stats
    finally:
        estimator.close()
