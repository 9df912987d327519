"""The embedded amqtt broker, every connection under edge's guard (``edge.broker.guard``).

Accounts and topic rules (``edge.users``; docs/security.md) are hooks in the same subclass, not
amqtt plugins: the client is authenticated before amqtt touches any session (PBKDF2 off the
event loop), its will topic is checked as a publish, a SUBSCRIBE is checked once per filter and
a PUBLISH once per received message (cached per connection) — never per delivered copy, which is
what makes amqtt's stock topic plugin cost half its throughput. The reader also paces each
client's PUBLISH packets (``broker.max_publish_rate``, a token bucket: past it the socket is
simply not read, so TCP pushes back) and the listener refuses more than
``broker.max_connections_per_address`` from one address. Every refusal is counted
(``edge.limits.Breaches``) and published, retained, on ``edge/broker`` with the number of
clients, which amqtt also gives as ``$SYS/broker/clients/connected``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import AsyncIterator, Callable
from functools import partial
from typing import Any

import websockets
from amqtt.adapters import (
    ReaderAdapter,
    StreamReaderAdapter,
    StreamWriterAdapter,
    WebSocketsReader,
    WebSocketsWriter,
    WriterAdapter,
)
from amqtt.broker import Broker as _AmqttBroker
from amqtt.contexts import Action, ListenerType
from amqtt.errors import BrokerError, MQTTError
from amqtt.mqtt.connack import (
    BAD_USERNAME_PASSWORD,
    IDENTIFIER_REJECTED,
    NOT_AUTHORIZED,
    ConnackPacket,
)
from amqtt.mqtt.protocol.broker_handler import BrokerProtocolHandler
from amqtt.utils import gen_client_id

from edge import config, limits, users
from edge.broker.common import (
    CLOSE_GRACE,
    REPORT_CHECK,
    REPORT_EVERY,
    REPORT_TOPIC,
    SYS_CLIENTS,
    Running,
    _access,
    _bind,
    _check_tls_files,
    _log_crash,
    _ports,
    check_tls,
    report,
)
from edge.broker.fanout import broadcast
from edge.broker.guard import _Conn, _GuardedReader, _GuardedWriter, drop_reason
from edge.errors import EdgeError

log = logging.getLogger("edge.broker")

SHUTDOWN_TIMEOUT = 3.0  # s: amqtt's shutdown() can hang (notes); then every socket is aborted
TICK_MAX = 0.5  # s: the guard looks at every connection at least this often
USER_KEY = "edge.user"  # Session.attributes: the edge.users.User, None for anonymous
CONN_KEY = "edge.conn"

# Broker plugins by dotted path → their config. edge's own amqtt broker authenticates and checks
# topics in _GuardedBroker and never asks the plugins; the entry is what plain amqtt (the
# benchmark's reference) needs to accept anyone. amqtt loads its event logger, packet logger and
# $SYS plugins (a task per packet) whenever this dict is absent, so it is always passed.
PLUGINS: dict[str, dict[str, Any]] = {
    "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True},
}

def amqtt_config(b: config.Broker, plugins: dict[str, dict[str, Any]] | None = None
                 ) -> dict[str, Any]:
    """amqtt's BrokerConfig as a dict: the TCP (and WebSocket) listener and an explicit plugin set.

    ``max_connections`` is left to the guard: amqtt's own limit makes extra clients wait.
    """
    listeners: dict[str, Any] = {"default": {"type": "tcp", "bind": _bind(b.host, b.port)}}
    if b.ws_port:
        listeners["ws"] = {"type": "ws", "bind": _bind(b.host, b.ws_port)}
    if b.tls_port:
        check_tls(b)
        listeners["tls"] = {"type": "tcp", "bind": _bind(b.host, b.tls_port), "ssl": True,
                            "certfile": b.tls_cert, "keyfile": b.tls_key}
    return {"listeners": listeners, "timeout_disconnect_delay": 0,
            "plugins": dict(PLUGINS if plugins is None else plugins)}

class _GuardedBroker(_AmqttBroker):  # type: ignore[misc]
    """amqtt's Broker with every connection under the guard (amqtt 0.12 internals)."""

    def __init__(self, b: config.Broker, plugins: dict[str, dict[str, Any]] | None = None,
                 access: users.Access | None = None) -> None:
        super().__init__(amqtt_config(b, plugins))
        self.edge = b
        self.access = access or users.Access(None)
        self.conns: set[_Conn] = set()
        self.per_address: dict[str, int] = {}
        self.breaches = limits.Breaches(log)
        self.started = time.monotonic()
        self.refused = 0
        # sees every message the broker is about to deliver: edge run's in-process daemon
        self.tap: Callable[[str, bytes | bytearray], None] | None = None

    @property
    def clients(self) -> int:
        """Clients whose CONNECT was accepted and that are still connected."""
        return sum(1 for c in self.conns if c.accepted and c.dropped is None)

    # connections: wrap, track, refuse past max_connections, always release the socket
    async def stream_connected(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                               listener_name: str) -> None:
        await self._guarded(listener_name, writer.transport,
                            StreamReaderAdapter(reader), StreamWriterAdapter(writer))

    async def ws_connected(self, websocket: Any, listener_name: str) -> None:
        await self._guarded(listener_name, websocket.transport,
                            WebSocketsReader(websocket), WebSocketsWriter(websocket))

    async def _guarded(self, listener_name: str, transport: asyncio.WriteTransport,
                       reader: ReaderAdapter, writer: WriterAdapter) -> None:
        b = self.edge
        conn = _Conn(transport, b.max_message_bytes, self.breaches, b.max_publish_rate,
                     b.publish_burst)
        refusal = None
        if len(self.conns) >= b.max_connections:
            self.refused += 1
            refusal = ("max_connections", f"refused ({conn.peer}): broker.max_connections = "
                       f"{b.max_connections} reached")
        elif (not limits.exempt(conn.host)
              and self.per_address.get(conn.host, 0) >= b.max_connections_per_address):
            refusal = ("per_address", f"refused ({conn.peer}): "
                       f"broker.max_connections_per_address = {b.max_connections_per_address}")
        if refusal is not None:
            transport.abort()
            self.breaches.add(refusal[0], f"- ({conn.host})", refusal[1], time.monotonic())
            return
        self.conns.add(conn)
        self.per_address[conn.host] = self.per_address.get(conn.host, 0) + 1
        try:
            await self._client_connected(listener_name, _GuardedReader(reader, conn),
                                         _GuardedWriter(writer, conn))
        except Exception as exc:  # amqtt lets some protocol errors escape; keep serving
            log.debug("connection %s ended: %r", conn.peer, exc)
        finally:
            self.conns.discard(conn)
            left = self.per_address.pop(conn.host, 1) - 1
            if left > 0:
                self.per_address[conn.host] = left
            if not transport.is_closing():
                transport.close()
            asyncio.get_running_loop().call_later(CLOSE_GRACE, transport.abort)

    async def _refuse(self, writer: WriterAdapter, conn: _Conn | None, code: int, kind: str,
                      detail: str) -> None:
        """CONNACK ``code``, close, and count ``kind`` (MQTT 3.1.1 §3.2.2.3)."""
        who = conn.who if conn is not None else "-"
        self.breaches.add(kind, who, detail, time.monotonic())
        await ConnackPacket.build(0, code).to_stream(writer)
        await writer.close()
        raise MQTTError(detail)

    async def _initialize_client_session(self, reader: ReaderAdapter, writer: WriterAdapter,
                                         remote_address: str, remote_port: int) -> Any:
        """amqtt 0.12's, with the keep-alive, the account and the will checked before any
        session is touched: amqtt's own order lets an unauthenticated CONNECT take over (or,
        with a clean session, delete the subscriptions of) a client with the same id."""
        conn = reader.conn if isinstance(reader, _GuardedReader) else None
        try:
            handler, session = await BrokerProtocolHandler.init_from_connect(
                reader, writer, self.plugins_manager)
        except MQTTError:
            log.debug("invalid CONNECT from %s:%s", remote_address, remote_port)
            await writer.close()
            raise
        b = self.edge
        if conn is not None:
            conn.client_id = session.client_id or ""
        ka = session.keep_alive
        if not 0 < ka <= b.keepalive_max:
            # MQTT 3.1.1 cannot tell a client to ping sooner: refuse it (later Mosquitto
            # releases do the same with max_keepalive) rather than drop it for being silent
            await self._refuse(writer, conn, IDENTIFIER_REJECTED, "keepalive_refused",
                               f"refused: keep-alive {ka} s; broker.keepalive_max allows "
                               f"1..{b.keepalive_max}")
        user, refusal = await self._check_account(session)
        if refusal is not None:
            await self._refuse(writer, conn, refusal[0], refusal[1], refusal[2])
        if self._taken(session.client_id, user):
            await self._refuse(writer, conn, IDENTIFIER_REJECTED, "client_id_taken",
                               f"refused: client id {session.client_id!r} is another "
                               "account's session")
        if conn is not None:
            conn.keep_alive = ka
            conn.user = user
            if user is not None and user.role == "daemon":
                conn.bucket = None  # edge's own daemon republishes every sensor at 60 Hz
        # from here as amqtt 0.12's own _initialize_client_session
        if session.clean_session:
            if session.client_id:
                await self._delete_session(session.client_id)
            else:
                session.client_id = gen_client_id()
            session.parent = 0
        elif session.client_id in self._sessions:
            existing = self._sessions[session.client_id][0]
            for name in ("will_flag", "will_message", "will_topic", "will_qos", "keep_alive",
                         "username", "password"):
                setattr(existing, name, getattr(session, name))
            session = existing
            session.parent = 1
        else:
            session.parent = 0
        session.attributes[USER_KEY] = user
        session.attributes[CONN_KEY] = conn
        if conn is not None:
            conn.client_id = session.client_id or ""
        return handler, session

    def _taken(self, client_id: str | None, user: users.User | None) -> bool:
        """Whether ``client_id`` is held by another account: a session of an account (not an
        anonymous one: a squatter must not lock a sensor out) that is connected or persistent.
        A take-over by the same account, or of an anonymous session, is MQTT's usual one."""
        existing = self._sessions.get(client_id, (None, None))[0] if client_id else None
        if existing is None:
            return False
        owner = existing.attributes.get(USER_KEY)
        live = existing.transitions.is_connected() or not existing.clean_session
        return owner is not None and owner != user and bool(live)

    async def _check_account(self, session: Any
                             ) -> tuple[users.User | None, tuple[int, str, str] | None]:
        """(account, None) or (None, (CONNACK code, breach kind, detail))."""
        access = self.access
        if access.open:
            return None, None
        name = session.username
        # PBKDF2 takes ~10 ms: a thread, so other clients are served meanwhile
        user, why = await asyncio.get_running_loop().run_in_executor(
            None, access.check, name, session.password)
        if why == users.ANONYMOUS_REFUSED:
            return None, (NOT_AUTHORIZED, why, "refused: anonymous clients are not allowed "
                          "(broker.allow_anonymous = false)")
        if why is not None:
            return None, (BAD_USERNAME_PASSWORD, why,
                          f"refused: bad user name or password for {name!r}")
        if session.will_flag and not users.may_publish(user, session.will_topic or ""):
            return None, (NOT_AUTHORIZED, "will_denied",
                          f"refused: {name or 'anonymous'} may not publish its will topic "
                          f"{session.will_topic!r}")
        return user, None

    async def _authenticate(self, _session: Any, _listener: Any) -> bool:
        return True  # refused clients never get here (_initialize_client_session)

    async def _topic_filtering(self, session: Any, topic: str, action: Action) -> bool:
        """SUBSCRIBE: every topic the filter can match must be readable; PUBLISH: writable
        (cached per connection). RECEIVE, per delivered copy, is never checked: a subscription
        was allowed only if all it can deliver may be read."""
        if action is Action.RECEIVE or self.access.open:
            return True
        user = session.attributes.get(USER_KEY)
        conn: _Conn | None = session.attributes.get(CONN_KEY)
        if action is Action.PUBLISH:
            ok = conn.allowed.get(topic) if conn is not None else None
            if ok is None:
                ok = users.may_publish(user, topic)
                if conn is not None and len(conn.allowed) < 256:
                    conn.allowed[topic] = ok
            kind = "publish_denied"
        else:
            ok = users.may_subscribe(user, topic)
            kind = "subscribe_denied"
        if not ok:
            who = conn.who if conn is not None else str(session.client_id)
            self.breaches.add(kind, who, f"{user.name if user else 'anonymous'} may not "
                              f"{'publish on' if action is Action.PUBLISH else 'subscribe to'} "
                              f"{topic[:120]!r}", time.monotonic())
        return ok

    async def _create_server_instance(self, listener_name: str, listener_type: ListenerType,
                                      address: str | None, port: int, ssl_context: Any) -> Any:
        if listener_type != ListenerType.WS:
            return await super()._create_server_instance(listener_name, listener_type, address,
                                                         port, ssl_context)
        # The guard does keep-alive, so no WebSocket pings (paho answers them with unmasked
        # frames and is dropped); no per-message deflate (CPU per copy, for 1–2 KB frames); a
        # message may carry two full packets, the guard refuses bigger packets from their header.
        return await websockets.serve(
            partial(self.ws_connected, listener_name=listener_name), address, port,
            ssl=ssl_context, subprotocols=[websockets.Subprotocol("mqtt")],
            ping_interval=None, compression=None,
            max_size=max(2**20, 2 * self.edge.max_message_bytes))

    # the guard
    async def guard(self) -> None:
        """Check every connection a few times a second; runs until cancelled."""
        b = self.edge
        tick = min(TICK_MAX, b.stall_seconds / 4, b.connect_timeout / 4)
        while True:
            await asyncio.sleep(tick)
            now = time.monotonic()
            for conn in list(self.conns):
                if conn.dropped is not None:
                    continue
                if conn.transport.get_write_buffer_size() > conn.high_water:
                    conn.stalled_since = conn.stalled_since or now
                else:
                    conn.stalled_since = None
                reason = drop_reason(now=now, opened=conn.opened, last_read=conn.last_read,
                                     keep_alive=conn.keep_alive,
                                     stalled_since=conn.stalled_since,
                                     connect_timeout=b.connect_timeout,
                                     stall_seconds=b.stall_seconds)
                if reason is not None:
                    conn.drop(reason)

    async def _publish_retained_messages_for_subscription(self, subscription: tuple[str, int],
                                                          session: Any) -> None:
        """Retained messages for one of ``session``'s own subscriptions only. amqtt 0.12 calls
        this at every CONNECT for every filter *any* client holds, so a new client got the
        retained messages of others' subscriptions: of topics it never asked for, or may not
        read (edge/broker, say)."""
        holders = self._subscriptions.get(subscription[0], ())
        if any(s is session for s, _ in holders):
            await super()._publish_retained_messages_for_subscription(subscription, session)

    async def _broadcast_message(self, session: Any, topic: str | None,
                                 data: bytes | bytearray | None,
                                 force_qos: int | None = None) -> None:
        if self.tap is not None and topic is not None and data is not None:
            self.tap(topic, data)
        await super()._broadcast_message(session, topic, data, force_qos)

    async def _run_broadcast(self, running_tasks: Any) -> None:
        """One queued message to its subscribers; QoS 0 copies to TCP clients encoded once and
        written at once (``edge.broker.fanout``), the rest as amqtt does."""
        await broadcast(self, await self._broadcast_queue.get(), running_tasks)

    def wanted(self, topic: str) -> bool:
        """Whether any client subscribes to ``topic`` now (its filters, wildcards included):
        the in-process daemon skips work whose message nobody would get."""
        return any(holders and users.matches(filt, topic)
                   for filt, holders in self._subscriptions.items())

    def deliver(self, topic: str, data: bytes, qos: int | None = None) -> None:
        """Queue ``data`` for every subscriber of ``topic`` now, from this loop's thread: a
        publish from inside the broker's process, with no MQTT connection (the tap does not
        see it). ``qos`` forces the delivered QoS; None delivers at each subscription's."""
        broadcast: dict[str, Any] = {"session": None, "topic": topic, "data": data}
        if qos is not None:
            broadcast["qos"] = qos
        self._broadcast_queue.put_nowait(broadcast)  # amqtt 0.12's _broadcast_message, sync

    # edge/broker and $SYS/broker/clients/connected, retained
    async def _publish(self, topic: str, payload: bytes) -> None:
        await self.retain_message(None, topic, payload, 0)
        await self.internal_message_broadcast(topic, payload)

    async def reporter(self) -> None:
        """Publish the counters and the filters held when they change (checked every second)
        and every 10 s."""
        last: tuple[int, dict[str, int], tuple[str, ...]] | None = None
        due = 0.0
        while True:
            now = time.monotonic()
            filters = tuple(sorted(f for f, holders in self._subscriptions.items() if holders))
            state = (self.clients, self.breaches.snapshot(), filters)
            if state != last or now >= due:
                last, due = state, now + REPORT_EVERY
                doc = report("amqtt", state[0], state[1], self.access, self.started, filters)
                await self._publish(REPORT_TOPIC, json.dumps(doc).encode())
                await self._publish(SYS_CLIENTS, str(state[0]).encode())
            await asyncio.sleep(REPORT_CHECK)

    async def _handle_client_session(self, reader: ReaderAdapter, writer: WriterAdapter,
                                     client_session: Any, handler: Any, server: Any,
                                     listener_name: str) -> None:
        conn: _Conn | None = client_session.attributes.get(CONN_KEY)
        if conn is not None:
            conn.accepted = True  # _authenticate says yes: the CONNACK that follows is 0
        await super()._handle_client_session(reader, writer, client_session, handler, server,
                                             listener_name)

    async def stop(self) -> None:
        """amqtt's shutdown, bounded; clients that would block it are aborted first."""
        for conn in list(self.conns):
            low = conn.transport.get_write_buffer_limits()[0]
            if conn.keep_alive is None or conn.transport.get_write_buffer_size() > low:
                conn.drop("broker stopping", logging.DEBUG)
        try:
            await asyncio.wait_for(self.shutdown(), SHUTDOWN_TIMEOUT)
        except TimeoutError:
            log.warning("amqtt did not shut down within %g s; aborting %d connections",
                        SHUTDOWN_TIMEOUT, len(self.conns))
        except Exception:
            log.exception("amqtt shutdown failed; aborting %d connections", len(self.conns))
        self._abort_all()

    def _abort_all(self) -> None:
        for conn in list(self.conns):
            conn.drop("broker stopped", logging.DEBUG)
        for server in self._servers.values():
            if server.instance is not None:
                server.instance.close()

def _quiet_amqtt() -> None:
    """amqtt and websockets log every connection at INFO: WARNING, unless a level was chosen."""
    for name in ("amqtt", "transitions", "websockets"):
        logger = logging.getLogger(name)
        if logger.level == logging.NOTSET:
            logger.setLevel(logging.WARNING)
    amqtt_log = logging.getLogger("amqtt.broker")
    if _no_refusal_echo not in amqtt_log.filters:
        amqtt_log.addFilter(_no_refusal_echo)

@contextlib.asynccontextmanager
async def _amqtt(b: config.Broker) -> AsyncIterator[Running]:
    _quiet_amqtt()
    _check_tls_files(b)
    broker = _GuardedBroker(b, access=_access(b))
    amqtt_log = logging.getLogger("amqtt.broker")
    amqtt_log.addFilter(_no_startup_trace)  # the EdgeError below says it in one line
    try:
        await broker.start()
    except BrokerError as exc:
        broker._abort_all()
        cause = exc.__cause__
        why = getattr(cause, "strerror", None) or cause or exc
        raise EdgeError(f"broker: cannot listen on {b.host} port {b.port}{_ports(b)}: "
                        f"{why}") from None
    finally:
        amqtt_log.removeFilter(_no_startup_trace)
    tasks = [asyncio.create_task(broker.guard(), name="edge-broker-guard"),
             asyncio.create_task(broker.reporter(), name="edge-broker-report")]
    for task in tasks:
        task.add_done_callback(_log_crash)
    try:
        never: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        yield Running("amqtt", b.host, b.port, b.ws_port, never, b.tls_port, broker.breaches,
                      broker)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await broker.stop()


def _no_startup_trace(record: logging.LogRecord) -> bool:
    return record.msg != "Broker startup failed"


_AMQTT_NOISE = ("refused", "Remote info could not be retrieved", "No data to decode")


def _no_refusal_echo(record: logging.LogRecord) -> bool:
    """amqtt repeats each refusal edge.broker already counted and logged, and warns once per
    connection that closed before its CONNECT (hundreds in a scan): not those."""
    msg = str(record.msg)
    return not any(noise in msg for noise in _AMQTT_NOISE)
