"""The MQTT broker: embedded amqtt with edge's connection guard, or Mosquitto as a child process.

``serve(cfg, on_ready)`` is ``edge broker``: it blocks until SIGTERM/SIGINT and returns the exit
code; ``async with running(cfg) as b:`` is the same broker as a lifetime (listening on entry).
Both backends are built from the one ``[broker]`` section and the one users file.

The package, one idea a module; the two backends never import each other:

- ``common``: what both share (the ``[broker]`` checks, the users file read at start, the
  ``edge/broker`` report, ``Running``);
- ``guard``: amqtt's connection guard (drop rules, MQTT framing, the reader and writer wrappers),
  which makes amqtt 0.12 fit to face a network (shared/notes/brokers.md);
- ``amqtt``: the embedded broker, accounts and topic rules checked in its hooks;
- ``mosquitto``: Mosquitto with a generated ``password_file`` and ``acl_file``, its log relayed
  and its refusals counted, and a small client publishing ``edge/broker`` there too.

Raw MQTT packets are built in ``edge.wire`` only.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import importlib.util
import logging
import signal
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any, TypeVar

from edge import config, discovery, service
from edge.broker.amqtt import PLUGINS, _amqtt, amqtt_config
from edge.broker.common import (
    CLOSE_GRACE,
    REPORT_TOPIC,
    SYS_CLIENTS,
    Running,
    _log_crash,
    check_tls,
    report,
)
from edge.broker.guard import Framer, breach_kind, drop_reason
from edge.broker.mosquitto import MosquittoFiles, _mosquitto, mosquitto_breach, mosquitto_conf

log = logging.getLogger("edge.broker")

T = TypeVar("T")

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


def _advertise(cfg: config.Config) -> contextlib.AbstractContextManager[Any]:
    """DNS-SD while the broker runs (edge.discovery); not for a loopback-only broker, which
    nobody else could reach (the test suite's, say)."""
    if cfg.broker.host.startswith("127.") or cfg.broker.host in ("::1", "localhost"):
        return contextlib.nullcontext()
    return discovery.advertise(cfg)


async def _serve(cfg: config.Config, on_ready: Callable[[], object] | None,
                 on_stop: Callable[[], object] | None = None,
                 on_running: Callable[[Running], object] | None = None) -> int:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)  # signals only set the event
    with _advertise(cfg):
        async with running(cfg, http=True) as b:
            log.info("broker %s listening on %s port %d%s%s", b.backend, b.host, b.port,
                     f", WebSockets port {b.ws_port}" if b.ws_port else "",
                     f", TLS port {b.tls_port}" if b.tls_port else "")
            # WATCHDOG=1 from this loop while it turns (and Mosquitto, if that, still runs)
            beat = asyncio.create_task(service.heartbeat(alive=lambda: not b.exited.done()),
                                       name="edge-broker-heartbeat")
            beat.add_done_callback(_log_crash)
            if on_running is not None:
                on_running(b)
            if on_ready is not None:
                on_ready()
            stopped: asyncio.Future[Any] = asyncio.ensure_future(stop.wait())
            await asyncio.wait([stopped, b.exited], return_when=asyncio.FIRST_COMPLETED)
            stopped.cancel()
            code = 0 if stop.is_set() else b.exited.result()
            service.stopping()
            if on_stop is not None:  # on a thread: the broker keeps serving while it runs
                await loop.run_in_executor(None, on_stop)
            beat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await beat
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


def serve(cfg: config.Config, on_ready: Callable[[], object] | None = None,
          on_stop: Callable[[], object] | None = None,
          on_running: Callable[[Running], object] | None = None) -> int:
    """``edge broker``: run until SIGTERM/SIGINT; the exit code (0 after a signal).

    ``on_ready()`` is called once every listener accepts connections (systemd's READY=1);
    ``on_stop()``, on a worker thread, after the stop and before the listeners close;
    ``on_running(b)``, on the loop, with the listening broker before ``on_ready``.
    Raises EdgeError when the broker cannot start.
    """
    return _run(_serve(cfg, on_ready, on_stop, on_running))


__all__ = ["PLUGINS", "REPORT_TOPIC", "SYS_CLIENTS", "Framer", "MosquittoFiles", "Running",
           "amqtt_config", "breach_kind", "check_tls", "connect_packet", "drop_reason",
           "mosquitto_breach", "mosquitto_conf", "report", "running", "serve"]
