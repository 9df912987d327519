"""Retry delays, with nothing but the standard library (the supervisor imports it)."""

from __future__ import annotations

import random


class Backoff:
    """Capped exponential backoff with full jitter: wait U(base, min(cap, base·2ⁿ)) s."""

    def __init__(self, base: float = 0.25, cap: float = 10.0, seed: int | None = None) -> None:
        self.base, self.cap, self.n = base, cap, 0
        self.rng = random.Random(seed)

    def next(self) -> float:
        top = min(self.cap, self.base * (2.0 ** self.n))
        self.n += 1
        return self.rng.uniform(self.base, max(self.base, top))

    def reset(self) -> None:
        self.n = 0
