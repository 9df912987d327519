"""Shared test fixtures: real brokers on free loopback ports, and real clients for them.

Fixtures
--------
``broker``
    A real broker as a subprocess (``python -m edge --config F broker --host 127.0.0.1 --port P
    --ws-port W --backend X``), parametrized over ``amqtt`` and ``mosquitto`` (skipped when the
    mosquitto binary is missing), started on free ports and listening (an MQTT CONNECT/CONNACK on
    both the TCP and WebSocket ports) before the test runs; stopped at teardown. A
    ``BrokerProcess``: ``.host``, ``.port``, ``.ws_port``, ``.backend``, ``.pid``, ``.stop()``
    (SIGTERM; returns the exit code), ``.start()`` (again on the same ports, for broker-restart
    tests), ``.log()`` (its stdout and stderr so far). One broker per test: use a unique topic
    anyway (``topic`` fixture).
``amqtt_broker``
    The same, amqtt only.
``broker_factory``
    ``broker_factory(backend, **settings)`` starts one with other ``[broker]`` settings, e.g.
    ``broker_factory("amqtt", stall_seconds=1.0)``; each is stopped at teardown.
``mqtt_client``
    ``mqtt_client(broker, transport="tcp"|"websockets", keepalive=15, client_id="",
    user="tester")`` → a connected ``PahoClient`` (paho-mqtt 2.x, MQTT 3.1.1, TCP_NODELAY, loop
    thread running), disconnected at teardown. ``user`` is one of the fixture's accounts (all
    with ``PASSWORD``): ``tester`` (role daemon, the default), ``admin``, or a sensor in
    ``SENSORS`` (``user="k1"`` publishes ``skeleton/raw/k1``); ``user=None`` is anonymous.
    ``.subscribe(topic)`` waits for the SUBACK, ``.publish(...)`` for the send,
    ``.expect(timeout)`` returns the next message, ``.messages`` is the queue.
``topic``
    A topic unique to the test: ``edge/test/<test name>/<random>`` (``tester`` reads and
    writes it; anonymous clients may not).

Every broker config the fixtures write sets ``[http] enabled = false``: no test binds 8080.
The brokers are secure, as by default: each gets a users file with the fixture's accounts
(``write_fixture_users``) unless ``users_file`` (or ``open``) is given, and edge's own accounts
(the daemon's) live in a state directory of the session (``$XDG_STATE_HOME``).

Helpers: ``free_port()``, ``start_broker(...)``, ``PahoClient``, and raw MQTT 3.1.1 packets
(``connect_packet``, ``subscribe_packet``, ``publish_packet``, ``mqtt_handshake``) for clients
that misbehave on purpose.
"""

from __future__ import annotations

import base64
import contextlib
import os
import queue
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from edge import wire

HOST = "127.0.0.1"
START_TIMEOUT = 15.0  # s for a broker to answer CONNECT after it was started
STOP_TIMEOUT = 5.0  # s after SIGTERM before SIGKILL
MOSQUITTO = shutil.which("mosquitto") or next(
    (p for p in ("/usr/sbin/mosquitto", "/usr/local/sbin/mosquitto") if os.access(p, os.X_OK)),
    None)
BACKENDS = [
    "amqtt",
    pytest.param("mosquitto", marks=[
        pytest.mark.mosquitto,
        pytest.mark.skipif(MOSQUITTO is None, reason="mosquitto not installed (apt-get install "
                           "mosquitto mosquitto-clients)")]),
]


def free_port() -> int:
    """A TCP port free on every interface now (Mosquitto's WebSocket listener binds them all)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("", 0))
        return int(s.getsockname()[1])


# ---- raw MQTT 3.1.1 ---------------------------------------------------------------------------

remaining_length = wire.varint  # MQTT's variable-length integer
_str = wire.mstr


def connect_packet(client_id: str = "", keepalive: int = 60,
                   login: tuple[str, str] | None = None) -> bytes:
    """CONNECT, clean session, MQTT 3.1.1 (with a user name and password when given)."""
    return wire.connect(client_id.encode(), keepalive, login)


TESTER_LOGIN = ("tester", "edge-test-password")  # the fixture's tester account (below)


def subscribe_packet(topic: str, packet_id: int = 1, qos: int = 0) -> bytes:
    return wire.subscribe(topic, packet_id, qos)


def publish_packet(topic: str, payload: bytes, retain: bool = False) -> bytes:
    """QoS 0 PUBLISH; its size as both brokers count it is 1 + 2 + len(topic) + len(payload)."""
    return wire.publish(topic, payload, retain)


DISCONNECT = wire.DISCONNECT
CONNACK_OK = b"\x20\x02\x00\x00"


def _ws_frame(payload: bytes) -> bytes:
    """One masked binary WebSocket frame (client to server, RFC 6455 §5.2), payload < 126 B."""
    mask = secrets.token_bytes(4)
    return bytes([0x82, 0x80 | len(payload)]) + mask + bytes(
        b ^ mask[i % 4] for i, b in enumerate(payload))


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed")
        data += chunk
    return data


def mqtt_handshake(host: str, port: int, *, websocket: bool = False,
                   timeout: float = 2.0) -> bool:
    """True when ``host:port`` answers CONNECT with CONNACK accepted (then DISCONNECT)."""
    try:
        with socket.create_connection((host, port), timeout=timeout) as sock:
            if websocket:
                key = base64.b64encode(secrets.token_bytes(16)).decode()
                sock.sendall((f"GET /mqtt HTTP/1.1\r\nHost: {host}:{port}\r\n"
                              "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                              f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                              "Sec-WebSocket-Protocol: mqtt\r\n\r\n").encode())
                head = b""
                while b"\r\n\r\n" not in head:
                    chunk = sock.recv(1)
                    if not chunk:
                        return False
                    head += chunk
                if b" 101 " not in head.split(b"\r\n", 1)[0]:
                    return False
                sock.sendall(_ws_frame(connect_packet("edge-test-probe")))
                frame = _recv_exactly(sock, 2)
                ok = _recv_exactly(sock, frame[1] & 0x7F) == CONNACK_OK
                sock.sendall(_ws_frame(DISCONNECT))
                return ok
            sock.sendall(connect_packet("edge-test-probe"))
            ok = _recv_exactly(sock, 4) == CONNACK_OK
            sock.sendall(DISCONNECT)
            return ok
    except OSError:
        return False


def server_side_state(broker_port: int, client_port: int) -> str | None:
    """The TCP state of the broker's end of the connection from ``client_port`` (Linux
    /proc/net/tcp: "01" established, "04" FIN_WAIT1, …), or None once it has no socket."""
    needle_local, needle_remote = f":{broker_port:04X}", f":{client_port:04X}"
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with contextlib.suppress(OSError), open(table) as f:
            for line in f.readlines()[1:]:
                fields = line.split()
                if fields[1].endswith(needle_local) and fields[2].endswith(needle_remote):
                    return fields[3]
    return None


# ---- accounts ---------------------------------------------------------------------------------

PASSWORD = "edge-test-password"  # every fixture account's
TESTER = "tester"  # role daemon: reads and writes edge/# (the ``topic`` fixture is under it)
SENSORS = ("k1", "k2", "k3", "k4", "a", "b", "kinect", "bench", "fuzz")  # each: sensor for itself
_USERS: list[str] = []


def write_fixture_users(path: Path) -> None:
    """A users file with the fixture's accounts: ``tester`` (daemon), ``admin`` (admin) and one
    sensor account per name in SENSORS (named after its sensor), all with PASSWORD."""
    from edge import users

    if not _USERS:
        hashed = users.hash_password(PASSWORD, 1000)  # fast connects; the rules are the same
        accounts = {TESTER: users.User(TESTER, "daemon", "", hashed),
                    "admin": users.User("admin", "admin", "", hashed)}
        accounts.update({n: users.User(n, "sensor", n, hashed) for n in SENSORS})
        _USERS.append("".join(u.line() + "\n" for u in accounts.values()))
    path.write_text(_USERS[0])
    path.chmod(0o640)


@pytest.fixture(autouse=True, scope="session")
def _state_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """edge's own accounts (edge.accounts) go to a state directory of the session, never the
    developer's ~/.local/state: every broker, daemon and CLI a test starts inherits it."""
    saved = {k: os.environ.get(k) for k in ("XDG_STATE_HOME", "STATE_DIRECTORY")}
    state = tmp_path_factory.mktemp("state")
    os.environ["XDG_STATE_HOME"] = str(state)
    os.environ.pop("STATE_DIRECTORY", None)
    system = [p for p in SYSTEM_PATHS if not p.exists()]
    left = Path("/var/lib/edge/credentials")
    if left.exists():  # a client or daemon without a login of its own falls back to these
        warnings.warn(f"{left} exists (left by edge run as root without STATE_DIRECTORY, or an "
                      "installed appliance): daemons the tests start may log in with its "
                      "accounts and be refused; remove /var/lib/edge on a test machine",
                      stacklevel=1)
    yield state
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    made = [p for p in system if p.exists()]  # a test ran with the default users_file?
    assert not made, f"{made} appeared during the tests: give each test a users_file of its own"


SYSTEM_PATHS = (Path("/etc/edge"), Path("/var/lib/edge"))  # never a test's to make


# ---- broker subprocesses ----------------------------------------------------------------------

@dataclass
class BrokerProcess:
    """``python -m edge broker`` on fixed ports; ``start()`` and ``stop()`` may repeat."""

    backend: str
    host: str
    port: int
    ws_port: int
    workdir: Path
    settings: dict[str, Any] = field(default_factory=dict)
    proc: subprocess.Popen[bytes] | None = None
    _log: Any = None

    @property
    def pid(self) -> int:
        assert self.proc is not None, "broker not started"
        return self.proc.pid

    @property
    def config_path(self) -> Path:
        return self.workdir / "edge.toml"

    @property
    def log_path(self) -> Path:
        return self.workdir / "broker.log"

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "edge", "--config", str(self.config_path), "broker",
                "--backend", self.backend, "--host", self.host, "--port", str(self.port),
                "--ws-port", str(self.ws_port)]

    @property
    def users_path(self) -> Path:
        return self.workdir / "users"

    def _write_config(self) -> None:
        lines = ["[http]", "enabled = false", "", "[broker]"]
        if self.backend == "mosquitto" and MOSQUITTO:
            lines.append(f'mosquitto_bin = "{MOSQUITTO}"')
        settings = dict(self.settings)
        if "users_file" not in settings:  # the secure default, with the fixture's accounts
            if not self.users_path.exists():
                write_fixture_users(self.users_path)
            settings["users_file"] = str(self.users_path)
        for key, value in settings.items():
            rendered = (f'"{value}"' if isinstance(value, str)
                        else str(value).lower() if isinstance(value, bool) else repr(value))
            lines.append(f"{key} = {rendered}")
        self.config_path.write_text("\n".join(lines) + "\n")

    def start(self, timeout: float = START_TIMEOUT) -> None:
        """Start and wait (bounded) until both listeners answer CONNECT; raises with the log."""
        assert self.proc is None or self.proc.poll() is not None, "already running"
        self._write_config()
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(self.argv(), stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        ports = [(self.port, False)] + ([(self.ws_port, True)] if self.ws_port else [])
        while ports:
            if self.proc.poll() is not None:
                code = self.proc.returncode
                self._close_log()
                raise RuntimeError(f"{self.backend} broker exited with {code}:\n{self.log()}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"{self.backend} broker not listening on {ports[0][0]} after "
                                   f"{timeout:g} s:\n{self.log()}")
            if mqtt_handshake(self.host, ports[0][0], websocket=ports[0][1], timeout=1.0):
                ports.pop(0)
            else:
                time.sleep(0.05)

    def stop(self, timeout: float = STOP_TIMEOUT) -> int:
        """SIGTERM, wait; SIGKILL the whole process group after ``timeout``. The exit code."""
        proc = self.proc
        if proc is None:
            return 0
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        self._close_log()
        return proc.returncode

    def _close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def start_broker(backend: str, workdir: Path, **settings: Any) -> BrokerProcess:
    """A started broker on fresh free ports; retried on new ports if another process took one."""
    for attempt in range(3):
        b = BrokerProcess(backend, HOST, free_port(), free_port(), workdir, dict(settings))
        try:
            b.start()
            return b
        except RuntimeError as exc:
            if attempt == 2 or "in use" not in str(exc).lower():
                raise
    raise AssertionError("unreachable")


@pytest.fixture
def broker_factory(tmp_path_factory: pytest.TempPathFactory
                   ) -> Iterator[Callable[..., BrokerProcess]]:
    started: list[BrokerProcess] = []

    def make(backend: str, **settings: Any) -> BrokerProcess:
        if backend == "mosquitto" and MOSQUITTO is None:
            pytest.skip("mosquitto not installed")
        b = start_broker(backend, tmp_path_factory.mktemp(f"broker-{backend}"), **settings)
        started.append(b)
        return b

    yield make
    for b in started:
        b.stop()


@pytest.fixture(params=BACKENDS)
def broker(request: pytest.FixtureRequest,
           broker_factory: Callable[..., BrokerProcess]) -> BrokerProcess:
    """A real broker subprocess per backend (see the module docstring)."""
    return broker_factory(request.param)


@pytest.fixture
def amqtt_broker(broker_factory: Callable[..., BrokerProcess]) -> BrokerProcess:
    """A real amqtt broker subprocess."""
    return broker_factory("amqtt")


@pytest.fixture
def topic(request: pytest.FixtureRequest) -> str:
    """A topic of this test's own, under edge/: the fixture's ``tester`` may read and write it."""
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)
    return f"edge/test/{name}/{secrets.token_hex(3)}"


# ---- paho clients -----------------------------------------------------------------------------

class PahoClient:
    """A connected paho-mqtt 2.x client whose loop thread queues every message it receives."""

    def __init__(self, host: str, port: int, *, transport: str = "tcp", client_id: str = "",
                 keepalive: int = 15, timeout: float = 5.0, user: str | None = None,
                 password: str = PASSWORD) -> None:
        self.messages: queue.Queue[mqtt.MQTTMessage] = queue.Queue()
        self.connected = threading.Event()
        self.disconnected = threading.Event()
        self._subacks: dict[int, threading.Event] = {}
        self.client = c = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id,
                                      transport=transport,  # type: ignore[arg-type]
                                      protocol=mqtt.MQTTv311)
        c.on_connect = self._on_connect
        c.on_disconnect = self._on_disconnect
        c.on_message = lambda _c, _u, msg: self.messages.put(msg)
        c.on_subscribe = self._on_subscribe
        c.on_socket_open = self._on_socket_open
        if user is not None:
            c.username_pw_set(user, password)
        c.connect(host, port, keepalive)
        c.loop_start()
        if not self.connected.wait(timeout):
            self.close()
            raise TimeoutError(f"no CONNACK from {host}:{port} ({transport}) in {timeout:g} s")

    @staticmethod
    def _on_socket_open(_c: Any, _u: Any, sock: Any) -> None:
        with contextlib.suppress(OSError, AttributeError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # paho leaves Nagle on

    def _on_connect(self, _c: Any, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        if not rc.is_failure:
            self.disconnected.clear()
            self.connected.set()

    def _on_disconnect(self, _c: Any, _u: Any, _f: Any, _rc: Any, _p: Any = None) -> None:
        self.connected.clear()
        self.disconnected.set()

    def _on_subscribe(self, _c: Any, _u: Any, mid: int, _rcs: Any, _p: Any = None) -> None:
        self._subacks.setdefault(mid, threading.Event()).set()

    def subscribe(self, topic: str, qos: int = 0, timeout: float = 5.0) -> None:
        """Subscribe and wait for the SUBACK."""
        rc, mid = self.client.subscribe(topic, qos)
        assert rc == mqtt.MQTT_ERR_SUCCESS, rc
        assert mid is not None
        if not self._subacks.setdefault(mid, threading.Event()).wait(timeout):
            raise TimeoutError(f"no SUBACK for {topic} in {timeout:g} s")

    def publish(self, topic: str, payload: bytes | str, qos: int = 0, retain: bool = False,
                timeout: float = 5.0) -> None:
        """Publish and wait until it was written (QoS 0) or acknowledged."""
        self.client.publish(topic, payload, qos, retain).wait_for_publish(timeout)

    def expect(self, timeout: float = 5.0) -> mqtt.MQTTMessage:
        """The next message received; queue.Empty after ``timeout``."""
        return self.messages.get(timeout=timeout)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.disconnect()
        self.client.loop_stop()


@pytest.fixture
def mqtt_client() -> Iterator[Callable[..., PahoClient]]:
    clients: list[PahoClient] = []

    def make(broker: BrokerProcess, *, transport: str = "tcp", user: str | None = TESTER,
             **kw: Any) -> PahoClient:
        port = broker.ws_port if transport == "websockets" else broker.port
        client = PahoClient(broker.host, port, transport=transport, user=user, **kw)
        clients.append(client)
        return client

    yield make
    for client in clients:
        client.close()
