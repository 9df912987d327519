"""amqtt's broadcast with one PUBLISH for every QoS 0 copy to a TCP client (amqtt 0.12).

amqtt delivers each copy of a message as a task of its own: a new application message, a
PUBLISH built and encoded for that one subscriber, a write lock, a drain, a keep-alive timer
and a plugin event — most of the broker's CPU under edge's load (20 subscribers of a 60 Hz
stream: docs/performance.md). A copy that goes at QoS 0 to a connected TCP (or TLS) client
needs none of it: ``broadcast`` encodes the PUBLISH once per message and writes those bytes to
each such client's socket at once, in one ``write`` (so it cannot land inside another packet,
which amqtt also writes in one call). Everything else — QoS 1 and 2, WebSocket clients (whose
writer sends on ``drain``), sessions not connected — goes amqtt's own way: the loop below is
0.12's ``Broker._run_broadcast``. Every write still goes through the connection's guarded
writer, so the guard sees it and drops a client whose buffer stays full, as before.

Only the order between a QoS 0 copy and an earlier copy of another QoS still queued for the same
client can change (MQTT orders messages per topic and QoS).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from typing import Any

from amqtt.adapters import StreamWriterAdapter
from amqtt.contexts import Action

from edge import wire
from edge.broker.guard import _GuardedWriter


async def broadcast(broker: Any, message: dict[str, Any], running: deque[Any]) -> None:
    """Deliver one message of ``broker``'s broadcast queue to its subscribers."""
    topic, data, forced = message["topic"], message["data"], message.get("qos")
    packet: bytes | None = None
    for k_filter, subscriptions in broker._subscriptions.items():
        if not broker._matches(topic, k_filter):
            continue
        for session, sub_qos in subscriptions:
            qos = sub_qos if forced is None else forced
            connected = session.transitions.state == "connected"
            if qos == 0 and connected:
                handler = broker._get_handler(session)
                writer = handler.writer if handler is not None else None
                if isinstance(writer, _GuardedWriter) and isinstance(writer.inner,
                                                                     StreamWriterAdapter):
                    if packet is None:  # RECEIVE is never refused in edge (_topic_filtering)
                        packet = wire.publish(topic, bytes(data))
                    with contextlib.suppress(OSError, RuntimeError):  # closing: its own
                        writer.write(packet)  # read loop ends the session
                    continue
            # amqtt 0.12's own way
            if not await broker._topic_filtering(session, topic=topic, action=Action.RECEIVE):
                continue
            if (not connected and not session.clean_session and qos in (1, 2)
                    and not session.is_anonymous):
                await broker._retain_broadcast_message(message, qos, session)
                continue
            if not connected:
                continue
            handler = broker._get_handler(session)
            if handler:
                running.append(asyncio.ensure_future(
                    handler.mqtt_publish(topic, data, qos, retain=False)))
