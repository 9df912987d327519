"""A short video of a person for the webcam sensor's tests and benchmark, made on the spot.

The person is scikit-image's ``astronaut`` (``skimage.data.astronaut()``, a public-domain NASA
portrait that ships inside the package): the image is scaled and shifted frame by frame on a
grey 640 × 480 canvas, as if the person swayed towards the camera and sideways, and written with
OpenCV (Motion-JPEG in AVI, which every OpenCV build reads and writes).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

WIDTH, HEIGHT = 640, 480


def canvas(k: int, fps: float = 30.0) -> np.ndarray:
    """Frame ``k`` (BGR, HEIGHT × WIDTH × 3): the astronaut, 72–88 % of the height, moved by up
    to ±40 px sideways and ±10 px vertically, on 2–3 s cycles."""
    import cv2
    from skimage import data

    rgb = data.astronaut()
    phase = k / fps
    scale = 0.8 + 0.08 * math.sin(2.0 * math.pi * phase / 2.0)
    side = round(HEIGHT * scale)
    img = cv2.resize(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), (side, side),
                     interpolation=cv2.INTER_AREA)
    out = np.full((HEIGHT, WIDTH, 3), 128, dtype=np.uint8)
    x0 = (WIDTH - side) // 2 + round(40 * math.sin(2.0 * math.pi * phase / 3.0))
    y0 = (HEIGHT - side) // 2 + round(10 * math.cos(2.0 * math.pi * phase / 2.5))
    # paste with clipping at the canvas edges
    sx0, sy0 = max(0, -x0), max(0, -y0)
    dx0, dy0 = max(0, x0), max(0, y0)
    w = min(side - sx0, WIDTH - dx0)
    h = min(side - sy0, HEIGHT - dy0)
    out[dy0:dy0 + h, dx0:dx0 + w] = img[sy0:sy0 + h, sx0:sx0 + w]
    return out


def write(path: Path, seconds: float = 3.0, fps: float = 30.0) -> Path:
    """Write the video to ``path`` (.avi) and return it."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (WIDTH, HEIGHT))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    try:
        for k in range(round(seconds * fps)):
            writer.write(canvas(k, fps))
    finally:
        writer.release()
    return path
