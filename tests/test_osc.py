"""Live: the rig stream beside the corrected stream, and ``edge osc`` into a python-osc server.

All real: a broker subprocess, the daemon subprocess, the sensor stand-in, ``edge osc`` as a
subprocess, and a python-osc UDP server on loopback listening to it.
"""

from __future__ import annotations

import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import BACKENDS, PASSWORD, BrokerProcess, PahoClient
from test_daemon import Publisher, start_daemon
from test_discovery import Netns, netns

from edge import ask, config
from edge.core import frame, rig, rigframe
from edge.sensors import standin

pythonosc = pytest.importorskip("pythonosc")
from pythonosc import dispatcher, osc_server  # noqa: E402

__all__ = ["netns"]  # a fixture used here

RAW = "skeleton/raw/k1"
OUT = "skeleton/corrected/k1"
RIG = "skeleton/rig/k1"
TAB = rig.table()
Got = list[tuple[float, str, tuple[Any, ...]]]  # (arrival, address, values)
ADDRESSES = {f"/tracking/trackers/{n}/{k}" for n in [*"12345678", "head"]
             for k in ("position", "rotation")}


@pytest.fixture(params=BACKENDS)
def broker(request: pytest.FixtureRequest, broker_factory: Callable[..., BrokerProcess],
           tmp_path: Path) -> BrokerProcess:
    """The fixture's broker with its accounts (sensor k1, admin), per backend."""
    return broker_factory(request.param)


@pytest.fixture
def amqtt_broker(broker_factory: Callable[..., BrokerProcess]) -> BrokerProcess:
    return broker_factory("amqtt")


def test_rig_stream_rebuilds_the_corrected_stream(broker: BrokerProcess, tmp_path: Path,
                                                  mqtt_client: Callable[..., PahoClient]
                                                  ) -> None:
    """What a client does: subscribe both streams, rebuild the joints from RIG/1 (rotations and
    the per-frame lengths), compare frame by frame (paired by seq)."""
    d = start_daemon(broker, tmp_path)
    sub = mqtt_client(broker)
    sub.subscribe(OUT)
    sub.subscribe(RIG)
    pub = Publisher(mqtt_client(broker, user="k1"), bodies=2, duration=12.0)
    try:
        _compare(sub)
    finally:
        pub.close()
        d.stop()


def _compare(sub: PahoClient) -> None:
    corrected: dict[int, frame.Frame] = {}
    rigs: dict[int, rig.RigFrame] = {}
    end = time.monotonic() + 20.0
    while time.monotonic() < end and len(set(corrected) & set(rigs)) < 180:
        try:
            msg = sub.expect(timeout=1.0)
        except queue.Empty:
            continue
        if msg.topic == OUT:
            fr = frame.parse(msg.payload)
            corrected[fr.seq] = fr
        elif msg.topic == RIG:
            rf = rigframe.parse(msg.payload)
            rigs[rf.seq] = rf
    pairs = sorted(set(corrected) & set(rigs))
    assert len(pairs) >= 180, f"{len(corrected)} corrected, {len(rigs)} rig frames"
    worst, bodies = 0.0, 0
    for seq in pairs:
        fr, rf = corrected[seq], rigs[seq]
        assert [b.id for b in fr.bodies] == [b.id for b in rf.bodies]
        for b, rb in zip(fr.bodies, rf.bodies, strict=True):
            if b.xyz is None or rb.rot is None or rb.length is None or rb.offset is None:
                continue
            xyz = rig.fk(TAB, rb.rot[None], rb.length[None], rb.offset[None])[0]
            worst = max(worst, float(np.linalg.norm(xyz[TAB.joints] - b.xyz[TAB.joints],
                                                    axis=1).max()))
            bodies += 1
    assert bodies >= 300
    assert worst < 0.005, f"rebuilt joints off by {worst * 1000:.2f} mm"


class OscServer:
    """A python-osc UDP server on a free loopback port, keeping (arrival, address, values)."""

    def __init__(self) -> None:
        self.got: Got = []
        self.lock = threading.Lock()
        d = dispatcher.Dispatcher()
        d.set_default_handler(self._take)
        self.server = osc_server.ThreadingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = int(self.server.server_address[1])
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def _take(self, address: str, *values: Any) -> None:
        with self.lock:
            self.got.append((time.monotonic(), address, values))

    def since(self, t0: float, t1: float = float("inf")) -> Got:
        with self.lock:
            return [g for g in self.got if t0 <= g[0] < t1]

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def osc() -> Iterator[OscServer]:
    s = OscServer()
    yield s
    s.close()


def _bridge(broker: BrokerProcess, port: int, tmp: Path, duration: float,
            login: tuple[str, ...] = ("--user", "admin", "--password", PASSWORD)
            ) -> subprocess.Popen[bytes]:
    """``edge osc`` as a subprocess; by default as the fixture's admin, who may publish the
    bridge's own entry on ``edge/bridges/<id>``."""
    cfg = tmp / "osc.toml"
    cfg.write_text("")
    log = open(tmp / "osc.log", "ab")  # noqa: SIM115 - the process owns it
    return subprocess.Popen(
        [sys.executable, "-m", "edge", "--config", str(cfg), "osc", "--host", broker.host,
         "--port", str(broker.port), "--target", f"127.0.0.1:{port}", "--stream", "k1",
         "--duration", str(duration), *login],
        stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)


def _wait_for_trackers(osc: OscServer, t0: float, timeout: float) -> float:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = osc.since(t0)
        if got:
            return got[0][0]
        time.sleep(0.05)
    raise AssertionError(f"no OSC message within {timeout:g} s")


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.slow
def test_bridge_sends_vrchat_trackers(amqtt_broker: BrokerProcess, osc: OscServer,
                                      tmp_path: Path, mqtt_client: Callable[..., PahoClient]
                                      ) -> None:
    d = start_daemon(amqtt_broker, tmp_path)
    pub = Publisher(mqtt_client(amqtt_broker, user="k1"), bodies=1, duration=25.0)
    proc = _bridge(amqtt_broker, osc.port, tmp_path, 14.0)
    mq = config.Mqtt(host=amqtt_broker.host, port=amqtt_broker.port, username="admin",
                     password=PASSWORD)  # edge/bridges/# is the daemon's and admins' to read
    try:
        first = _wait_for_trackers(osc, 0.0, 15.0)
        t0 = first + 1.0
        time.sleep(max(0.0, t0 + 3.0 - time.monotonic()))
        window = osc.since(t0, t0 + 3.0)
        assert {a for _, a, _ in window} == ADDRESSES
        hip = [g for g in window if g[1] == "/tracking/trackers/1/position"]
        rate = (len(hip) - 1) / (hip[-1][0] - hip[0][0])
        # 60 Hz; a loaded machine (the suite beside other work) may stall a few ticks, which
        # the send grid skips rather than bursts: never above the rate, rarely far below it
        assert 50.0 <= rate <= 62.0, f"{rate:.1f} Hz"
        values = np.array([v for _, _, v in window], dtype=float)
        assert values.shape[1] == 3 and np.isfinite(values).all()
        pos = {n: np.array([v for _, a, v in window if a == f"/tracking/trackers/{n}/position"])
               for n in ("1", "3", "4", "head")}
        feet = np.concatenate((pos["3"][:, 1], pos["4"][:, 1]))
        assert np.abs(feet).max() < 0.25  # ankles near the floor (y = 0)
        assert pos["1"][:, 1].min() > feet.max() + 0.3  # the hip above them
        assert pos["head"][:, 1].min() > pos["1"][:, 1].max()
        snap = ask.fetch(mq, 3.0)
        entries = [b for b in snap.bridges.values() if b.get("kind") == "osc"]
        assert entries and entries[0]["target"] == f"127.0.0.1:{osc.port}"
        assert entries[0]["stream"] == OUT
        assert proc.wait(20) == 0
        assert not ask.fetch(mq, 2.0).bridges  # cleared on the way out
    finally:
        _stop(proc)
        pub.close()
        d.stop()


@pytest.mark.slow
def test_bridge_survives_the_body_leaving_and_a_broker_restart(
        amqtt_broker: BrokerProcess, osc: OscServer, tmp_path: Path,
        mqtt_client: Callable[..., PahoClient]) -> None:
    d = start_daemon(amqtt_broker, tmp_path)
    pub = Publisher(mqtt_client(amqtt_broker, user="k1"), bodies=1, duration=25.0)
    proc = _bridge(amqtt_broker, osc.port, tmp_path, 60.0)
    try:
        _wait_for_trackers(osc, 0.0, 15.0)
        pub.close()  # the body leaves
        left = time.monotonic()
        time.sleep(2.5)
        # the daemon says "lost" 0.5 s (pipeline.timeout) after the last raw frame
        assert not osc.since(left + 1.5), "trackers still sent after the body left"
        assert proc.poll() is None
        amqtt_broker.stop()
        time.sleep(1.0)
        amqtt_broker.start()
        client = mqtt_client(amqtt_broker, user="k1")
        stop = threading.Event()
        t = threading.Thread(target=standin.run, args=(client.client, RAW),
                             kwargs={"bodies": 1, "duration": 20.0, "stop": stop}, daemon=True)
        t.start()
        try:
            back = time.monotonic()
            _wait_for_trackers(osc, back, 25.0)  # the same bridge, the body back
            assert proc.poll() is None
            assert d.proc.poll() is None
        finally:
            stop.set()
            t.join(5)
    finally:
        _stop(proc)
        pub.close()
        d.stop()


_FAKE_VRCHAT = """
import json, socket, sys, threading
from http.server import BaseHTTPRequestHandler, HTTPServer
import zeroconf
addr = sys.argv[1]
class Handler(BaseHTTPRequestHandler):
    def do_GET(self):
        info = {"NAME": "VRChat-Client-EDGE01", "OSC_IP": addr, "OSC_PORT": 9123,
                "OSC_TRANSPORT": "UDP"}
        body = json.dumps(info if "HOST_INFO" in self.path else {}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)
    def log_message(self, *args):
        pass
srv = HTTPServer((addr, 0), Handler)
threading.Thread(target=srv.serve_forever, daemon=True).start()
zc = zeroconf.Zeroconf(interfaces=[addr])
info = zeroconf.ServiceInfo("_oscjson._tcp.local.", "VRChat-Client-EDGE01._oscjson._tcp.local.",
                            addresses=[socket.inet_aton(addr)], port=srv.server_address[1],
                            server="vrchat-edge01.local.")
zc.register_service(info)
print("registered", flush=True)
sys.stdin.read()
zc.unregister_service(info)
zc.close()
"""


def test_osc_finds_vrchat_by_oscquery(netns: Netns) -> None:
    """Zero configuration: VRChat (a stand-in advertising _oscjson._tcp and answering
    HOST_INFO) in one network namespace, the bridge's lookup in the other."""
    pytest.importorskip("zeroconf")
    root = Path(__file__).resolve().parents[1]
    look = [sys.executable, "-c", "from edge import osc; print(osc.find_vrchat(1.0))"]
    none = netns.run(netns.b, *look, timeout=30, cwd=root)
    assert none.stdout.strip() == "None", none
    fake = subprocess.Popen(["ip", "netns", "exec", netns.a, sys.executable, "-c", _FAKE_VRCHAT,
                             netns.addr_a], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=root)
    try:
        assert fake.stdout is not None
        line = fake.stdout.readline()
        assert line.startswith("registered"), (line, fake.stderr and fake.stderr.read())
        look[-1] = "from edge import osc; print(osc.find_vrchat(5.0))"
        found = netns.run(netns.b, *look, timeout=30, cwd=root)
        assert found.stdout.strip() == f"('{netns.addr_a}', 9123)", found
    finally:
        assert fake.stdin is not None
        fake.stdin.close()
        try:
            fake.wait(10)
        except subprocess.TimeoutExpired:
            fake.kill()
            fake.wait()


def test_bridge_without_an_account_on_a_broker_with_accounts(
        broker_factory: Callable[..., BrokerProcess], osc: OscServer, tmp_path: Path) -> None:
    """Anonymous may read but not publish: the broker refuses the bridge's will on
    edge/bridges/<id>; the bridge goes on without its entry and sends the trackers."""
    from edge import mqtt, users

    path = tmp_path / "users"
    users.add(path, "edged", "daemon", "", "daemon-secret")
    users.add(path, "k1", "sensor", "k1", "sensor-secret")
    b = broker_factory("amqtt", users_file=str(path))
    d = start_daemon(b, tmp_path, '[mqtt]\nusername = "edged"\npassword = "daemon-secret"\n')
    pub = mqtt.client(config.Mqtt(host=b.host, port=b.port, username="k1",
                                  password="sensor-secret"), "standin")
    pub.connect(b.host, b.port)
    pub.loop_start()
    stop = threading.Event()
    t = threading.Thread(target=standin.run, args=(pub, RAW),
                         kwargs={"bodies": 1, "duration": 25.0, "stop": stop}, daemon=True)
    t.start()
    proc = _bridge(b, osc.port, tmp_path, 20.0, login=())
    try:
        _wait_for_trackers(osc, 0.0, 20.0)
        assert proc.poll() is None
        assert not ask.fetch(config.Mqtt(host=b.host, port=b.port), 2.0).bridges
        assert "without the edge/bridges/" in (tmp_path / "osc.log").read_text()
    finally:
        _stop(proc)
        stop.set()
        t.join(5)
        pub.loop_stop()
        pub.disconnect()
        d.stop()


class Sink:
    """Stands in for python-osc's client: keeps what would be sent."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, list[float]]] = []

    def send_message(self, address: str, values: list[float]) -> None:
        self.sent.append((address, values))


def _standing(dx: float, bid: str) -> frame.Body:
    """A tracked body from the bundled recording, moved ``dx`` m along x."""
    from edge.core import recording

    rec = next(iter(recording.read(Path(__file__).parent / "data"
                                   / "Ges01_wavehand.corrected.jsonl")))
    b = frame.parse(rec.payload).bodies[0]
    assert b.xyz is not None and b.state is not None
    return frame.Body(bid, b.xyz + np.array([dx, 0.0, 0.0]), b.state)


def test_bridge_follows_the_nearest_or_the_named_body_and_lets_go() -> None:
    from edge import osc as bridge

    near, far = _standing(0.0, "near"), _standing(1.5, "far")
    opts = bridge.Options(calibrate=0.1, kinds=("hip", "feet"))
    b = bridge.Bridge(config.Mqtt(), opts, ("127.0.0.1", 9), sender=Sink())
    for k in range(12):
        b.push(frame.Frame(k, k / 60, (far, near)), time.monotonic())
    assert b.pose is not None and b.pose.body == "near" and b.space is not None
    b.push(frame.Frame(12, 12 / 60, (_standing(-2.0, "nearer"), far, near)), time.monotonic())
    assert b.pose is not None and b.pose.body == "near"  # kept while it stays
    assert b.send(time.monotonic())
    sink = b.sender
    assert isinstance(sink, Sink)
    assert {a for a, _ in sink.sent} == {f"/tracking/trackers/{n}/{k}"
                                         for n in ("1", "3", "4", "head")
                                         for k in ("position", "rotation")}
    b.push(frame.Frame(13, 13 / 60, (frame.Body("near"), far)), time.monotonic())
    assert b.pose is not None and b.pose.body == "far"  # lost: the next nearest
    b.push(frame.Frame(14, 14 / 60, ()), time.monotonic())
    assert b.pose is None and not b.send(time.monotonic())  # nobody: nothing sent

    named = bridge.Bridge(config.Mqtt(), bridge.Options(body="far"), ("127.0.0.1", 9),
                          sender=Sink())
    named.push(frame.Frame(1, 0.0, (near, far)), time.monotonic())
    assert named.pose is not None and named.pose.body == "far"
    named.push(frame.Frame(2, 1 / 60, (near,)), time.monotonic())
    assert named.pose is None
