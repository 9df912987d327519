"""``edge run`` in one process: the broker on the main thread's event loop, the correction
daemon on a thread of its own, talking MQTT to that broker over loopback as it would to any.

One interpreter instead of three (a supervisor, the broker, the daemon) holds Python, the
config and logging once, and nothing waits on a supervisor: measured by ``scripts/bench-live``
(docs/performance.md). The daemon thread is restarted after a capped, jittered delay if it ever
fails; the broker failing ends the process with its exit code (the caller restarts it, as systemd
does the separate services on the appliance image). SIGINT/SIGTERM stop both: the daemon first,
so it can still publish its offline status, then the broker.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path

from edge import accounts, broker, config, daemon, service
from edge.retry import Backoff

log = logging.getLogger("edge.run")

STOP_WAIT = 5.0  # s for the daemon thread to finish after a stop


@dataclass
class DaemonThread:
    """The correction daemon on its own thread, restarted when it fails."""

    cfg: config.Config
    path: Path | None
    stop: threading.Event = field(default_factory=threading.Event)
    current: daemon.Daemon | None = None
    thread: threading.Thread | None = None
    backoff: Backoff = field(default_factory=lambda: Backoff(0.5, 5.0))

    def start(self) -> None:
        self.thread = threading.Thread(target=self._serve, name="edge-correct", daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stop.is_set():
            self.current = daemon.Daemon(self.cfg, self.path)
            if self.stop.is_set():
                return
            try:
                self.current.run()
            except Exception:  # a daemon bug must not take the broker down with it
                log.exception("the correction daemon failed; restarting it")
                self.stop.wait(self.backoff.next())
            else:
                return

    def shutdown(self) -> None:
        self.stop.set()
        if self.current is not None:
            self.current.stop()
        if self.thread is not None:
            self.thread.join(STOP_WAIT)
            if self.thread.is_alive():
                log.error("the correction daemon did not stop within %.0f s", STOP_WAIT)


def run(cfg: config.Config, config_path: Path | None) -> int:
    """Serve the broker and the daemon until SIGTERM/SIGINT; the broker's exit code.

    ``cfg`` is the appliance's config; the daemon connects to the broker's own port on
    loopback with edge's daemon account (``accounts.ensure`` has made it)."""
    b = cfg.broker
    local = "127.0.0.1" if b.host in ("0.0.0.0", "::", "") else b.host
    dcfg = accounts.daemon_config(config.with_overrides(cfg, {"mqtt.host": local,
                                                             "mqtt.port": b.port}))
    worker = DaemonThread(dcfg, config_path)

    def ready() -> None:
        service.ready()
        worker.start()

    try:
        return broker.serve(cfg, on_ready=ready, on_stop=worker.shutdown)
    finally:
        worker.shutdown()  # the broker failed to start, or ended by itself
