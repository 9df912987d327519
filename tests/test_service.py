"""edge.service: sd_notify and journal protocols, and the real daemon and broker under a fake
service manager (an AF_UNIX datagram socket the test owns, passed as NOTIFY_SOCKET)."""

from __future__ import annotations

import importlib.util
import itertools
import logging
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import HOST, BrokerProcess, PahoClient, free_port, mqtt_handshake, start_broker

from edge import importers, service

ROOT = Path(__file__).resolve().parent.parent
DATA = Path(__file__).resolve().parent / "data"
HAVE_LIBSYSTEMD = importlib.util.find_spec("systemd") is not None
HAVE_DAEMON = importlib.util.find_spec("edge.daemon") is not None
HAVE_BROKER = importlib.util.find_spec("edge.broker") is not None


class Manager:
    """A fake service manager: receives sd_notify datagrams, stamped with the monotonic clock."""

    def __init__(self, address: str | None = None) -> None:
        self.dir = tempfile.mkdtemp(prefix="edge-sd-")  # short: AF_UNIX paths are ≤ 107 bytes
        self.path = address or os.path.join(self.dir, "notify")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def env_value(self) -> str:
        return "@" + self.path[1:] if self.path.startswith("\0") else self.path

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            with self._lock:
                self.messages.append((time.monotonic(), data.decode()))

    def lines(self, key: str) -> list[tuple[float, str]]:
        """Every ``KEY=value`` line received so far for ``key``, with its arrival time."""
        with self._lock:
            msgs = list(self.messages)
        return [(t, line[len(key) + 1:]) for t, m in msgs for line in m.split("\n")
                if line.startswith(key + "=")]

    def wait(self, key: str, timeout: float, count: int = 1) -> list[tuple[float, str]]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.lines(key)
            if len(got) >= count:
                return got
            time.sleep(0.02)
        return self.lines(key)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1)
        self.sock.close()
        if not self.path.startswith("\0"):
            os.unlink(self.path)
        os.rmdir(self.dir)


@pytest.fixture
def manager() -> Iterator[Manager]:
    m = Manager()
    yield m
    m.close()


def _env(m: Manager, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "INVOCATION_ID",
                        "JOURNAL_STREAM", service.STALL_AFTER_ENV, service.STALL_FOR_ENV)}
    env.update(NOTIFY_SOCKET=m.env_value, PYTHONUNBUFFERED="1", **extra)
    return env


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


# -- pure parts ------------------------------------------------------------------------------
def test_notify_address() -> None:
    assert service.notify_address(None) is None
    assert service.notify_address("") is None
    assert service.notify_address("/run/systemd/notify") == "/run/systemd/notify"
    assert service.notify_address("@edge") == "\0edge"
    assert service.notify_address("vsock:2:1234") is None


def test_watchdog_usec_follows_sd_watchdog_enabled() -> None:
    assert service.watchdog_usec({}, 42) is None
    assert service.watchdog_usec({"WATCHDOG_USEC": "2000000"}, 42) == 2_000_000
    assert service.watchdog_usec({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "42"}, 42) == 2e6
    assert service.watchdog_usec({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "7"}, 42) is None
    assert service.watchdog_usec({"WATCHDOG_USEC": "soon"}, 42) is None
    assert service.watchdog_usec({"WATCHDOG_USEC": "0"}, 42) is None


def test_one_line() -> None:
    assert service.one_line("2 sensors,\n 3 bodies\t ") == "2 sensors, 3 bodies"
    assert len(service.one_line("x" * 500)) == service.STATUS_MAX


def test_off_systemd_everything_is_a_cheap_no_op() -> None:
    sent: list[str] = []
    n = service.Notifier(environ={}, send=lambda m: sent.append(m) is None)
    assert not n.enabled
    assert n.interval is None
    t0 = time.perf_counter()
    for _ in range(100_000):
        n.watchdog()
    assert time.perf_counter() - t0 < 0.5  # ~0.1 µs a call: free in a 60 Hz loop
    n.ready()
    n.status("x")
    n.stopping()
    assert sent == []


def test_notifier_messages_over_a_real_socket(manager: Manager) -> None:
    n = service.Notifier(environ={"NOTIFY_SOCKET": manager.path})
    assert n.enabled
    assert n.interval is None
    n.ready("starting\nup")
    n.ready()  # once only
    n.status("1 sensors,  2 bodies\n")
    n.watchdog()  # no WATCHDOG_USEC: nothing
    n.stopping()
    n.stopping()
    msgs = manager.wait("STOPPING", 2.0)
    assert msgs
    with manager._lock:
        got = [m for _, m in manager.messages]
    assert got == ["READY=1\nSTATUS=starting up", "STATUS=1 sensors, 2 bodies", "STOPPING=1"]


def test_abstract_socket() -> None:
    m = Manager(address=f"\0edge-test-{os.getpid()}-{time.monotonic_ns()}")
    try:
        service.Notifier(environ={"NOTIFY_SOCKET": m.env_value}).status("abstract")
        assert m.wait("STATUS", 2.0)
        assert m.lines("STATUS")[0][1] == "abstract"
    finally:
        m.close()


def test_watchdog_is_rate_limited_to_half_the_interval() -> None:
    clock, sent = Clock(), []
    n = service.Notifier(environ={"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "1000000"},
                         send=lambda m: sent.append((clock.t, m)) is None, clock=clock)
    assert n.interval == 1.0
    for _ in range(250):  # 2.5 s of a 100 Hz loop
        n.watchdog()
        clock.t += 0.01
    times = [round(t - 100.0, 2) for t, m in sent if m == "WATCHDOG=1"]
    assert times == [0.0, 0.5, 1.0, 1.5, 2.0]


def test_watchdog_pid_of_another_process_means_off() -> None:
    n = service.Notifier(environ={"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000000",
                                  "WATCHDOG_PID": str(os.getpid() + 1)}, send=bool)
    assert n.interval is None


def test_fault_hook_stalls_the_calling_loop_once() -> None:
    clock, sent = Clock(), []
    env = {"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "200000",
           service.STALL_AFTER_ENV: "1", service.STALL_FOR_ENV: "0.3"}
    n = service.Notifier(environ=env, send=lambda m: sent.append(m) is None, clock=clock)
    n.watchdog()  # arms at t = 0
    clock.t += 0.9
    t0 = time.monotonic()
    n.watchdog()
    assert time.monotonic() - t0 < 0.1
    clock.t += 0.2
    n.watchdog()  # t = 1.1 ≥ 1: blocks
    assert time.monotonic() - t0 >= 0.3
    t1 = time.monotonic()
    clock.t += 0.2
    n.watchdog()  # once only
    assert time.monotonic() - t1 < 0.1
    assert sent == ["WATCHDOG=1"] * 4


def test_no_fault_hook_without_a_watchdog() -> None:
    n = service.Notifier(environ={"NOTIFY_SOCKET": "/x", service.STALL_AFTER_ENV: "0"},
                         send=bool)
    assert n.stall is None


_SCRIPT = """
import sys
if sys.argv[1] == "fallback":
    sys.modules["systemd"] = None  # as in a plain venv without python-systemd
from edge import service
print("libsystemd" if service._SD_DAEMON is not None else "socket", flush=True)
service.ready("up")
service.status("2 sensors, 3 bodies, in 30 Hz, out 60 Hz")
for _ in range(3):
    service.watchdog()
service.stopping()
"""


@pytest.mark.parametrize("backend", [
    pytest.param("libsystemd", marks=pytest.mark.skipif(
        not HAVE_LIBSYSTEMD, reason="python-systemd not installed (pip install systemd-python)")),
    "fallback",
])
def test_python_systemd_and_the_fallback_send_the_same(manager: Manager, backend: str) -> None:
    out = subprocess.run([sys.executable, "-c", _SCRIPT, backend], env=_env(
        manager, WATCHDOG_USEC="5000000"), capture_output=True, text=True, timeout=30, check=True)
    assert out.stdout.strip() == ("libsystemd" if backend == "libsystemd" else "socket")
    manager.wait("STOPPING", 2.0)
    with manager._lock:
        got = [m for _, m in manager.messages]
    assert got == ["READY=1\nSTATUS=up", "STATUS=2 sensors, 3 bodies, in 30 Hz, out 60 Hz",
                   "WATCHDOG=1", "STOPPING=1"]


# -- journal ---------------------------------------------------------------------------------
def decode_entry(data: bytes) -> dict[str, str]:
    """The journal's native protocol, decoded (the inverse of service.encode_entry)."""
    out, i = {}, 0
    while i < len(data):
        nl = data.index(b"\n", i)
        line = data[i:nl]
        if b"=" in line:
            key, _, value = line.partition(b"=")
            i = nl + 1
        else:
            key = line
            (size,) = struct.unpack("<Q", data[nl + 1:nl + 9])
            value = data[nl + 9:nl + 9 + size]
            assert data[nl + 9 + size:nl + 10 + size] == b"\n"
            i = nl + 10 + size
        out[key.decode()] = value.decode()
    return out


def test_journal_entry_carries_structured_fields() -> None:
    d = tempfile.mkdtemp(prefix="edge-j-")
    path = os.path.join(d, "journal")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    try:
        handler = service.JournalHandler("edge-correct", address=path)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger = logging.getLogger("edge.test.journal")
        logger.propagate = False
        logger.addHandler(handler)
        logger.warning("dropped late frame from %s", "k1",
                       extra={"sensor": "k1", "body": 3, "reason": "late"})
        logger.error("two\nlines")
        first, second = decode_entry(sock.recv(65536)), decode_entry(sock.recv(65536))
        logger.removeHandler(handler)
        handler.close()
    finally:
        sock.close()
        os.unlink(path)
        os.rmdir(d)
    assert first["MESSAGE"] == "dropped late frame from k1"
    assert first["PRIORITY"] == "4"
    assert first["SYSLOG_IDENTIFIER"] == "edge-correct"
    assert first["LOGGER"] == "edge.test.journal"
    assert (first["SENSOR"], first["BODY"], first["REASON"]) == ("k1", "3", "late")
    assert first["CODE_FUNC"] == "test_journal_entry_carries_structured_fields"
    assert second["MESSAGE"] == "two\nlines"
    assert second["PRIORITY"] == "3"


def test_under_systemd_detection() -> None:
    assert service.under_systemd({"INVOCATION_ID": "0123abcd"})
    assert not service.under_systemd({})
    st = os.fstat(sys.stderr.fileno())
    assert service.under_systemd({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
    assert not service.under_systemd({"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino + 1}"})
    assert not service.under_systemd({"JOURNAL_STREAM": "garbage"})


def test_setup_logging_off_systemd_is_stderr_with_the_fields() -> None:
    code = """
import logging
from edge import service
service.setup_logging("edge-x", logging.INFO)
h = service.setup_logging("edge-x", logging.INFO)
root = logging.getLogger()
assert [type(x).__name__ for x in root.handlers] == ["StreamHandler"], root.handlers
logging.getLogger("edge.correct").warning("dropped", extra={"sensor": "k1", "reason": "late"})
logging.getLogger("edge.correct").debug("hidden")
"""
    env = {k: v for k, v in os.environ.items() if k not in ("INVOCATION_ID", "JOURNAL_STREAM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=30, check=True)
    assert re.search(r"WARNING edge\.correct: dropped \[sensor=k1 reason=late\]$", out.stderr,
                     re.M), out.stderr
    assert "hidden" not in out.stderr


# -- the real daemon and broker --------------------------------------------------------------
def _spawn(argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as fh:
        return subprocess.Popen([sys.executable, "-m", "edge", *argv], env=env, cwd=ROOT,
                                stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _stop(proc: subprocess.Popen[bytes], timeout: float = 5.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode


def _raw_frames(topic: str, n: int) -> list[bytes]:
    recs = importers.laban(DATA / "Ges01_wavehand.csv", topic=topic)
    return [next(recs).payload.encode() for _ in range(n)]


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    if not HAVE_DAEMON:
        pytest.skip("edge/daemon.py not written yet")
    procs: list[subprocess.Popen[bytes]] = []

    def start(port: int, env: dict[str, str]) -> subprocess.Popen[bytes]:
        cfg = tmp_path / "edge.toml"
        cfg.write_text("[http]\nenabled = false\n")
        p = _spawn(["--config", str(cfg), "correct", "--host", "127.0.0.1", "--port", str(port)],
                   env, tmp_path / f"daemon{len(procs)}.log")
        procs.append(p)
        return p

    yield start
    for p in procs:
        _stop(p)


def test_daemon_ready_only_once_subscribed(manager: Manager, daemon: Callable[..., Any],
                                           tmp_path: Path) -> None:
    port = free_port()
    d = daemon(port, _env(manager))
    time.sleep(1.5)  # no broker yet: the daemon retries, and must not claim to be ready
    assert d.poll() is None, (tmp_path / "daemon0.log").read_text()
    assert manager.lines("READY") == []
    b = BrokerProcess("amqtt", HOST, port, 0, tmp_path)
    b.start()
    try:
        sensor = "k2"  # one of the fixture's sensor accounts (conftest.SENSORS)
        sub = PahoClient(HOST, port)
        sub.subscribe(f"skeleton/corrected/{sensor}")
        ready = manager.wait("READY", 15.0)
        assert ready, (tmp_path / "daemon0.log").read_text()
        # READY means subscribed: frames published right now already reach the pipeline
        pub = PahoClient(HOST, port, user=sensor)
        for payload in _raw_frames(f"skeleton/raw/{sensor}", 6):
            pub.publish(f"skeleton/raw/{sensor}", payload)
            time.sleep(1 / 30)
        msg = sub.expect(timeout=5.0)
        assert msg.topic == f"skeleton/corrected/{sensor}"
        assert msg.payload.startswith(b"SKEL/1 ")
        pub.close()
        sub.close()
        assert len(manager.lines("READY")) == 1
    finally:
        assert _stop(d) == 0
        b.stop()
    assert manager.wait("STOPPING", 2.0)


def test_daemon_watchdog_status_and_a_stalled_loop(manager: Manager, daemon: Callable[..., Any],
                                                   tmp_path: Path) -> None:
    b = start_broker("amqtt", tmp_path)
    try:
        # WatchdogSec=0.4 s: a ping every 0.2 s; the loop hangs 1.5 s after its first ping,
        # for 1.2 s, then runs again
        d = daemon(b.port, _env(manager, WATCHDOG_USEC="400000",
                                **{service.STALL_AFTER_ENV: "1.5", service.STALL_FOR_ENV: "1.2"}))
        assert manager.wait("READY", 15.0), (tmp_path / "daemon0.log").read_text()
        t_ready = manager.lines("READY")[0][0]
        time.sleep(4.5)
        assert _stop(d) == 0
        assert manager.wait("STOPPING", 2.0)
    finally:
        b.stop()
    pings = [t for t, v in manager.lines("WATCHDOG") if v == "1"]
    statuses = manager.lines("STATUS")
    gaps = [b2 - a for a, b2 in itertools.pairwise(pings)]
    big = [i for i, g in enumerate(gaps) if g > 0.8]
    assert len(big) == 1, gaps  # exactly one stall
    before, stall, after = gaps[:big[0]], gaps[big[0]], gaps[big[0] + 1:]
    assert 1.1 <= stall <= 2.0, gaps
    assert len(before) >= 5, gaps
    assert len(after) >= 5, gaps
    regular = sorted(before + after)
    assert 0.15 <= regular[len(regular) // 2] <= 0.3, gaps  # median ≈ 0.2 s = WATCHDOG_USEC / 2
    assert max(regular) < 0.6, gaps
    # the stall began ~1.5 s after the first ping, and nothing else ran meanwhile
    start, end = pings[big[0]], pings[big[0] + 1]
    assert 1.2 <= start - pings[0] <= 2.2, (start - pings[0], gaps)
    assert not [t for t, _ in statuses if start + 0.05 < t < end - 0.05], statuses
    # a one-line status about once a second, before and after the stall
    assert len(statuses) >= 3, statuses
    assert all("\n" not in v and "bodies" in v for _, v in statuses), statuses
    assert pings[0] >= t_ready - 0.5


def _broker_argv(tmp_path: Path, port: int) -> list[str]:
    cfg = tmp_path / "broker.toml"
    cfg.write_text(f'[http]\nenabled = false\n\n[broker]\nusers_file = "{tmp_path / "users"}"\n')
    return ["--config", str(cfg), "broker", "--backend", "amqtt", "--host", "127.0.0.1",
            "--port", str(port), "--ws-port", "0"]


@pytest.mark.skipif(not HAVE_BROKER, reason="edge.broker not written yet")
def test_broker_ready_once_listening(manager: Manager, tmp_path: Path) -> None:
    port = free_port()
    p = _spawn(_broker_argv(tmp_path, port), _env(manager), tmp_path / "broker.log")
    try:
        ready = manager.wait("READY", 15.0)
        assert ready, (tmp_path / "broker.log").read_text()
        assert mqtt_handshake("127.0.0.1", port, timeout=2.0)  # listening when it said so
        assert len(manager.lines("READY")) == 1
    finally:
        assert _stop(p) == 0


@pytest.mark.skipif(not HAVE_BROKER, reason="edge.broker not written yet")
def test_broker_not_ready_when_it_cannot_listen(manager: Manager, tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        p = _spawn(_broker_argv(tmp_path, port), _env(manager), tmp_path / "broker.log")
        try:
            code = p.wait(20)
        finally:
            _stop(p)
    assert code != 0, (tmp_path / "broker.log").read_text()
    assert manager.lines("READY") == []


@pytest.mark.skipif(not HAVE_BROKER, reason="edge.broker not written yet")
def test_broker_watchdog_and_stopping(manager: Manager, tmp_path: Path) -> None:
    """The broker unit has WatchdogSec= too: its event loop must ping (service.heartbeat)."""
    port = free_port()
    p = _spawn(_broker_argv(tmp_path, port), _env(manager, WATCHDOG_USEC="400000"),
               tmp_path / "broker.log")
    try:
        assert manager.wait("READY", 15.0), (tmp_path / "broker.log").read_text()
        pings = manager.wait("WATCHDOG", 3.0, count=5)
        assert len(pings) >= 5, (pings, (tmp_path / "broker.log").read_text())
    finally:
        assert _stop(p) == 0
    assert manager.wait("STOPPING", 2.0)


@pytest.mark.skipif(not HAVE_BROKER, reason="edge.broker not written yet")
def test_edge_run_is_one_service(manager: Manager, tmp_path: Path) -> None:
    """edge.service runs `edge run`: READY once listening with the daemon attached, WATCHDOG
    from the broker's loop (which on amqtt also turns the daemon's ticks), the daemon's status
    on the broker, STOPPING on SIGTERM and a clean exit."""
    port = free_port()
    argv = _broker_argv(tmp_path, port)
    argv[argv.index("broker")] = "run"
    env = _env(manager, WATCHDOG_USEC="400000", STATE_DIRECTORY=str(tmp_path / "state"))
    p = _spawn(argv, env, tmp_path / "run.log")
    try:
        assert manager.wait("READY", 20.0), (tmp_path / "run.log").read_text()
        assert mqtt_handshake("127.0.0.1", port, timeout=2.0)
        pings = manager.wait("WATCHDOG", 3.0, count=5)
        assert len(pings) >= 5, (pings, (tmp_path / "run.log").read_text())
        c = PahoClient(HOST, port)
        try:
            c.client.subscribe("edge/status", 0)
            msg = c.messages.get(timeout=10.0)  # the in-process daemon's retained status
            assert msg.topic == "edge/status" and b"online" in msg.payload, msg.payload[:200]
        finally:
            c.close()
        assert len(manager.lines("READY")) == 1
    finally:
        assert _stop(p) == 0, (tmp_path / "run.log").read_text()
    assert manager.wait("STOPPING", 2.0)
