"""Who subscribes to what on Mosquitto, read from its log: ``Interest.wants(topic)``.

Mosquitto cannot be asked which topics have subscribers, but with ``log_type subscribe`` it logs
every subscription as ``<client id> <qos> <filter>``, and with ``information`` and ``notice``
every connect (``New client connected from <address> as <client id> (p2, c<clean>, k<s>…).``)
and disconnect (``Client <client id> disconnected.``, ``… closed its connection.``, …).
``Interest`` keeps each client's filters from those lines, as ``edge.broker.mosquitto`` relays
the log, so that the daemon in the same process (``edge run``) solves the rig only while
someone would get it, as it does inside the amqtt broker (``EmbeddedBroker.wanted``).

It errs on the side of wanting: a filter is forgotten only when its client starts a clean
session or disconnects from a clean one (Mosquitto's line for an unsubscription cannot be
told from a subscription's, so ``log_type unsubscribe`` is not asked for: the filter stays
until the client goes; a persistent session keeps its filters while away, as Mosquitto does),
and a subscription line it cannot attribute to a
connected client makes every topic wanted from then on. Filters are matched as MQTT does
(``users.matches``); the readers' ACLs are not applied.
"""

from __future__ import annotations

import re

from edge import users

_CONNECTED = re.compile(r"New client connected from \S+ as (.+?) \(p\d+, c([01]), k\d+")
_GONE = re.compile(r"Client (.+?) (?:disconnected|closed its connection|has exceeded timeout)"
                   r"|Socket error on client (.+), disconnecting\.$")
_SUBSCRIPTION = re.compile(r"(.+) [012] (.+)")
# Mosquitto's other lines that might look like one
_OTHER = ("New ", "Client ", "Socket ", "Opening ", "mosquitto ", "Config ", "Denied ", "Warning",
          "Error", "Notice", "Saving ", "Outgoing ", "Bridge ", "Expiring ")


class Interest:
    """The filters of Mosquitto's clients, fed one log line at a time (``feed``, on the broker's
    event loop) and asked from another thread (``wants``): the filters are swapped as one
    tuple, never changed in place."""

    def __init__(self) -> None:
        self.subs: dict[str, set[str]] = {}
        self.persistent: set[str] = set()
        self.unsure = False  # a subscription of a client it did not see connect
        self.filters: tuple[str, ...] = ()
        self._cache: dict[str, tuple[tuple[str, ...], bool]] = {}

    def feed(self, line: str) -> None:
        """One line of Mosquitto's log (its ``<timestamp>: `` prefix included)."""
        text = line.rstrip("\r\n").partition(": ")[2]
        if m := _CONNECTED.match(text):
            client = m.group(1)
            if m.group(2) == "1":  # a clean session starts with no subscriptions
                self.persistent.discard(client)
                self._drop(client)
            else:
                self.persistent.add(client)
            self.subs.setdefault(client, set())
        elif m := _GONE.match(text):
            client = m.group(1) or m.group(2)
            if client not in self.persistent:
                self._drop(client)
        elif _SUBSCRIPTION.fullmatch(text):
            # "<id> <qos> <filter>": the longest connected id that the line starts with
            client = max((c for c in self.subs if text.startswith(c + " ")
                          and text[len(c) + 1:len(c) + 3] in ("0 ", "1 ", "2 ")),
                         key=len, default=None)
            if client is None:
                self.unsure = self.unsure or not text.startswith(_OTHER)
                return
            self.subs[client].add(text[len(client) + 3:])
            self._changed()

    def _drop(self, client: str) -> None:
        if self.subs.pop(client, None):
            self._changed()

    def _changed(self) -> None:
        self.filters = tuple(sorted({f for fs in self.subs.values() for f in fs}))

    def wants(self, topic: str) -> bool:
        """Whether any client's filter matches ``topic`` (True when unsure)."""
        if self.unsure:
            return True
        filters = self.filters  # one snapshot: feed swaps it whole
        hit = self._cache.get(topic)
        if hit is not None and hit[0] is filters:
            return hit[1]
        found = any(users.matches(f, topic) for f in filters)
        self._cache[topic] = (filters, found)
        return found
