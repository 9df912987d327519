"""``edge run --separate`` and ``edge demo``: the broker and the daemon as child processes,
kept alive.

Each part runs as its own process (``python -m edge broker`` / ``python -m edge correct``), as
systemd runs them on the appliance, so one can be killed or restarted without the other. A child
that exits unexpectedly is restarted after a capped, jittered delay; SIGINT/SIGTERM stop all.

This module needs nothing but the standard library (and ``edge.wire``, ``edge.retry``): ``edge
run --separate`` makes its accounts and children's command lines, then replaces itself with
``python -m edge.supervise SPEC`` (``exec_supervisor``), so the process that stays for hours
holds no click, numpy, paho or amqtt.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

from edge import wire
from edge.retry import Backoff

log = logging.getLogger("edge.run")


@dataclass
class Child:
    """A supervised child process."""

    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    backoff: Backoff = field(default_factory=lambda: Backoff(0.5, 5.0))
    restart_at: float = 0.0

    def start(self) -> None:
        # the children are not the service systemd watches: keep its notify socket from them
        env = {k: v for k, v in os.environ.items()
               if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")}
        self.proc = subprocess.Popen(self.argv, env=env)  # our own interpreter and arguments
        log.info("started %s (pid %d)", self.name, self.proc.pid)


def edge_argv(config_path: str | None, *args: str) -> list[str]:
    """The command line of an edge sub-command in this interpreter."""
    head = [sys.executable, "-m", "edge"]
    if config_path:
        head += ["--config", config_path]
    return head + list(args)


_CONNECT = wire.connect(b"edge-probe", keepalive=10)


def wait_port(host: str, port: int, timeout: float) -> bool:
    """True once an MQTT broker at ``host:port`` answers CONNECT, False after ``timeout`` s.

    A real MQTT handshake, not a bare TCP connect, so the broker logs no half-open client."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.5) as s:
                s.sendall(_CONNECT)
                if s.recv(4)[:1] == b"\x20":  # CONNACK
                    s.sendall(wire.DISCONNECT)
                    return True
        except OSError:
            pass
        time.sleep(0.1)
    return False


def supervise(children: list[Child], stop: threading.Event, probe: tuple[str, int]) -> int:
    """Start ``children`` in order (the first is the broker: wait for ``probe`` to listen),
    restart any that dies, and stop them all (SIGTERM, then SIGKILL after 5 s) on ``stop``."""
    host, port = probe
    children[0].start()
    if not wait_port(host, port, 15.0):
        log.error("the broker did not listen on %s:%d within 15 s", host, port)
        stop.set()
    for child in children[1:]:
        if not stop.is_set():
            child.start()
    while not stop.wait(0.2):
        for child in children:
            if child.proc is None or child.proc.poll() is None:
                continue
            now = time.monotonic()
            if child.restart_at == 0.0:
                child.restart_at = now + child.backoff.next()
                log.warning("%s exited with %s; restarting", child.name, child.proc.returncode)
            elif now >= child.restart_at:
                child.restart_at = 0.0
                child.start()
    for child in reversed(children):
        if child.proc is not None and child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
    code = 0
    for child in reversed(children):
        if child.proc is None:
            continue
        try:
            child.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            log.error("%s did not stop within 5 s; killing it", child.name)
            child.proc.kill()
            child.proc.wait()
        if child.proc.returncode not in (0, -signal.SIGTERM, 128 + signal.SIGTERM):
            code = 1
    return code


def lan_address() -> str:
    """This machine's name as clients on the network would use it (for printed commands)."""
    name = socket.gethostname()
    try:
        addr = socket.gethostbyname(name)
    except OSError:
        return "127.0.0.1"
    return "127.0.0.1" if addr.startswith("127.") else addr


def install_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM only set ``stop`` (from the main thread; elsewhere nothing to do)."""
    if threading.current_thread() is not threading.main_thread():
        return
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())




def exec_supervisor(children: list[Child], probe: tuple[str, int]) -> None:
    """Become ``python -m edge.supervise SPEC`` (same pid): supervise ``children``."""
    spec = {"children": [{"name": c.name, "argv": c.argv} for c in children],
            "probe": list(probe)}
    logging.shutdown()  # flush what the CLI logged
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, "-m", "edge.supervise", json.dumps(spec)])


def main(argv: list[str]) -> int:
    """``python -m edge.supervise SPEC``: the JSON of ``exec_supervisor``."""
    spec = json.loads(argv[1])
    logging.basicConfig(level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    children = [Child(str(c["name"]), [str(a) for a in c["argv"]]) for c in spec["children"]]
    stop = threading.Event()
    install_signals(stop)
    host, port = spec["probe"]
    return supervise(children, stop, (str(host), int(port)))


if __name__ == "__main__":
    sys.exit(main(sys.argv))
