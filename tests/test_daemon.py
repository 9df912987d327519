"""The live appliance, all real: a broker subprocess (both backends), the daemon subprocess, a
raw publisher and corrected subscribers (paho, mosquitto_sub, WebSockets)."""

from __future__ import annotations

import json
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PASSWORD, BrokerProcess, PahoClient

from edge.cli import cli
from edge.core import frame
from edge.sensors import standin as sensor

RAW = "skeleton/raw/k1"
OUT = "skeleton/corrected/k1"


@dataclass
class DaemonProcess:
    """``python -m edge correct`` against a test broker."""

    proc: subprocess.Popen[bytes]
    config_path: Path
    log_path: Path

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def start_daemon(broker: BrokerProcess, workdir: Path, extra: str = "") -> DaemonProcess:
    cfg = workdir / "daemon.toml"
    if not cfg.exists():
        cfg.write_text("[daemon]\nstatus_interval = 0.5\n" + extra)
    log = workdir / "daemon.log"
    with open(log, "ab") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "edge", "--config", str(cfg), "correct", "--host",
             broker.host, "--port", str(broker.port)],
            stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT)
    return DaemonProcess(proc, cfg, log)


@pytest.fixture
def daemon(broker: BrokerProcess, tmp_path: Path) -> Iterator[DaemonProcess]:
    d = start_daemon(broker, tmp_path)
    yield d
    d.stop()


class Publisher:
    """The sensor stand-in publishing raw frames from a thread, bounded in time."""

    def __init__(self, client: PahoClient, bodies: int = 2, rate: float = 30.0,
                 duration: float = 20.0) -> None:
        self.stop = threading.Event()
        self.thread = threading.Thread(target=sensor.run, args=(client.client, RAW),
                                       kwargs={"bodies": bodies, "rate": rate,
                                               "duration": duration, "stop": self.stop},
                                       daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)


@pytest.fixture
def publisher(broker: BrokerProcess, mqtt_client: Callable[..., PahoClient]
              ) -> Iterator[Callable[..., Publisher]]:
    made: list[Publisher] = []

    def make(**kw: Any) -> Publisher:
        p = Publisher(mqtt_client(broker, user="k1"), **kw)  # the sensor's own account
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


def messages(client: PahoClient, seconds: float, topic: str) -> Iterator[tuple[float, bytes]]:
    """(arrival, payload) of each message on ``topic`` as it comes, for at most ``seconds``."""
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            msg = client.expect(timeout=left)
        except queue.Empty:
            return
        if msg.topic == topic:
            yield time.monotonic(), bytes(msg.payload)


def collect(client: PahoClient, seconds: float, topic: str = OUT
            ) -> list[tuple[float, bytes]]:
    """(arrival, payload) of every message on ``topic`` for ``seconds``."""
    return list(messages(client, seconds, topic))


def wait_for(client: PahoClient, topic: str, timeout: float = 15.0) -> bytes:
    for _, payload in messages(client, timeout, topic):
        return payload
    raise AssertionError(f"nothing on {topic} within {timeout:g} s")


def test_corrected_stream_info_and_status(broker: BrokerProcess, daemon: DaemonProcess,
                                          publisher: Callable[..., Publisher],
                                          mqtt_client: Callable[..., PahoClient]) -> None:
    sub = mqtt_client(broker)
    sub.subscribe("skeleton/corrected/#")
    sub.subscribe("edge/#")
    publisher(bodies=3)
    wait_for(sub, OUT)
    got = collect(sub, 2.0)
    assert len(got) >= 60, daemon.log()  # 60 Hz for 2 s, with room for a loaded machine
    for _, payload in got:
        f = frame.parse(payload)
        assert int(f.extra["src"]) > 0
        assert sorted(b.id for b in f.bodies) == ["1", "2", "3"]
        for b in f.bodies:
            assert b.xyz is not None and np.isfinite(b.xyz).all()
    info_sub = mqtt_client(broker)
    info_sub.subscribe("edge/info")
    info_sub.subscribe("edge/status")
    info = json.loads(wait_for(info_sub, "edge/info", 5.0))  # retained
    assert info["format"] == "SKEL/1" and info["rate"] == 60.0
    assert len(info["topologies"]["kinect_v2"]["joints"]) == 25
    assert ["SpineBase", "SpineMid"] in info["topologies"]["kinect_v2"]["bones"]
    status = json.loads(wait_for(info_sub, "edge/status", 5.0))
    assert status["online"] is True


def test_raw_overlay_mosquitto_sub_and_websockets(broker: BrokerProcess, daemon: DaemonProcess,
                                                  publisher: Callable[..., Publisher],
                                                  mqtt_client: Callable[..., PahoClient]
                                                  ) -> None:
    """An anonymous viewer reads the corrected stream and, for its overlay, the raw one from
    the sensor's own topic; under skeleton/corrected/ there is nothing but corrected frames."""
    ws = mqtt_client(broker, transport="websockets", user=None)
    ws.subscribe("skeleton/corrected/#")
    ws.subscribe("skeleton/raw/+")
    publisher()
    wait_for(ws, OUT)
    assert frame.parse(wait_for(ws, RAW)).bodies
    seen = {ws.expect(5.0).topic for _ in range(40)}
    assert seen <= {OUT, RAW}, seen
    tool = shutil.which("mosquitto_sub")
    if tool is None:
        pytest.skip("mosquitto_sub not installed")
    res = subprocess.run([tool, "-h", broker.host, "-p", str(broker.port), "-t", OUT, "-C", "5",
                          "-W", "10"], capture_output=True, timeout=15, check=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count(b"SKEL/1 seq=") == 5


def test_bad_frames_are_dropped_counted_and_the_stream_goes_on(
        broker: BrokerProcess, daemon: DaemonProcess, publisher: Callable[..., Publisher],
        mqtt_client: Callable[..., PahoClient]) -> None:
    sub = mqtt_client(broker)
    sub.subscribe("skeleton/corrected/#")
    sub.subscribe("edge/status")
    publisher()
    wait_for(sub, OUT)
    bad = mqtt_client(broker, user="k1")
    junk = [b"\x00\xff garbage", b"SKEL/1 seq=1 t=0\nbody 1\nHead 0 0", b"SKEL/1 seq=x t=1\n",
            b"SKEL/1 seq=1 t=0\nbody 1\nHead 0 0 nan T\n", b"SKEL/1 seq=1 t=0\n" + b"x" * 60000]
    for payload in junk:
        bad.publish(RAW, payload)
    got = collect(sub, 1.5)
    assert len(got) >= 45
    for _, payload in got:
        frame.parse(payload)  # nothing malformed ever comes out
    deadline = time.monotonic() + 5
    dropped: dict[str, int] = {}
    while time.monotonic() < deadline and sum(dropped.values()) < len(junk):
        msg = sub.expect(timeout=5)
        if msg.topic == "edge/status":
            dropped = json.loads(msg.payload)["dropped"]
    assert sum(dropped.values()) >= len(junk), dropped
    assert "dropped" in daemon.log()


def test_daemon_survives_a_broker_restart(broker: BrokerProcess, daemon: DaemonProcess,
                                          publisher: Callable[..., Publisher],
                                          mqtt_client: Callable[..., PahoClient]) -> None:
    sub = mqtt_client(broker)
    sub.subscribe(OUT)
    publisher(duration=5.0)
    wait_for(sub, OUT)
    publisher_lost = broker.stop()
    assert publisher_lost == 0
    broker.start()
    sub2 = mqtt_client(broker)
    sub2.subscribe(OUT)
    p2 = mqtt_client(broker, user="k1")
    stop = threading.Event()
    t = threading.Thread(target=sensor.run, args=(p2.client, RAW),
                         kwargs={"duration": 15.0, "stop": stop}, daemon=True)
    t.start()
    try:
        wait_for(sub2, OUT, timeout=20.0)  # resumed, same daemon process
        assert daemon.proc.poll() is None
    finally:
        stop.set()
        t.join(5)


def test_will_says_offline_when_the_daemon_dies(broker: BrokerProcess, tmp_path: Path,
                                                mqtt_client: Callable[..., PahoClient]) -> None:
    d = start_daemon(broker, tmp_path)
    sub = mqtt_client(broker)
    sub.subscribe("edge/status")
    assert json.loads(wait_for(sub, "edge/status"))["online"] is True
    d.proc.kill()
    d.proc.wait()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        msg = sub.expect(timeout=30)
        if json.loads(msg.payload).get("online") is False:
            return
    raise AssertionError("no offline will")


def test_status_tune_and_persist(broker: BrokerProcess, daemon: DaemonProcess,
                                 publisher: Callable[..., Publisher],
                                 mqtt_client: Callable[..., PahoClient]) -> None:
    sub = mqtt_client(broker)
    sub.subscribe(OUT)
    publisher(bodies=2)
    wait_for(sub, OUT)
    time.sleep(1.2)  # a status interval with traffic
    runner = CliRunner()
    conn = ["--host", broker.host, "--port", str(broker.port)]
    admin = [*conn, "--user", "admin", "--password", PASSWORD]  # tune needs the admin
    r = runner.invoke(cli, ["status", *conn, "--json"])
    assert r.exit_code == 0, r.output
    st = json.loads(r.output)
    assert st["healthy"] and st["status"]["sensors"]["k1"]["bodies"] == 2
    assert st["status"]["sensors"]["k1"]["in_hz"] > 10
    # the output clock follows the sensor's frames (edge.core.clock; tests/test_clock.py)
    assert st["status"]["clock"]["follows"] == "k1"
    assert "after k1's frames" in runner.invoke(cli, ["status", *conn]).output
    r = runner.invoke(cli, ["tune", *conn, "process_noise=2.5"])
    assert r.exit_code != 0 and "admin" in r.output  # anonymous: refused, and told why
    r = runner.invoke(cli, ["tune", *admin, "process_noise=2.5", "gate=4"])
    assert r.exit_code == 0, r.output
    assert "process_noise = 2.5" in r.output
    text = daemon.config_path.read_text()
    assert "process_noise = 2.5" in text and "status_interval = 0.5" in text
    r = runner.invoke(cli, ["tune", *admin, "process_noise=-1"])
    assert r.exit_code != 0 and "pipeline.process_noise" in r.output
    r = runner.invoke(cli, ["tune", *admin, "--show"])
    assert "process_noise = 2.5" in r.output and "gate = 4.0" in r.output
    wait_for(sub, OUT, timeout=2.0)  # the output never stopped


def test_status_unreachable_names_host_port_and_cause() -> None:
    from conftest import free_port

    port = free_port()
    r = CliRunner().invoke(cli, ["status", "--host", "127.0.0.1", "--port", str(port)])
    assert r.exit_code == 2
    assert f"127.0.0.1:{port}" in r.output and "refused" in r.output.lower()


def _jitter(frames: list[tuple[float, bytes]]) -> float:
    """Mean |second difference| of every joint over consecutive frames, m."""
    xyz = []
    for _, payload in frames:
        f = frame.parse(payload)
        live = sorted((b for b in f.bodies if b.xyz is not None), key=lambda b: b.id)
        if len(live) == 1 and live[0].xyz is not None:
            xyz.append(live[0].xyz)
    x = np.array(xyz)
    return float(np.linalg.norm(x[2:] - 2 * x[1:-1] + x[:-2], axis=-1).mean())


@pytest.mark.parametrize("broker", ["amqtt"], indirect=True)
def test_tuning_the_smoothing_changes_jitter_and_survives_a_restart(
        broker: BrokerProcess, tmp_path: Path, publisher: Callable[..., Publisher],
        mqtt_client: Callable[..., PahoClient]) -> None:
    d = start_daemon(broker, tmp_path)
    try:
        sub = mqtt_client(broker)
        sub.subscribe(OUT)
        publisher(bodies=1, duration=30.0)
        wait_for(sub, OUT)
        conn = ["--host", broker.host, "--port", str(broker.port), "--user", "admin",
                "--password", PASSWORD]
        runner = CliRunner()
        r = runner.invoke(cli, ["tune", *conn, "process_noise=40", "noise_tracked=0.002",
                                "blend=0"])
        assert r.exit_code == 0, r.output
        time.sleep(0.5)
        loose = _jitter(collect(sub, 2.5))
        r = runner.invoke(cli, ["tune", *conn, "process_noise=0.05", "noise_tracked=0.03",
                                "blend=0.1"])
        assert r.exit_code == 0, r.output
        time.sleep(1.0)  # the change is live within a second
        tight = _jitter(collect(sub, 2.5))
        assert tight < 0.7 * loose, (tight, loose)
        d.stop()
        d = start_daemon(broker, tmp_path)  # same config file
        sub.subscribe("edge/info")
        deadline = time.monotonic() + 15
        info: dict[str, Any] = {}
        while time.monotonic() < deadline and info.get("pipeline", {}).get("blend") != 0.1:
            msg = sub.expect(timeout=15)
            if msg.topic == "edge/info":
                info = json.loads(msg.payload)
        assert info["pipeline"]["process_noise"] == 0.05
        assert info["pipeline"]["blend"] == 0.1
    finally:
        d.stop()


def test_the_daemon_stops_cleanly_when_the_broker_went_first(
        broker: BrokerProcess, monkeypatch: pytest.MonkeyPatch) -> None:
    """Stopped together with its broker (``edge run --separate``), the daemon's last "offline"
    status may find the connection gone; paho then raises from ``is_published``. The fault is
    injected there; the daemon must still stop with exit code 0 (its will says offline)."""
    import paho.mqtt.client as paho

    from edge import accounts, config, daemon

    cfg = accounts.daemon_config(config.with_overrides(
        config.Config(), {"mqtt.host": broker.host, "mqtt.port": str(broker.port)}))
    d = daemon.Daemon(cfg)
    got: list[int] = []
    runner = threading.Thread(target=lambda: got.append(d.run()), daemon=True)
    runner.start()
    deadline = time.monotonic() + 10.0
    while not d.connected and time.monotonic() < deadline:
        time.sleep(0.05)
    assert d.connected

    def lost(self: paho.MQTTMessageInfo) -> bool:
        raise RuntimeError("Message publish failed: The connection was lost.")

    monkeypatch.setattr(paho.MQTTMessageInfo, "is_published", lost)
    d.stop()
    runner.join(10.0)
    assert got == [0]
