"""Per-client limits, and the count of every breach: pure parts the broker's guard uses.

``TokenBucket`` paces a client's PUBLISH packets (``broker.max_publish_rate`` sustained,
``broker.publish_burst`` at once); ``Breaches`` counts refusals by kind (``auth_failed``,
``publish_denied``, ``rate_limited``…) and logs each with the client id, at most once per kind
and client every ``every`` seconds, so a flood of them costs a counter, not a log line each.
``exempt(peer)`` tells the appliance's own processes (loopback) from everyone else.
"""

from __future__ import annotations

import logging
import math
from collections import Counter

# only these: another 127.x.y.z source counts as a remote client (the tests use 127.0.0.2)
LOOPBACK = frozenset({"127.0.0.1", "::1", "::ffff:127.0.0.1"})


class TokenBucket:
    """``rate`` tokens a second up to ``burst``; a take below zero is a debt to wait out.

    ``take(now)`` returns 0.0 when the token was there, else how long (s) until the debt is
    repaid: the caller waits that long, which paces the client at ``rate`` without a queue.
    """

    __slots__ = ("burst", "rate", "stamp", "tokens")

    def __init__(self, rate: float, burst: float, now: float) -> None:
        self.rate, self.burst = rate, burst
        self.tokens = burst
        self.stamp = now

    def take(self, now: float, n: int = 1) -> float:
        # tokens = min(burst, tokens + Δt · rate) − n
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.stamp) * self.rate) - n
        self.stamp = now
        return 0.0 if self.tokens >= 0 else -self.tokens / self.rate


def exempt(host: str) -> bool:
    """True for a loopback peer: edge's own processes on the appliance are never limited."""
    return host in LOOPBACK


class Breaches:
    """Limit breaches counted by kind, each logged with its client at a limited rate."""

    MAX_TRACKED = 1024  # (kind, client) pairs remembered for rate limiting the log

    def __init__(self, log: logging.Logger, every: float = 10.0) -> None:
        self.log = log
        self.every = every
        self.counts: Counter[str] = Counter()
        self._logged: dict[tuple[str, str], tuple[float, int]] = {}

    def add(self, kind: str, client: str, detail: str, now: float) -> None:
        """Count one ``kind`` breach by ``client`` (id and peer); log it unless it was just."""
        self.counts[kind] += 1
        key = (kind, client)
        last, seen = self._logged.get(key, (-math.inf, 0))
        seen += 1
        if now - last >= self.every:
            more = f" ({seen - 1} more since the last report)" if seen > 1 else ""
            self.log.warning("client %s: %s%s", client, detail, more,
                             extra={"reason": kind, "client": client})
            if len(self._logged) >= self.MAX_TRACKED:
                self._logged.clear()
            self._logged[key] = (now, 0)
        else:
            self._logged[key] = (last, seen)

    def count(self, kind: str) -> None:
        """Count one without logging (what Mosquitto refused and logged itself)."""
        self.counts[kind] += 1

    def snapshot(self) -> dict[str, int]:
        return dict(sorted(self.counts.items()))


__all__ = ["Breaches", "TokenBucket", "exempt"]
