"""What a depth sensor does to a skeleton, one effect per function, for the simulator family.

Every function is pure: arrays in (``(C, J, 3)`` positions in camera space, m, one row per
capture), arrays out, randomness only from the ``np.random.Generator`` passed in, so a scene is
a deterministic function of its seed. ``edge.eval.family`` composes them; the tests measure each
one against the size it was asked for.

Camera space is Kinect's: x to the sensor's left, y up, z away from the sensor; the *viewing
ray* of a joint is the unit vector from the camera (the origin) to it.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
Mask = npt.NDArray[np.bool_]

# Kinect v2 depth camera: 70.6° × 60° field of view, 0.5–4.5 m range
HFOV, VFOV, NEAR, FAR = 70.6, 60.0, 0.5, 4.5


def rays(xyz: Array) -> Array:
    """(…, 3) unit viewing rays from the camera to each point."""
    out: Array = xyz / np.maximum(np.linalg.norm(xyz, axis=-1, keepdims=True), 1e-9)
    return out


def ar1(rng: np.random.Generator, shape: tuple[int, ...], dt: float, tau: float) -> Array:
    """(C, *shape) unit-variance Gaussian noise, white if ``tau`` ≤ 0, else a stationary AR(1)
    with correlation time ``tau`` s at step ``dt`` s: n[k] = a n[k−1] + √(1−a²) w[k], a = e^(−dt/τ).
    """
    w = rng.standard_normal(shape)
    if tau <= 0.0:
        return w
    a = math.exp(-dt / tau)
    b = math.sqrt(1.0 - a * a)
    out = np.empty_like(w)
    out[0] = w[0]
    for k in range(1, len(w)):
        out[k] = a * out[k - 1] + b * w[k]
    return out


def ray_noise(unit: Array, across: float, ratio: float, n: Array) -> Array:
    """Shape unit-variance noise ``n`` (C, J, 3) to σ = ``across`` m along each axis across the
    viewing ray ``unit`` (C, J, 3) and ``ratio`` × that along it:
    e = σ (n + (ratio − 1)(n·r) r)."""
    along = np.einsum("cjd,cjd->cj", n, unit)[..., None]
    out: Array = across * (n + (ratio - 1.0) * along * unit)
    return out


def drift(rng: np.random.Generator, n: int, shape: tuple[int, ...], dt: float, tau: float,
          smooth: float = 0.3) -> Array:
    """(n, *shape) slowly drifting, about unit-variance offsets every ``dt`` s: an
    Ornstein–Uhlenbeck process (time constant ``tau`` s) through a first-order low-pass
    (``smooth`` s), so that it wanders without frame-to-frame roughness."""
    a = math.exp(-dt / tau)
    g = 1.0 - math.exp(-dt / smooth)
    ou = rng.standard_normal(shape)
    kick = rng.standard_normal((n, *shape)) * math.sqrt(1.0 - a * a)
    out = np.empty((n, *shape))
    out[0] = ou
    for k in range(1, n):
        ou = a * ou + kick[k]  # b ← a b + √(1−a²) w
        out[k] = out[k - 1] + g * (ou - out[k - 1])
    # the low-pass keeps ≈ τ/(τ + smooth) of the variance
    scaled: Array = out / math.sqrt(tau / (tau + smooth))
    return scaled


def scale_about(xyz: Array, centre: Array, s: Array) -> Array:
    """Scale each frame's body (C, J, 3) about ``centre`` (C, 3) by 1 + ``s`` (C,)."""
    out: Array = centre[:, None] + (1.0 + s)[:, None, None] * (xyz - centre[:, None])
    return out


def in_view(xyz: Array, hfov: float = HFOV, vfov: float = VFOV, near: float = NEAR,
            far: float = FAR) -> Mask:
    """(…) True where a point lies inside the depth camera's frustum."""
    z = xyz[..., 2]
    th, tv = math.tan(math.radians(hfov / 2)), math.tan(math.radians(vfov / 2))
    zz = np.maximum(z, 1e-6)
    inside: Mask = ((z > near) & (z < far) & (np.abs(xyz[..., 0]) < th * zz)
                    & (np.abs(xyz[..., 1]) < tv * zz))
    return inside


def clamp_to_view(xyz: Array, hfov: float = HFOV, vfov: float = VFOV, near: float = NEAR,
                  far: float = FAR) -> Array:
    """The nearest point of the frustum along the image axes: where Kinect puts a joint that
    left its view (pinned to the image border, depth clipped to its range)."""
    th, tv = math.tan(math.radians(hfov / 2)), math.tan(math.radians(vfov / 2))
    z = np.clip(xyz[..., 2], near, far)
    x = np.clip(xyz[..., 0], -th * z, th * z)
    y = np.clip(xyz[..., 1], -tv * z, tv * z)
    out: Array = np.stack([x, y, z], axis=-1)
    return out


def runs(mask: Mask) -> Array:
    """(C, J) length of the run of True each element belongs to so far (0 where False)."""
    out = np.zeros(mask.shape, dtype=np.float64)
    run = np.zeros(mask.shape[1:], dtype=np.float64)
    for k in range(len(mask)):
        run = np.where(mask[k], run + 1.0, 0.0)
        out[k] = run
    return out


def per_spell(mask: Mask, values: Array) -> Array:
    """(C, J, …) ``values`` held from the first frame of each run of ``mask`` (C, J) to its end:
    one draw per spell instead of one per frame."""
    held = values.copy()
    for k in range(1, len(mask)):
        cont = (mask[k] & mask[k - 1]).reshape(mask.shape[1:] + (1,) * (values.ndim - 2))
        held[k] = np.where(cont, held[k - 1], values[k])
    return held


def events(rng: np.random.Generator, C: int, rate: float, dt: float, length: tuple[int, int]
           ) -> list[tuple[int, int]]:
    """Poisson events of ``rate`` per second over C frames of ``dt`` s, each lasting a uniform
    whole number of frames in ``length`` (inclusive): a list of (first, end) frame slices."""
    n = rng.poisson(rate * C * dt) if rate > 0 else 0
    starts = np.sort(rng.integers(0, max(C, 1), n))
    lo, hi = length
    lens = rng.integers(lo, hi + 1, n)
    return [(int(a), int(min(C, a + b))) for a, b in zip(starts, lens, strict=True)]


def random_directions(rng: np.random.Generator, n: int) -> Array:
    """(n, 3) uniformly random unit vectors."""
    d = rng.standard_normal((n, 3))
    out: Array = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    return out


def thin(rng: np.random.Generator, C: int, capture_rate: float, send_rate: float,
         drop_p: float) -> npt.NDArray[np.intp]:
    """Indices of the captures a ``send_rate`` Hz link sends out of a ``capture_rate`` Hz
    capture: capture k goes when ⌊k·send/capture + φ⌋ steps (every frame at 30 of 30 Hz, every
    other at 15, two of three at 20), less a fraction ``drop_p`` lost at random."""
    k = np.arange(C)
    phase = rng.uniform(0.0, 1.0)
    slot = np.floor(k * send_rate / capture_rate + phase)
    keep = np.ones(C, dtype=bool)
    keep[1:] = slot[1:] > slot[:-1]
    keep &= rng.random(C) >= drop_p
    return np.flatnonzero(keep)


def arrivals(rng: np.random.Generator, sent: Array, latency: float, jitter: float,
             spike_p: float, spike: tuple[float, float]) -> Array:
    """Arrival times (receiver clock) of frames captured at ``sent`` (receiver clock): a fixed
    ``latency``, gamma jitter (shape 2, mean ``jitter``) and, in a fraction ``spike_p``, a
    uniform extra delay in ``spike``; kept in order as over TCP."""
    n = len(sent)
    delay = latency + (rng.gamma(2.0, jitter / 2.0, n) if jitter > 0 else np.zeros(n))
    hit = rng.random(n) < spike_p
    delay = delay + hit * rng.uniform(spike[0], spike[1], n)
    arrive = sent + delay
    for k in range(1, n):  # in order: a late frame holds back the ones behind it
        arrive[k] = max(arrive[k], arrive[k - 1] + 1e-4)
    out: Array = arrive
    return out
