"""The MQTT broker: embedded amqtt with edge's connection guard, or Mosquitto as a child process.

``serve(cfg, on_ready)`` is ``edge broker``: it blocks until SIGTERM/SIGINT and returns the exit
code; ``async with running(cfg) as b:`` is the same broker as a lifetime (listening on entry).
Both backends are built from the one ``[broker]`` section.

amqtt 0.12 as shipped must not face a network (shared/notes/brokers.md): a subscriber that stops
reading leaks memory without bound (amqtt #308), keep-alive is not enforced, a PUBLISH of any
size is buffered, a connection that never sends CONNECT is kept forever and ``max_connections``
queues clients instead of refusing them. ``_GuardedBroker`` fixes these at the connection, where
a plugin cannot reach (plugins see a client only after its CONNECT, and only through a task per
packet): every connection's reader is wrapped to stamp the time of each read and to follow the
MQTT framing, so an oversize packet is refused from its header, before its body is buffered; one
task checks every connection a few times a second (``drop_reason``) and aborts the ones that
stalled, went silent or never sent CONNECT. Broker plugins (auth and topic ACLs, later) go in
``PLUGINS``.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import importlib.util
import logging
import os
import re
import signal
import socket
import struct
import tempfile
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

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
from amqtt.contexts import ListenerType
from amqtt.errors import BrokerError, MQTTError
from amqtt.mqtt.connack import IDENTIFIER_REJECTED, ConnackPacket
from websockets.exceptions import ConnectionClosed

from edge import config
from edge.errors import ConfigError, EdgeError

log = logging.getLogger("edge.broker")

T = TypeVar("T")

SHUTDOWN_TIMEOUT = 3.0  # s: amqtt's shutdown() can hang (notes); then every socket is aborted
READY_TIMEOUT = 10.0  # s: Mosquitto must listen this soon after it starts
STOP_TIMEOUT = 5.0  # s: Mosquitto gets this long after SIGTERM, then SIGKILL
CLOSE_GRACE = 2.0  # s: a closed connection's unsent data may flush this long, then it is aborted
TICK_MAX = 0.5  # s: the guard looks at every connection at least this often
KEEPALIVE_FACTOR = 1.5  # MQTT 3.1.1 §3.1.2.10: silent for 1.5 × keep-alive means gone

# Broker plugins by dotted path → their config. Anonymous clients are allowed for now; the auth
# and topic plugins replace and join this entry. amqtt loads its event logger, packet logger and
# $SYS plugins (a task per packet) whenever this dict is absent, so it is always passed.
PLUGINS: dict[str, dict[str, Any]] = {
    "amqtt.plugins.authentication.AnonymousAuthPlugin": {"allow_anonymous": True},
}


# ---- pure parts ------------------------------------------------------------------------------

def _bind(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def amqtt_config(b: config.Broker, plugins: dict[str, dict[str, Any]] | None = None
                 ) -> dict[str, Any]:
    """amqtt's BrokerConfig as a dict: the TCP (and WebSocket) listener and an explicit plugin set.

    ``max_connections`` is left to the guard: amqtt's own limit makes extra clients wait.
    """
    listeners: dict[str, Any] = {"default": {"type": "tcp", "bind": _bind(b.host, b.port)}}
    if b.ws_port:
        listeners["ws"] = {"type": "ws", "bind": _bind(b.host, b.ws_port)}
    return {"listeners": listeners, "timeout_disconnect_delay": 0,
            "plugins": dict(PLUGINS if plugins is None else plugins)}


_WORD = re.compile(r"^[^\s#]+$")


def mosquitto_conf(b: config.Broker) -> str:
    """mosquitto.conf (2.0) for the same ``[broker]`` settings as amqtt gets.

    ``max_packet_size`` counts 1 + the remaining length, as the guard does for amqtt (2.0.11
    does not apply it to WebSockets). ``max_connections`` is per listener there, and only
    approximate: the count drifts below zero as clients leave (Mosquitto #1460) and WebSocket
    listeners ignore it (#3455). The WebSocket listener also ignores the bind address (#3045).
    """
    if not _WORD.match(b.host):
        raise ConfigError(f"broker.host = {b.host!r}: expected an address or host name")
    lines = [
        "# Written by edge from its [broker] settings on every start; edit edge.toml instead.",
        "per_listener_settings false",
        "allow_anonymous true",
        "persistence false",
        "set_tcp_nodelay true",
        f"max_keepalive {b.keepalive_max}",
        "max_queued_messages 100",  # a slow consumer loses QoS 0 frames instead of growing memory
        f"max_packet_size {b.max_message_bytes}",
        "log_dest stderr",
        "log_type error",
        "log_type warning",
        "log_type notice",
        "log_type information",
        "log_timestamp_format %Y-%m-%dT%H:%M:%S",
        "",
        f"listener {b.port} {b.host}",
        f"max_connections {b.max_connections}",
    ]
    if b.ws_port:
        lines += ["", f"listener {b.ws_port} {b.host}", "protocol websockets",
                  f"max_connections {b.max_connections}"]
    return "\n".join(lines) + "\n"


def drop_reason(*, now: float, opened: float, last_read: float, keep_alive: int | None,
                stalled_since: float | None, connect_timeout: float,
                stall_seconds: float) -> str | None:
    """Why the guard must drop a connection now, or None to keep it (times in s, one clock).

    ``keep_alive`` is None until the CONNECT was accepted, 0 for none; ``stalled_since`` is when
    its send buffer was first seen above the high-water mark in the current run of such checks.
    """
    if keep_alive is None:
        if now - opened > connect_timeout:
            return f"no CONNECT within {connect_timeout:g} s"
        return None
    if stalled_since is not None and now - stalled_since >= stall_seconds:
        return f"not reading: send buffer full for {now - stalled_since:.1f} s"
    # MQTT 3.1.1 §3.1.2.10: drop after 1.5 × keep-alive without a packet from the client
    if keep_alive and now - last_read > KEEPALIVE_FACTOR * keep_alive:
        return f"silent for {now - last_read:.1f} s (keep-alive {keep_alive} s)"
    return None


class Framer:
    """Follows MQTT packet boundaries in the bytes read from a client, to size each packet early.

    Fixed header (MQTT 3.1.1 §2.2): one type byte, then the remaining length in 1–4 bytes, 7 bits
    each, least significant first, bit 7 set on all but the last. A packet's size is counted as
    Mosquitto's ``max_packet_size`` counts it: 1 + remaining length.
    """

    __slots__ = ("body", "length", "limit", "scale")

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.body = 0  # bytes of the current packet's body still to come
        self.scale = 0  # 0: a type byte comes next; else the weight of the next length byte
        self.length = 0

    def feed(self, data: bytes) -> str | None:
        """Account for ``data``; a reason to drop the client (oversize, malformed) or None."""
        n = len(data)
        if self.body >= n:  # inside a body: the common case, one comparison
            self.body -= n
            return None
        i = 0
        while i < n:
            if self.body:
                step = min(self.body, n - i)
                self.body -= step
                i += step
            elif not self.scale:
                self.scale, self.length = 1, 0  # the type byte
                i += 1
            else:
                byte = data[i]
                i += 1
                self.length += (byte & 0x7F) * self.scale  # L = Σ (bₖ & 0x7F)·128ᵏ
                if byte & 0x80:
                    self.scale *= 128
                    if self.scale > 128**3:
                        return "malformed packet length"
                    continue
                self.scale = 0
                if 1 + self.length > self.limit:
                    return f"packet of {1 + self.length} bytes > max_message_bytes {self.limit}"
                self.body = self.length
        return None


# ---- amqtt with the guard --------------------------------------------------------------------

class _Conn:
    """What the guard knows about one client connection."""

    __slots__ = ("client_id", "dropped", "framer", "high_water", "keep_alive", "last_read",
                 "opened", "peer", "stalled_since", "transport")

    def __init__(self, transport: asyncio.WriteTransport, limit: int) -> None:
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) else str(peer)
        self.opened = self.last_read = time.monotonic()
        self.framer = Framer(limit)
        self.high_water = transport.get_write_buffer_limits()[1]
        self.keep_alive: int | None = None
        self.client_id = ""
        self.stalled_since: float | None = None
        self.dropped: str | None = None

    def drop(self, reason: str, level: int = logging.WARNING) -> None:
        """Reset the connection: no flush, no wait, so a peer that never reads cannot hold it
        (SO_LINGER 0 also frees the kernel's send buffer at once instead of keeping an orphan)."""
        if self.dropped is None:
            self.dropped = reason
            log.log(level, "dropped client %s (%s): %s", self.client_id or "-", self.peer, reason)
            sock = self.transport.get_extra_info("socket")
            with contextlib.suppress(OSError, AttributeError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.transport.abort()


class _GuardedReader(ReaderAdapter):  # type: ignore[misc]  # amqtt is untyped here
    def __init__(self, inner: ReaderAdapter, conn: _Conn) -> None:
        self.inner, self.conn = inner, conn

    async def read(self, n: int = -1) -> bytes:
        conn = self.conn
        if conn.dropped is not None:
            return b""  # amqtt reads b"" as the end of the stream
        data: bytes = await self.inner.read(n)
        conn.last_read = time.monotonic()
        reason = conn.framer.feed(data)
        if reason is not None:
            conn.drop(reason)
            return b""
        return data

    def feed_eof(self) -> None:
        self.inner.feed_eof()


class _GuardedWriter(WriterAdapter):  # type: ignore[misc]
    """Writes nothing once the connection is dropped; a lost WebSocket reads as a reset."""

    def __init__(self, inner: WriterAdapter, conn: _Conn) -> None:
        self.inner, self.conn = inner, conn

    def write(self, data: bytes) -> None:
        if self.conn.dropped is None:
            self.inner.write(data)

    async def drain(self) -> None:
        if self.conn.dropped is None:
            try:
                await self.inner.drain()
            except ConnectionClosed as exc:  # amqtt handles resets quietly, not this
                raise ConnectionResetError(str(exc)) from None

    def get_peer_info(self) -> tuple[str, int] | None:
        peer: tuple[str, int] | None = self.inner.get_peer_info()
        return peer

    def get_ssl_info(self) -> Any:
        return self.inner.get_ssl_info()

    async def close(self) -> None:
        if self.conn.dropped is None:
            await self.inner.close()


class _GuardedBroker(_AmqttBroker):  # type: ignore[misc]
    """amqtt's Broker with every connection under the guard (amqtt 0.12 internals)."""

    def __init__(self, b: config.Broker, plugins: dict[str, dict[str, Any]] | None = None) -> None:
        super().__init__(amqtt_config(b, plugins))
        self.edge = b
        self.conns: set[_Conn] = set()
        self.refused = 0
        self._refused_logged = 0.0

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
        if len(self.conns) >= self.edge.max_connections:
            transport.abort()
            self.refused += 1
            if time.monotonic() - self._refused_logged > 10.0:
                self._refused_logged = time.monotonic()
                log.warning("refusing connections: broker.max_connections = %d reached "
                            "(%d refused so far)", self.edge.max_connections, self.refused)
            return
        conn = _Conn(transport, self.edge.max_message_bytes)
        self.conns.add(conn)
        try:
            await self._client_connected(listener_name, _GuardedReader(reader, conn),
                                         _GuardedWriter(writer, conn))
        except Exception as exc:  # amqtt lets some protocol errors escape; keep serving
            log.debug("connection %s ended: %r", conn.peer, exc)
        finally:
            self.conns.discard(conn)
            if not transport.is_closing():
                transport.close()
            asyncio.get_running_loop().call_later(CLOSE_GRACE, transport.abort)

    async def _initialize_client_session(self, reader: ReaderAdapter, writer: WriterAdapter,
                                         remote_address: str, remote_port: int) -> Any:
        handler, session = await super()._initialize_client_session(
            reader, writer, remote_address, remote_port)
        if isinstance(reader, _GuardedReader):
            conn = reader.conn
            conn.client_id = session.client_id or ""
            ka = session.keep_alive
            if not 0 < ka <= self.edge.keepalive_max:
                # MQTT 3.1.1 cannot tell a client to ping sooner: refuse it (later Mosquitto
                # releases do the same with max_keepalive) rather than drop it for being silent
                log.warning("refused client %s (%s): keep-alive %d s; broker.keepalive_max "
                            "allows 1..%d", conn.client_id, conn.peer, ka, self.edge.keepalive_max)
                await ConnackPacket.build(0, IDENTIFIER_REJECTED).to_stream(writer)
                await writer.close()
                raise MQTTError("keep-alive out of range")
            conn.keep_alive = ka
        return handler, session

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


# ---- lifetimes -------------------------------------------------------------------------------

@dataclass
class Running:
    """A listening broker: where it listens, and ``exited``, resolved with an exit code if the
    broker stops by itself (Mosquitto died); it never resolves for amqtt."""

    backend: str
    host: str
    port: int
    ws_port: int
    exited: asyncio.Future[int]

    @property
    def local_host(self) -> str:
        """The address a client on this machine connects to."""
        return {"0.0.0.0": "127.0.0.1", "": "127.0.0.1", "::": "::1"}.get(self.host, self.host)


def _quiet_amqtt() -> None:
    """amqtt and websockets log every connection at INFO: WARNING, unless a level was chosen."""
    for name in ("amqtt", "transitions", "websockets"):
        logger = logging.getLogger(name)
        if logger.level == logging.NOTSET:
            logger.setLevel(logging.WARNING)


@contextlib.asynccontextmanager
async def _amqtt(b: config.Broker) -> AsyncIterator[Running]:
    _quiet_amqtt()
    broker = _GuardedBroker(b)
    amqtt_log = logging.getLogger("amqtt.broker")
    amqtt_log.addFilter(_no_startup_trace)  # the EdgeError below says it in one line
    try:
        await broker.start()
    except BrokerError as exc:
        broker._abort_all()
        cause = exc.__cause__
        why = getattr(cause, "strerror", None) or cause or exc
        raise EdgeError(f"broker: cannot listen on {b.host} port {b.port}"
                        f"{f' / {b.ws_port}' if b.ws_port else ''}: {why}") from None
    finally:
        amqtt_log.removeFilter(_no_startup_trace)
    guard = asyncio.create_task(broker.guard(), name="edge-broker-guard")
    guard.add_done_callback(_log_crash)
    try:
        never: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        yield Running("amqtt", b.host, b.port, b.ws_port, never)
    finally:
        guard.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await guard
        await broker.stop()


def _no_startup_trace(record: logging.LogRecord) -> bool:
    return record.msg != "Broker startup failed"


def _log_crash(task: asyncio.Task[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("%s crashed", task.get_name(), exc_info=task.exception())


def _run_dir() -> tuple[Path, bool]:
    """systemd's RuntimeDirectory= when set, else a private temp dir (True: ours to remove)."""
    runtime = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if runtime and os.path.isdir(runtime):
        return Path(runtime), False
    return Path(tempfile.mkdtemp(prefix="edge-mosquitto-")), True


def _check_free(host: str, port: int) -> None:
    """EdgeError now if ``host:port`` cannot be bound: a listener of someone else's would
    otherwise answer the readiness probe for Mosquitto."""
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(
            host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
        with socket.socket(family, kind, proto) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(addr)
    except OSError as exc:
        raise EdgeError(f"broker: cannot listen on {host} port {port}: "
                        f"{exc.strerror or exc}") from None


async def _until_listening(host: str, ports: list[int], exited: asyncio.Future[int],
                           timeout: float) -> None:
    deadline = time.monotonic() + timeout
    pending = list(ports)
    while pending:
        if exited.done():
            raise EdgeError(f"mosquitto exited with code {exited.result()} before listening "
                            "(its log is above)")
        if time.monotonic() > deadline:
            raise EdgeError(f"mosquitto did not listen on {host} port {pending[0]} within "
                            f"{timeout:g} s")
        try:
            _, w = await asyncio.wait_for(asyncio.open_connection(host, pending[0]), 1.0)
        except (OSError, TimeoutError):
            await asyncio.sleep(0.05)
            continue
        w.close()
        pending.pop(0)
    await asyncio.sleep(0.05)  # a listener that failed after the probed ones exits at once
    if exited.done():
        raise EdgeError(f"mosquitto exited with code {exited.result()} after starting "
                        "(its log is above)")


@contextlib.asynccontextmanager
async def _mosquitto(b: config.Broker) -> AsyncIterator[Running]:
    conf = mosquitto_conf(b)
    _check_free(b.host, b.port)
    if b.ws_port:
        _check_free("0.0.0.0", b.ws_port)  # Mosquitto 2.0.11 binds it on every interface
    run_dir, owned = _run_dir()
    path = run_dir / "mosquitto.conf"
    path.write_text(conf)
    path.chmod(0o600)
    loop = asyncio.get_running_loop()
    try:
        proc = await asyncio.create_subprocess_exec(b.mosquitto_bin, "-c", str(path),
                                                    stdin=asyncio.subprocess.DEVNULL)
    except OSError as exc:
        _remove(path, run_dir, owned)
        raise EdgeError(f"broker.mosquitto_bin = {b.mosquitto_bin!r}: cannot run it "
                        f"({exc.strerror or exc}); install the mosquitto package") from None
    exited: asyncio.Future[int] = loop.create_future()
    stopping = False

    async def watch() -> None:
        code = await proc.wait()
        if not stopping and not exited.done():
            log.error("mosquitto exited with code %d", code)
            exited.set_result(code or 1)

    watcher = asyncio.create_task(watch(), name="edge-mosquitto-watch")
    running = Running("mosquitto", b.host, b.port, b.ws_port, exited)
    try:
        await _until_listening(running.local_host, [p for p in (b.port, b.ws_port) if p],
                               exited, READY_TIMEOUT)
        yield running
    finally:
        stopping = True
        if proc.returncode is None:
            proc.terminate()  # Mosquitto exits 0 on SIGTERM
            try:
                await asyncio.wait_for(proc.wait(), STOP_TIMEOUT)
            except TimeoutError:
                log.error("mosquitto did not stop within %g s; killing it", STOP_TIMEOUT)
                proc.kill()
                await proc.wait()
        await watcher
        _remove(path, run_dir, owned)


def _remove(path: Path, run_dir: Path, owned: bool) -> None:
    with contextlib.suppress(OSError):
        path.unlink()
        if owned:
            run_dir.rmdir()


async def _http(stack: contextlib.AsyncExitStack, cfg: config.Config) -> None:
    """Start the viewer's HTTP listener (edge.http) on this loop, when that module exists."""
    if not cfg.http.enabled:
        return
    if importlib.util.find_spec("edge.http") is None:
        log.info("http: edge.http is not installed; not serving the viewer")
        return
    viewer: Any = importlib.import_module("edge.http")
    server = await viewer.serve(cfg.http, cfg.broker.ws_port)
    if server is not None:
        stack.push_async_callback(_close_server, server)


async def _close_server(server: asyncio.AbstractServer) -> None:
    server.close()
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(server.wait_closed(), CLOSE_GRACE)


_BACKENDS: dict[str, Callable[[config.Broker], contextlib.AbstractAsyncContextManager[Running]]]
_BACKENDS = {"amqtt": _amqtt, "mosquitto": _mosquitto}


@contextlib.asynccontextmanager
async def running(cfg: config.Config, *, http: bool = False) -> AsyncIterator[Running]:
    """The broker of ``cfg.broker.backend``, listening on entry, stopped (bounded) on exit.

    With ``http`` the viewer's HTTP listener runs on the same loop when ``http.enabled``.
    Raises EdgeError when a port cannot be bound or Mosquitto cannot start.
    """
    async with contextlib.AsyncExitStack() as stack:
        b = await stack.enter_async_context(_BACKENDS[cfg.broker.backend](cfg.broker))
        if http:
            await _http(stack, cfg)
        yield b


async def _serve(cfg: config.Config, on_ready: Callable[[], object] | None) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)  # signals only set the event
    async with running(cfg, http=True) as b:
        log.info("broker %s listening on %s port %d%s", b.backend, b.host, b.port,
                 f", WebSockets port {b.ws_port}" if b.ws_port else "")
        if on_ready is not None:
            on_ready()
        stopped: asyncio.Future[Any] = asyncio.ensure_future(stop.wait())
        await asyncio.wait([stopped, b.exited], return_when=asyncio.FIRST_COMPLETED)
        stopped.cancel()
        code = 0 if stop.is_set() else b.exited.result()
        log.info("broker stopping")
    return code


def _run(coro: Coroutine[Any, Any, T]) -> T:
    """Run on uvloop when it is installed (5–14 % less amqtt CPU, measured), else asyncio."""
    try:
        uvloop: Any = importlib.import_module("uvloop")
    except ImportError:
        return asyncio.run(coro)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(coro)


def serve(cfg: config.Config, on_ready: Callable[[], object] | None = None) -> int:
    """``edge broker``: run until SIGTERM/SIGINT; the exit code (0 after a signal).

    ``on_ready()`` is called once every listener accepts connections (systemd's READY=1).
    Raises EdgeError when the broker cannot start.
    """
    return _run(_serve(cfg, on_ready))


__all__ = ["PLUGINS", "Framer", "Running", "amqtt_config", "drop_reason", "mosquitto_conf",
           "running", "serve"]
