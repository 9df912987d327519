"""Accounts, topic rules and limits on both brokers, through real clients (issue 7).

One broker per backend serves the module, with a users file of two sensors, the daemon's
account and an admin. A spy logged in as the daemon's account (it may read raw frames and
control requests) shows what got through; what the spy never sees was refused, since MQTT
3.1.1 gives a publisher no signal that a publish was denied. Limits that only amqtt enforces
(publish rate, connections per address) use a client bound to 127.0.0.2: loopback 127.0.0.1 is
the appliance's own processes and is exempt.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import shutil
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
import pytest
from conftest import (
    BACKENDS,
    HOST,
    MOSQUITTO,
    TESTER,
    BrokerProcess,
    connect_packet,
    remaining_length,
    start_broker,
)
from conftest import PASSWORD as FIXTURE_PASSWORD
from paho.mqtt.enums import CallbackAPIVersion

from edge import ask, broker, config, limits, users
from edge.errors import ConfigError

OTHER_HOST = "127.0.0.2"  # a "remote" client on loopback: not exempt from the limits
PASSWORDS = {"cam1": "pw-cam1", "cam2": "pw-cam2", "edge": "pw-daemon", "root": "pw-admin",
             "unity1": "pw-bridge"}
ACCOUNTS = {"cam1": ("sensor", "k1"), "cam2": ("sensor", "k2"), "edge": ("daemon", ""),
            "root": ("admin", ""), "unity1": ("bridge", "")}
QUIET = 0.4  # s to wait for a message that must not come (after one sent later came)


class Client:
    """A paho-mqtt 2.x client with credentials (and TLS, a source address); ``rc`` is the
    CONNACK code (0 accepted), ``messages`` what arrived."""

    def __init__(self, port: int, user: str | None = None, password: str | None = None, *,
                 host: str = HOST, client_id: str = "", bind: str = "",
                 will: tuple[str, bytes, bool] | None = None, tls_ca: str | None = None,
                 keepalive: int = 15, timeout: float = 5.0) -> None:
        self.messages: queue.Queue[mqtt.MQTTMessage] = queue.Queue()
        self.answered = threading.Event()
        self.rc: int | None = None
        self._subacks: dict[int, list[int]] = {}
        self._sub_event = threading.Condition()
        c = self.client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id,
                                      protocol=mqtt.MQTTv311)
        if user is not None:
            c.username_pw_set(user, password)
        if will is not None:
            c.will_set(will[0], will[1], 0, will[2])
        if tls_ca is not None:
            c.tls_set(ca_certs=tls_ca)
        c.on_connect = self._on_connect
        c.on_message = lambda _c, _u, msg: self.messages.put(msg)
        c.on_subscribe = self._on_subscribe
        c.on_socket_open = lambda _c, _u, s: s.setsockopt(socket.IPPROTO_TCP,
                                                          socket.TCP_NODELAY, 1)
        c.connect(host, port, keepalive, bind_address=bind)
        c.loop_start()
        if not self.answered.wait(timeout):
            self.close()
            raise TimeoutError(f"no CONNACK from {host}:{port} in {timeout:g} s")

    def _on_connect(self, _c: Any, _u: Any, _f: Any, rc: Any, _p: Any = None) -> None:
        # paho maps 3.1.1 codes to reason codes; the CONNACK code is what the broker said
        self.rc = 0 if not rc.is_failure else {134: 4, 135: 5, 133: 2}.get(rc.value, rc.value)
        self.answered.set()

    @property
    def accepted(self) -> bool:
        return self.rc == 0

    def _on_subscribe(self, _c: Any, _u: Any, mid: int, codes: Any, _p: Any = None) -> None:
        with self._sub_event:
            self._subacks[mid] = [0x80 if c.is_failure else c.value for c in codes]
            self._sub_event.notify_all()

    def subscribe(self, *topics: str, timeout: float = 5.0) -> list[int]:
        """Subscribe and wait for the SUBACK: its return codes (0x80 refused)."""
        _rc, mid = self.client.subscribe([(t, 0) for t in topics])
        deadline = time.monotonic() + timeout
        with self._sub_event:
            while mid not in self._subacks:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no SUBACK for {topics}")
                self._sub_event.wait(left)
            return self._subacks[mid]

    def publish(self, topic: str, payload: bytes | str, retain: bool = False,
                qos: int = 0) -> None:
        self.client.publish(topic, payload, qos, retain).wait_for_publish(5.0)

    def drain(self, seconds: float) -> list[mqtt.MQTTMessage]:
        """Every message arriving in the next ``seconds``."""
        out, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                out.append(self.messages.get(timeout=left))
            except queue.Empty:
                break
        return out

    def wait_for(self, topic: str, timeout: float = 10.0,
                 match: Callable[[bytes], bool] = lambda _p: True) -> bytes:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            try:
                msg = self.messages.get(timeout=left)
            except queue.Empty:
                break
            if msg.topic == topic and match(bytes(msg.payload)):
                return bytes(msg.payload)
        raise AssertionError(f"nothing on {topic} within {timeout:g} s")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.disconnect()
        self.client.loop_stop()


def write_users(path: Path) -> None:
    for name, (role, sensor) in ACCOUNTS.items():
        users.add(path, name, role, sensor, PASSWORDS[name])


@dataclass
class Secured:
    broker: BrokerProcess
    clients: list[Client]

    @property
    def port(self) -> int:
        return self.broker.port

    def client(self, user: str | None = None, **kw: Any) -> Client:
        password = kw.pop("password", PASSWORDS.get(user or ""))
        c = Client(self.port, user, password if user else None, **kw)
        self.clients.append(c)
        return c

    def spy(self) -> Client:
        """The daemon's account: it reads raw frames, control requests and the rest."""
        spy = self.client("edge")
        assert spy.accepted
        assert spy.subscribe("skeleton/raw/+", "skeleton/corrected/#", "edge/control",
                             "edge/status", "edge/info") == [0] * 5
        return spy


@pytest.fixture(scope="module", params=BACKENDS)
def secured(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
            ) -> Iterator[Secured]:
    work = tmp_path_factory.mktemp(f"secured-{request.param}")
    write_users(work / "users")
    b = start_broker(request.param, work, users_file=str(work / "users"))
    s = Secured(b, [])
    yield s
    for c in s.clients:
        c.close()
    b.stop()


@pytest.fixture
def secure(secured: Secured) -> Iterator[Secured]:
    """The module's broker, with this test's clients closed after it."""
    before = len(secured.clients)
    yield secured
    for c in secured.clients[before:]:
        c.close()
    del secured.clients[before:]


def never(client: Client, topic: str, payload: bytes, seconds: float = QUIET) -> None:
    got = [m for m in client.drain(seconds) if m.topic == topic and m.payload == payload]
    assert not got, f"{topic} {payload!r} got through"


# ---- roles ---------------------------------------------------------------------------------

def test_anonymous_cannot_publish_raw_corrected_or_control(secure: Secured) -> None:
    spy = secure.spy()
    anon = secure.client()
    assert anon.accepted
    for topic in ("skeleton/raw/k1", "skeleton/corrected/k1", "edge/control", "edge/status",
                  "edge/info"):
        anon.publish(topic, b"anonymous " + topic.encode(), retain=topic.startswith("edge/"))
    marker = secure.client("cam1")
    marker.publish("skeleton/raw/k1", b"marker")  # a publish that is allowed, sent after
    spy.wait_for("skeleton/raw/k1", match=lambda p: p == b"marker")
    got = [m for m in spy.drain(QUIET) if m.payload.startswith(b"anonymous")]
    assert not got, [m.topic for m in got]
    late = secure.client("edge")  # no retained message was stored either
    late.subscribe("edge/status", "edge/info")
    assert not [m for m in late.drain(QUIET) if m.payload.startswith(b"anonymous")]


def test_anonymous_reads_only_the_streams_info_and_status(secure: Secured) -> None:
    anon = secure.client()
    codes = anon.subscribe("skeleton/corrected/#", "skeleton/raw/+", "skeleton/rig/#",
                           "edge/info", "edge/status", "#", "edge/control/reply/#",
                           "edge/control", "edge/broker")
    assert codes[:5] == [0] * 5
    if secure.broker.backend == "amqtt":  # refused at SUBSCRIBE; Mosquitto filters delivery
        assert codes[5:] == [0x80] * 4
    daemon = secure.client("edge")
    cam = secure.client("cam1")
    daemon.publish("edge/control/reply/x", b"a reply")
    daemon.publish("edge/control", b"a request")
    cam.publish("skeleton/raw/k1", b"raw frame")
    daemon.publish("skeleton/rig/room", b"rig frame")
    daemon.publish("skeleton/corrected/k1", b"corrected frame")
    want = {("skeleton/corrected/k1", b"corrected frame"), ("skeleton/raw/k1", b"raw frame"),
            ("skeleton/rig/room", b"rig frame")}
    seen: set[tuple[str, bytes]] = set()
    end = time.monotonic() + 5.0
    while not want <= seen and time.monotonic() < end:
        seen |= {(m.topic, bytes(m.payload)) for m in anon.drain(0.1)}
    seen |= {(m.topic, bytes(m.payload)) for m in anon.drain(QUIET)}
    assert ("skeleton/raw/k1", b"raw frame") in seen  # the raw overlay is public (issue 13)
    assert ("skeleton/rig/room", b"rig frame") in seen
    assert ("edge/control/reply/x", b"a reply") not in seen
    assert ("edge/control", b"a request") not in seen


def test_sensor_publishes_only_its_own_raw_topic(secure: Secured) -> None:
    spy = secure.spy()
    cam1 = secure.client("cam1")
    for topic in ("skeleton/raw/k2", "skeleton/corrected/k1", "edge/control", "edge/status"):
        cam1.publish(topic, b"cam1 trespassing")
    cam1.publish("skeleton/raw/k1", b"cam1 own")
    secure.client("cam2").publish("skeleton/raw/k2", b"cam2 own")
    want = {"skeleton/raw/k1": b"cam1 own", "skeleton/raw/k2": b"cam2 own"}
    got: dict[str, bytes] = {}
    end = time.monotonic() + 5.0
    while got != want and time.monotonic() < end:
        for m in spy.drain(0.1):
            assert m.payload != b"cam1 trespassing", m.topic
            got[m.topic] = bytes(m.payload)
    assert got == want
    assert not [m for m in spy.drain(QUIET) if m.payload == b"cam1 trespassing"]


def test_status_topics_bridges_and_rigs(secure: Secured) -> None:
    """The daemon writes rig streams and edge/ status topics; a bridge its own edge/bridges/<id>
    only; an admin any bridge's; anonymous none of them (issue 13)."""
    admin = secure.client("root")
    assert admin.subscribe("edge/#", "skeleton/rig/#") == [0, 0]
    daemon = secure.client("edge")
    bridge = secure.client("unity1")
    anon = secure.client()
    daemon.publish("edge/calibration", b"calibration by the daemon")
    daemon.publish("skeleton/rig/room", b"rig by the daemon")
    bridge.publish("edge/bridges/unity1", b"bridge's own")
    bridge.publish("edge/bridges/other", b"bridge forging another")
    bridge.publish("edge/control", b"bridge tuning")
    anon.publish("edge/bridges/unity1", b"anonymous forging a bridge")
    admin.publish("edge/bridges/other", b"admin's")
    want = {("edge/calibration", b"calibration by the daemon"),
            ("skeleton/rig/room", b"rig by the daemon"),
            ("edge/bridges/unity1", b"bridge's own"), ("edge/bridges/other", b"admin's")}
    seen: set[tuple[str, bytes]] = set()
    end = time.monotonic() + 5.0
    while not want <= seen and time.monotonic() < end:
        seen |= {(m.topic, bytes(m.payload)) for m in admin.drain(0.1)}
    seen |= {(m.topic, bytes(m.payload)) for m in admin.drain(QUIET)}
    assert want <= seen, seen
    forged = {b"bridge forging another", b"bridge tuning", b"anonymous forging a bridge"}
    assert not {p for _, p in seen} & forged, seen


def test_wrong_password_and_unknown_user_are_refused(secure: Secured) -> None:
    for user, password in (("cam1", "wrong"), ("nobody", "pw-cam1"), ("cam1", "")):
        c = secure.client(user, password=password)
        assert c.rc in (4, 5), (user, c.rc)  # bad user name or password / not authorised
    assert secure.client("cam1").accepted


def test_a_refused_client_cannot_take_over_an_id(secure: Secured) -> None:
    """A CONNECT with someone's client id but the wrong password leaves them connected."""
    spy = secure.spy()
    cam = secure.client("cam1", client_id="cam1-session")
    assert secure.client("cam1", password="wrong", client_id="cam1-session").rc in (4, 5)
    cam.publish("skeleton/raw/k1", b"still here")
    spy.wait_for("skeleton/raw/k1", match=lambda p: p == b"still here")


def test_anonymous_cannot_take_over_an_account_id(secure: Secured) -> None:
    """amqtt: an account's client id is its own while connected (Mosquitto 2.0.11 lets any
    client take over any id: docs/security.md)."""
    if secure.broker.backend != "amqtt":
        pytest.skip("Mosquitto does not tie client ids to accounts")
    spy = secure.spy()
    cam = secure.client("cam1", client_id="cam1-live")
    assert secure.client(client_id="cam1-live").rc == 2  # identifier rejected
    squatter = secure.client(client_id="cam2-live")  # an anonymous squatter is taken over
    assert squatter.accepted
    assert secure.client("cam2", client_id="cam2-live").accepted
    cam.publish("skeleton/raw/k1", b"still mine")
    spy.wait_for("skeleton/raw/k1", match=lambda p: p == b"still mine")


def test_no_retained_message_of_someone_else_s_subscription(secure: Secured) -> None:
    """amqtt 0.12 sent a new client the retained messages of every filter any client held."""
    admin = secure.client("root")
    admin.subscribe("edge/broker")  # retained, and not readable by anonymous
    admin.wait_for("edge/broker", 12.0)
    anon = secure.client()
    anon.subscribe("skeleton/corrected/never")
    assert not [m.topic for m in anon.drain(QUIET) if m.topic == "edge/broker"]


def will_connect(client_id: str, topic: str, message: bytes) -> bytes:
    """CONNECT (3.1.1, clean session) with a QoS 0 will on ``topic``."""
    def s(b: bytes) -> bytes:
        return struct.pack("!H", len(b)) + b
    body = (s(b"MQTT") + bytes([4, 0x02 | 0x04]) + struct.pack("!H", 30) + s(client_id.encode())
            + s(topic.encode()) + s(message))
    return b"\x10" + remaining_length(len(body)) + body


def test_will_on_a_forbidden_topic_is_not_published(secure: Secured) -> None:
    spy = secure.spy()
    with socket.create_connection((HOST, secure.port), 5) as sock:
        sock.sendall(will_connect("will-test", "skeleton/raw/k1", b"forged will"))
        connack = sock.recv(4)
        # die abruptly (a reset, no DISCONNECT): this is when a broker sends the will
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    if secure.broker.backend == "amqtt":
        assert connack == b"\x20\x02\x00\x05"  # refused at CONNECT: not authorized
    never(spy, "skeleton/raw/k1", b"forged will", 1.0)


def test_control_replies_reach_the_admin_only(secure: Secured, tmp_path: Path) -> None:
    """The real daemon on its own account; admin tunes; anonymous sees no request or reply."""
    from test_daemon import start_daemon

    d = start_daemon(secure.broker, tmp_path, '[mqtt]\nusername = "edge"\n'
                     f'password = "{PASSWORDS["edge"]}"\n')
    try:
        anon = secure.client()
        anon.subscribe("#", "edge/control/reply/#", "edge/control")
        status = secure.client()
        status.subscribe("edge/status")
        status.wait_for("edge/status", 15.0, lambda p: json.loads(p).get("online") is True)
        admin_cfg = config.Mqtt(host=HOST, port=secure.port, username="root",
                                password=PASSWORDS["root"])
        reply = ask.request(admin_cfg, {"cmd": "show"}, timeout=5.0)
        assert reply["status"] == "ok" and "process_noise" in reply["data"]
        anon_cfg = config.Mqtt(host=HOST, port=secure.port)
        with pytest.raises(Exception, match="no reply"):  # its request never reaches the daemon
            ask.request(anon_cfg, {"cmd": "show"}, timeout=1.0)
        leaked = [m.topic for m in anon.drain(QUIET) if m.topic.startswith("edge/control")]
        assert not leaked
        # edge/status carries the broker's counters (edge/broker), breaches included
        st = json.loads(status.wait_for("edge/status", 10.0,
                                        lambda p: bool(json.loads(p).get("broker"))))
        assert st["broker"]["backend"] == secure.broker.backend
        assert st["broker"]["accounts"] is True
    finally:
        assert d.stop() == 0, d.log()


def test_breaches_are_counted_on_edge_broker(secure: Secured) -> None:
    assert secure.client("cam2", password="wrong").rc in (4, 5)
    admin = secure.client("root")
    admin.subscribe("edge/broker", "$SYS/broker/clients/connected")
    doc = json.loads(admin.wait_for(
        "edge/broker", 12.0, lambda p: json.loads(p)["breaches"].get("auth_failed", 0) > 0))
    assert doc["backend"] == secure.broker.backend
    assert doc["accounts"] is True and doc["anonymous"] is True
    if secure.broker.backend == "amqtt":
        assert doc["breaches"].get("publish_denied", 0) > 0  # from the tests before
        # (the retained count may be from before this client connected; the next follows
        # within a second of the change)
        admin.wait_for("$SYS/broker/clients/connected", 5.0, lambda p: int(p) >= 1)
    assert secure.client().subscribe("edge/broker") in ([0x80], [0])  # anonymous: not readable
    if secure.broker.backend == "amqtt":
        assert secure.client().subscribe("edge/broker") == [0x80]


class ClosedBroker(BrokerProcess):
    """A broker that refuses anonymous clients: ready once a CONNECT gets any CONNACK (the
    fixtures' probe is anonymous and wants it accepted)."""

    def start(self, timeout: float = 15.0) -> None:
        self._write_config()
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(self.argv(), stdin=subprocess.DEVNULL, stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.log()
            with contextlib.suppress(OSError), socket.create_connection(
                    (self.host, self.port), 1.0) as s:
                s.settimeout(1.0)
                s.sendall(connect_packet("probe"))
                if s.recv(4)[:2] == b"\x20\x02":
                    return
            time.sleep(0.05)
        raise AssertionError(f"not listening:\n{self.log()}")


@pytest.mark.parametrize("backend", BACKENDS)
def test_anonymous_can_be_switched_off(backend: str, tmp_path: Path) -> None:
    from conftest import free_port

    write_users(tmp_path / "users")
    b = ClosedBroker(backend, HOST, free_port(), 0, tmp_path,
                     {"users_file": str(tmp_path / "users"), "allow_anonymous": False})
    b.start()
    clients = []
    try:
        clients.append(anon := Client(b.port))
        assert anon.rc == 5  # not authorized
        clients.append(cam := Client(b.port, "cam1", PASSWORDS["cam1"]))
        assert cam.accepted
    finally:
        for c in clients:
            c.close()
        b.stop()


# ---- TLS -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tls_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    tool = shutil.which("openssl")
    if tool is None:
        pytest.skip("openssl not installed")
    d = tmp_path_factory.mktemp("tls")
    cert, key = d / "cert.pem", d / "key.pem"
    subprocess.run([tool, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True,
                   timeout=60)
    key.chmod(0o600)  # as a site would keep it: Mosquitto, run as root, gets a copy
    return str(cert), str(key)


@pytest.mark.parametrize("backend", BACKENDS)
def test_tls_listener(backend: str, tmp_path: Path, tls_pair: tuple[str, str]) -> None:
    from conftest import free_port

    cert, key = tls_pair
    tls_port = free_port()
    write_users(tmp_path / "users")
    b = start_broker(backend, tmp_path, users_file=str(tmp_path / "users"), tls_port=tls_port,
                     tls_cert=cert, tls_key=key)
    clients = []
    try:
        clients.append(sub := Client(tls_port, tls_ca=cert))
        assert sub.accepted
        sub.subscribe("skeleton/corrected/#")
        clients.append(pub := Client(tls_port, "edge", PASSWORDS["edge"], tls_ca=cert))
        pub.publish("skeleton/corrected/k1", b"over tls")
        assert sub.wait_for("skeleton/corrected/k1") == b"over tls"
        with socket.create_connection((HOST, tls_port), 5) as plain:  # no TLS: no MQTT
            plain.sendall(connect_packet("plain"))
            plain.settimeout(5)
            with contextlib.suppress(OSError):
                assert plain.recv(4) != b"\x20\x02\x00\x00"
    finally:
        for c in clients:
            c.close()
        b.stop()
    if backend == "mosquitto" and os.geteuid() == 0:
        assert not list(tmp_path.glob("edge-mosquitto-*"))  # the key's copy is gone


def test_tls_port_needs_both_files() -> None:
    with pytest.raises(ConfigError, match="tls_cert"):
        broker.check_tls(config.Broker(tls_port=8883))


# ---- limits (amqtt) ------------------------------------------------------------------------

def test_publish_rate_is_limited_per_client(tmp_path: Path) -> None:
    """A remote client flooding PUBLISH is held to max_publish_rate; a loopback one is not;
    what the flooder sends is delayed, not lost; edge/broker counts it."""
    b = start_broker("amqtt", tmp_path, max_publish_rate=50.0, publish_burst=10)
    clients = []
    try:
        clients.append(watch := Client(b.port, TESTER, FIXTURE_PASSWORD))
        watch.subscribe("edge/broker", "skeleton/raw/+")
        clients.append(flood := Client(b.port, "k2", FIXTURE_PASSWORD, bind=OTHER_HOST))
        clients.append(local := Client(b.port, "k1", FIXTURE_PASSWORD))
        for i in range(40):
            local.client.publish("skeleton/raw/k1", str(i))
        for i in range(40):
            flood.client.publish("skeleton/raw/k2", str(i))
        got: dict[str, int] = {"skeleton/raw/k1": 0, "skeleton/raw/k2": 0}
        end = time.monotonic() + 10.0
        while time.monotonic() < end and got["skeleton/raw/k2"] < 40:
            with contextlib.suppress(queue.Empty):
                m = watch.messages.get(timeout=0.5)
                if m.topic in got:
                    got[m.topic] += 1
        assert got == {"skeleton/raw/k1": 40, "skeleton/raw/k2": 40}  # delayed, never lost
        doc = json.loads(watch.wait_for("edge/broker", 5.0,
                                        lambda p: "rate_limited" in json.loads(p)["breaches"]))
        assert doc["breaches"]["rate_limited"] >= 20  # 40 sent, 10 burst, 50/s
    finally:
        for c in clients:
            c.close()
        b.stop()
    assert "over broker.max_publish_rate" in b.log()


def test_connections_per_address_are_limited(tmp_path: Path) -> None:
    b = start_broker("amqtt", tmp_path, max_connections_per_address=3)
    clients = []
    try:
        for _ in range(3):
            clients.append(c := Client(b.port, bind=OTHER_HOST))
            assert c.accepted
        with socket.socket() as fourth:
            fourth.bind((OTHER_HOST, 0))
            fourth.settimeout(5)
            fourth.connect((HOST, b.port))
            with contextlib.suppress(OSError):
                fourth.sendall(connect_packet("fourth"))
                assert fourth.recv(4) == b""  # closed without a CONNACK
        for _ in range(5):  # loopback is exempt
            clients.append(c := Client(b.port))
            assert c.accepted
        clients.append(watch := Client(b.port, TESTER, FIXTURE_PASSWORD))
        watch.subscribe("edge/broker")
        doc = json.loads(watch.wait_for("edge/broker", 5.0,
                                        lambda p: "per_address" in json.loads(p)["breaches"]))
        assert doc["breaches"]["per_address"] == 1
        assert doc["clients"] >= 9
    finally:
        for c in clients:
            c.close()
        b.stop()


# ---- pure parts ----------------------------------------------------------------------------

def test_access_check() -> None:
    pw = users.hash_password("secret", iterations=1000)
    access = users.Access({"cam": users.User("cam", "sensor", "k1", pw)}, allow_anonymous=True)
    assert access.check("cam", "secret") == (access.users["cam"], None)  # type: ignore[index]
    assert access.check("cam", "nope") == (None, users.BAD_CREDENTIALS)
    assert access.check("who", "secret") == (None, users.BAD_CREDENTIALS)
    assert access.check(None, None) == (None, None)
    closed = users.Access(access.users, allow_anonymous=False)
    assert closed.check(None, None) == (None, users.ANONYMOUS_REFUSED)
    assert closed.check("", None) == (None, users.ANONYMOUS_REFUSED)
    assert users.Access(None).check("anyone", "x") == (None, None)  # open


def test_access_load(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):  # never open by accident
        users.Access.load(tmp_path / "none")
    write_users(tmp_path / "users")
    a = users.Access.load(tmp_path / "users", allow_anonymous=False)
    assert not a.open and set(a.users or {}) == set(ACCOUNTS) and not a.allow_anonymous
    (tmp_path / "bad").write_text("x:y\n")
    with pytest.raises(ConfigError, match="bad:1"):
        users.Access.load(tmp_path / "bad")


def test_rules_match_the_issue() -> None:
    cam = users.User("cam1", "sensor", "k1", "")
    daemon = users.User("edge", "daemon", "", "")
    admin = users.User("root", "admin", "", "")
    bridge = users.User("unity1", "bridge", "", "")
    for topic in ("skeleton/raw/k1", "skeleton/corrected/k1", "skeleton/rig/room",
                  "edge/control", "edge/status", "edge/bridges/x"):
        assert not users.may_publish(None, topic)
    for filt in ("skeleton/corrected/#", "skeleton/corrected/k1", "skeleton/raw/+",
                 "skeleton/raw/k1", "skeleton/rig/#", "skeleton/rig/room", "edge/info",
                 "edge/status"):
        assert users.may_subscribe(None, filt), filt
    for filt in ("#", "skeleton/#", "skeleton/raw/#", "edge/control/reply/#", "edge/broker",
                 "$SYS/broker/clients/connected", "edge/+", "edge/bridges/#"):
        assert not users.may_subscribe(None, filt), filt
    assert users.may_publish(cam, "skeleton/raw/k1")
    assert not users.may_publish(cam, "skeleton/raw/k2")
    assert not users.may_publish(cam, "skeleton/raw/+")
    for topic in ("skeleton/corrected/k1", "skeleton/corrected/room", "skeleton/rig/room",
                  "edge/calibration", "edge/bridges/unity1", "edge/status", "edge/info",
                  "edge/control/reply/1"):
        assert users.may_publish(daemon, topic), topic
    assert not users.may_publish(daemon, "skeleton/raw/k1")
    assert users.may_subscribe(daemon, "edge/broker")
    assert users.may_subscribe(daemon, "edge/#")
    assert users.may_publish(admin, "edge/control")
    assert users.may_publish(admin, "edge/bridges/unity1")
    assert not users.may_publish(admin, "skeleton/corrected/k1")
    assert users.may_publish(bridge, "edge/bridges/unity1")
    assert not users.may_publish(bridge, "edge/bridges/other")
    assert not users.may_publish(bridge, "edge/control")
    assert users.may_subscribe(admin, "edge/control/reply/abc")
    assert not users.may_publish(admin, "skeleton/raw/k1")


def test_mosquitto_conf_with_accounts_and_tls() -> None:
    b = config.Broker(tls_port=8883, tls_cert="/etc/edge/cert.pem", tls_key="/etc/edge/key.pem")
    files = broker.MosquittoFiles("/run/x/passwd", "/run/x/acl", allow_anonymous=False)
    conf = broker.mosquitto_conf(b, files).splitlines()
    for line in ("allow_anonymous false", "password_file /run/x/passwd", "acl_file /run/x/acl",
                 "listener 8883 0.0.0.0", "certfile /etc/edge/cert.pem",
                 "keyfile /etc/edge/key.pem"):
        assert line in conf
    assert conf.index("certfile /etc/edge/cert.pem") > conf.index("listener 8883 0.0.0.0")
    assert "user root" not in conf
    conf = broker.mosquitto_conf(b, broker.MosquittoFiles(user="root", certfile="/run/c",
                                                          keyfile="/run/k")).splitlines()
    assert "user root" in conf and "certfile /run/c" in conf and "allow_anonymous true" in conf


def test_mosquitto_files_are_readable_by_mosquitto(tmp_path: Path) -> None:
    write_users(tmp_path / "users")
    access = users.Access.load(tmp_path / "users")
    run = tmp_path / "run"
    run.mkdir(mode=0o700)
    files, written, login = broker.mosquitto._mosquitto_files(config.Broker(), access, run)
    assert files.password_file and files.acl_file and login is not None
    assert len(written) == 2
    text = Path(files.password_file).read_text()
    assert f"{broker.mosquitto.REPORTER}:$7$" in text and "cam1:$7$" in text
    acl = Path(files.acl_file).read_text()
    assert f"user {broker.mosquitto.REPORTER}\ntopic write edge/broker" in acl
    for p in written:
        assert p.stat().st_mode & 0o077 == 0  # private
    if os.geteuid() == 0 and MOSQUITTO is not None:
        import pwd

        uid = pwd.getpwnam("mosquitto").pw_uid
        assert all(p.stat().st_uid == uid for p in written)
        assert run.stat().st_mode & 0o111 == 0o111


def test_mosquitto_log_lines_are_counted() -> None:
    lines = {
        "1797: Client <unknown> disconnected, not authorised.": users.BAD_CREDENTIALS,
        "1797: Client s1-big disconnected due to oversize packet.": "oversize",
        "1797: Client x has exceeded timeout, disconnecting.": "silent",
        "1797: Outgoing messages are being dropped for client y.": "queue_full",
        "1797: New client connected from 127.0.0.1:1 as z (p2, c1, k60).": None,
    }
    for line, kind in lines.items():
        assert broker.mosquitto_breach(line) == kind


def test_edge_broker_lists_the_filters_clients_hold(secure: Secured) -> None:
    """What a daemon in another process needs to solve the rig only for readers: the filters
    held now, a reader's filter listed once it subscribes and gone once it leaves."""
    admin = secure.client("root")
    admin.subscribe("edge/broker")
    reader = secure.client()
    assert reader.subscribe("skeleton/rig/+") == [0]
    admin.wait_for("edge/broker", 12.0,
                   lambda p: "skeleton/rig/+" in (json.loads(p)["filters"] or ()))
    reader.close()
    doc = json.loads(admin.wait_for("edge/broker", 12.0, lambda p: "skeleton/rig/+" not in (
        json.loads(p)["filters"] or ("skeleton/rig/+",))))
    assert "edge/broker" in doc["filters"]  # the admin's own, still held


def test_edge_broker_filters_are_null_when_too_many() -> None:
    from edge.broker import common

    access = users.Access(None, True)
    many = tuple(f"t/{i}" for i in range(common.MAX_FILTERS + 1))
    assert common.report("amqtt", 1, {}, access, 0.0, many)["filters"] is None
    assert common.report("amqtt", 1, {}, access, 0.0, many[:3])["filters"] == list(many[:3])
    assert common.report("mosquitto", 1, {}, access, 0.0)["filters"] is None


def test_token_bucket() -> None:
    b = limits.TokenBucket(rate=10.0, burst=3, now=0.0)
    assert [b.take(0.0) for _ in range(3)] == [0.0, 0.0, 0.0]
    assert b.take(0.0) == pytest.approx(0.1)  # one in debt: 1/rate
    assert b.take(0.1) == pytest.approx(0.1)  # repaid one, took one
    assert b.take(10.0) == 0.0  # refilled, capped at burst
    assert b.tokens == pytest.approx(2.0)


def test_breaches_log_at_a_limited_rate(caplog: pytest.LogCaptureFixture) -> None:
    br = limits.Breaches(logging.getLogger("test.breaches"), every=10.0)
    with caplog.at_level(logging.WARNING, "test.breaches"):
        for i in range(50):
            br.add("rate_limited", "c1 (10.0.0.2)", "too fast", now=i * 0.1)
        br.add("rate_limited", "c2 (10.0.0.3)", "too fast", now=5.0)
        br.add("rate_limited", "c1 (10.0.0.2)", "too fast", now=11.0)
    assert br.snapshot() == {"rate_limited": 52}
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 3, msgs
    assert "c1" in msgs[0] and "c2" in msgs[1] and "49 more" in msgs[2]


def test_framer_counts_publishes() -> None:
    from conftest import publish_packet, subscribe_packet

    f = broker.Framer(1 << 16)
    stream = (publish_packet("a", b"x" * 300) + subscribe_packet("b") + publish_packet("c", b"")
              + b"\xc0\x00")
    for i in range(0, len(stream), 7):
        assert f.feed(stream[i:i + 7]) is None
    assert f.publishes == 2

