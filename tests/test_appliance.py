"""``edge run``: the broker and the daemon in one process, with accounts on; ``--separate``
keeps them as supervised child processes. A real sensor account publishes, an anonymous client
reads the corrected stream, and SIGTERM stops everything."""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import paho.mqtt.client as paho
import pytest
from conftest import BACKENDS, PahoClient, free_port

from edge import config, mqtt
from edge.core import frame, rig, rigframe
from edge.sensors import standin
from edge.supervise import wait_port

PASSWORD = "sensor-password-1"


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _start(tmp_path: Path, backend: str, *extra: str) -> tuple[subprocess.Popen[bytes], int,
                                                                 dict[str, str], Path]:
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[broker]\nusers_file = "{tmp_path / "users"}"\n[http]\nenabled = false\n')
    env = {**os.environ, "STATE_DIRECTORY": str(tmp_path / "state")}
    env.pop("NOTIFY_SOCKET", None)
    base = [sys.executable, "-m", "edge", "--config", str(cfg)]
    subprocess.run([*base, "users", "add", "k1", "--role", "sensor", "--sensor", "k1",
                    "--password", PASSWORD], env=env, check=True, capture_output=True)
    port = free_port()
    log = tmp_path / "log"
    proc = subprocess.Popen([*base, "run", "--backend", backend, "--host", "127.0.0.1",
                             "--port", str(port), "--ws-port", "0", *extra],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env)
    assert wait_port("127.0.0.1", port, 30), log.read_text()
    return proc, port, env, log


def _pump(sensor_client: paho.Client, reader: PahoClient,
          seen: Callable[[paho.MQTTMessage], bool], seconds: float = 20.0) -> None:
    """Publish the stand-in's two bodies at 30 Hz as sensor k1 and hand every message the reader
    gets meanwhile to ``seen``, until it returns True or ``seconds`` pass."""
    stand_in = standin.StandIn(2)
    deadline = time.monotonic() + seconds
    k = 0
    while time.monotonic() < deadline:
        sensor_client.publish("skeleton/raw/k1", frame.serialize(stand_in.frame_at(k / 30)))
        k += 1
        end = time.monotonic() + 1 / 30
        while (left := end - time.monotonic()) > 0:
            try:
                msg = reader.expect(left)
            except queue.Empty:
                break
            if seen(msg):
                return


def _corrected_flow(port: int, log: Path) -> None:
    """A sensor account's raw frames come back corrected to an anonymous reader."""
    reader = PahoClient("127.0.0.1", port)
    sensor_client = mqtt.client(config.Mqtt(host="127.0.0.1", port=port, username="k1",
                                            password=PASSWORD), "test-sensor")
    sensor_client.connect("127.0.0.1", port)
    sensor_client.loop_start()
    try:
        reader.subscribe("skeleton/corrected/k1")
        reader.subscribe("edge/status")
        got: list[frame.Frame] = []
        online = [False]

        def seen(msg: paho.MQTTMessage) -> bool:
            if msg.topic == "edge/status":
                online[0] = online[0] or json.loads(msg.payload).get("online") is True
            else:
                got.append(frame.parse(msg.payload))
            return len(got) >= 30 and online[0]

        _pump(sensor_client, reader, seen)
        assert len(got) >= 30 and online[0], log.read_text()[-3000:]
        assert all(len(f.bodies) == 2 for f in got[-10:])
    finally:
        reader.close()
        sensor_client.loop_stop()
        sensor_client.disconnect()


def _rig_flow(port: int, log: Path) -> None:
    """A reader that subscribes to the rig streams later gets them (in the broker's process the
    daemon solves the rig only while someone subscribes), and forward kinematics from them
    rebuilds the corrected joints of the same ``seq`` within 5 mm."""
    reader = PahoClient("127.0.0.1", port)
    sensor_client = mqtt.client(config.Mqtt(host="127.0.0.1", port=port, username="k1",
                                            password=PASSWORD), "test-rig-sensor")
    sensor_client.connect("127.0.0.1", port)
    sensor_client.loop_start()
    tab = rig.table()
    try:
        reader.subscribe("skeleton/corrected/k1")
        reader.subscribe("skeleton/rig/#")
        corrected: dict[int, frame.Frame] = {}
        rigs: list[rig.RigFrame] = []

        def seen(msg: paho.MQTTMessage) -> bool:
            if msg.topic == "skeleton/rig/k1":
                rigs.append(rigframe.parse(msg.payload))
            else:
                fr = frame.parse(msg.payload)
                corrected[fr.seq] = fr
            return len(rigs) >= 30

        _pump(sensor_client, reader, seen)
        assert len(rigs) >= 30, log.read_text()[-3000:]
        checked = 0
        for rf in rigs:
            fr = corrected.get(rf.seq)
            if fr is None:
                continue
            for body, rb in zip(fr.bodies, rf.bodies, strict=True):
                if body.xyz is None or rb.rot is None or rb.length is None or rb.offset is None:
                    continue
                xyz = rig.fk(tab, rb.rot[None], rb.length[None], rb.offset[None])[0]
                err = np.linalg.norm(xyz[tab.joints] - body.xyz[tab.joints], axis=1).max()
                assert err < 0.005, (rf.seq, err)
                checked += 1
        assert checked >= 20, checked
    finally:
        reader.close()
        sensor_client.loop_stop()
        sensor_client.disconnect()


def _rig_on_demand_flow(port: int, log: Path) -> None:
    """With the daemon in a process of its own, the rig is solved only while someone reads it:
    it learns who subscribes from the broker's edge/broker report (its ``filters``), so
    ``edge/status`` says ``rig`` false, then true once a reader subscribes (and rig frames come),
    then false again once it unsubscribes."""
    reader = PahoClient("127.0.0.1", port)
    sensor_client = mqtt.client(config.Mqtt(host="127.0.0.1", port=port, username="k1",
                                            password=PASSWORD), "test-rig-demand")
    sensor_client.connect("127.0.0.1", port)
    sensor_client.loop_start()
    rig_said: list[bool] = []
    rigs = [0]

    def seen(msg: paho.MQTTMessage) -> bool:
        if msg.topic == "edge/status":
            k1 = json.loads(msg.payload).get("sensors", {}).get("k1")
            if k1 and k1["frames_out"] > 0:
                rig_said.append(bool(k1["rig"]))
        elif msg.topic == "skeleton/rig/k1":
            rigs[0] += 1
        return bool(rig_said) and rig_said[-1] == want and (rigs[0] >= 5 or not want)

    try:
        reader.subscribe("edge/status")
        for want, step in ((False, None), (True, "subscribe"), (False, "unsubscribe")):
            if step == "subscribe":
                reader.subscribe("skeleton/rig/+")
            elif step == "unsubscribe":
                reader.client.unsubscribe("skeleton/rig/+")
            rig_said.clear()
            _pump(sensor_client, reader, seen)
            assert rig_said and rig_said[-1] == want, (step, rig_said, log.read_text()[-2000:])
        assert rigs[0] >= 5
    finally:
        reader.close()
        sensor_client.loop_stop()
        sensor_client.disconnect()


def _stops(proc: subprocess.Popen[bytes], log: Path) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        code = proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        tail = log.read_text()[-2000:]
        raise AssertionError(f"edge run did not stop on SIGTERM: {tail}") from None
    assert code == 0, log.read_text()[-2000:]


def _tune(port: int, tmp_path: Path, log: Path) -> None:
    """``edge tune`` reaches the daemon (as the admin) and is answered."""
    user, password = (tmp_path / "state" / "credentials" / "admin").read_text().strip().split(
        ":", 1)
    admin = mqtt.client(config.Mqtt(host="127.0.0.1", port=port, username=user,
                                    password=password), "test-admin")
    got: queue.Queue[bytes] = queue.Queue()
    admin.on_message = lambda _c, _u, msg: got.put(bytes(msg.payload))
    admin.connect("127.0.0.1", port)
    admin.loop_start()
    try:
        admin.subscribe("edge/control/reply/t1", 0)
        time.sleep(0.3)
        admin.publish("edge/control", json.dumps({"id": "t1", "cmd": "tune",
                                                  "set": {"rate": 50}, "persist": False,
                                                  "reply_to": "edge/control/reply/t1"}), qos=1)
        answer = json.loads(got.get(timeout=10))
        assert answer["status"] == "ok" and answer["data"]["rate"] == 50, answer
    except queue.Empty:
        raise AssertionError(f"no reply to tune: {log.read_text()[-2000:]}") from None
    finally:
        admin.loop_stop()
        admin.disconnect()


@pytest.mark.parametrize("backend", BACKENDS)
def test_run_is_one_process_with_accounts(backend: str, tmp_path: Path) -> None:
    proc, port, _, log = _start(tmp_path, backend)
    try:
        _corrected_flow(port, log)
        _rig_flow(port, log)
        _tune(port, tmp_path, log)
        kids = _children(proc.pid)
        # the broker and the daemon are this process; Mosquitto is its only child
        assert len(kids) == (1 if backend == "mosquitto" else 0), kids
    finally:
        if proc.poll() is None:
            _stops(proc, log)


def test_run_separate_supervises_two_children(tmp_path: Path) -> None:
    proc, port, _, log = _start(tmp_path, "amqtt", "--separate")
    try:
        _corrected_flow(port, log)
        _rig_on_demand_flow(port, log)
        assert len(_children(proc.pid)) == 2
        # the process that stays is the lean supervisor: no click, numpy, paho or amqtt
        assert b"edge.supervise" in Path(f"/proc/{proc.pid}/cmdline").read_bytes()
        assert "numpy" not in Path(f"/proc/{proc.pid}/maps").read_text()
    finally:
        if proc.poll() is None:
            _stops(proc, log)


def test_daemon_thread_restarts_after_a_failure(monkeypatch: pytest.MonkeyPatch) -> None:
    """A daemon that fails is started again (after its backoff); one that returns is done."""
    from edge import appliance, daemon

    calls: list[float] = []

    def run(self: daemon.Daemon) -> int:
        calls.append(time.monotonic())
        if len(calls) == 1:
            raise RuntimeError("injected fault")
        return 0

    monkeypatch.setattr(daemon.Daemon, "run", run)
    worker = appliance.DaemonThread(config.Config(), None)
    worker.start()
    assert worker.thread is not None
    worker.thread.join(10)
    assert not worker.thread.is_alive()
    assert len(calls) == 2 and calls[1] - calls[0] >= 0.5  # Backoff(0.5, 5.0)
    worker.shutdown()
