"""Secure by default, one clean topic tree, no poison frames (issue 13): ``edge run`` and
``edge demo`` as real subprocesses on both backends, real paho clients, loopback only.

Each appliance gets a state directory of its own (``$XDG_STATE_HOME``), where edge keeps its own
accounts' passwords, and a users file path in the test's directory.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import BACKENDS, HOST, MOSQUITTO, PahoClient, free_port
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from edge import accounts, ask, config, supervise, users
from edge.cli import cli
from edge.core import frame
from edge.sensors import standin

BENCH_PASSWORD = "bench-password"


@dataclass
class Appliance:
    """``python -m edge --config C run|demo`` on free loopback ports."""

    proc: subprocess.Popen[bytes]
    config_path: Path
    log_path: Path
    port: int
    ws_port: int
    state: Path
    env: dict[str, str] = field(default_factory=dict)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return self.proc.returncode

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def client(self, user: str | None = None, password: str = "") -> PahoClient:
        return PahoClient(HOST, self.port, user=user, password=password)

    def admin(self) -> tuple[str, str]:
        login = accounts.read_login(self.state / "edge" / "credentials" / "admin")
        assert login is not None, self.log()
        return login


def write_config(path: Path, backend: str, users_file: Path, extra: str = "") -> Path:
    lines = ["[http]", "enabled = false", "", "[daemon]", "status_interval = 0.5", "",
             "[broker]", f'users_file = "{users_file}"']
    if backend == "mosquitto" and MOSQUITTO:
        lines.append(f'mosquitto_bin = "{MOSQUITTO}"')
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


def start(workdir: Path, backend: str, config_path: Path, command: str = "run",
          *args: str) -> Appliance:
    if backend == "mosquitto" and MOSQUITTO is None:
        pytest.skip("mosquitto not installed")
    state = workdir / "state"
    env = {k: v for k, v in os.environ.items() if k != "STATE_DIRECTORY"}
    env["XDG_STATE_HOME"] = str(state)
    port, ws_port = free_port(), free_port()
    log = workdir / f"{command}.log"
    with open(log, "ab") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "edge", "--config", str(config_path), command, "--backend",
             backend, "--host", HOST, "--port", str(port), "--ws-port", str(ws_port), *args],
            stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
            start_new_session=True)
    app = Appliance(proc, config_path, log, port, ws_port, state, env)
    if not supervise.wait_port(HOST, port, 20.0):
        app.stop()
        raise AssertionError(f"edge {command} did not listen:\n{app.log()}")
    return app


def online(app: Appliance, timeout: float = 20.0) -> None:
    """Until the daemon says online on edge/status (anonymous may read it)."""
    c = app.client()
    try:
        c.subscribe("edge/status")
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            try:
                msg = c.expect(left)
            except queue.Empty:
                break
            if json.loads(msg.payload).get("online") and json.loads(msg.payload).get(
                    "connected"):
                return
        raise AssertionError(f"the daemon never said online:\n{app.log()}")
    finally:
        c.close()


def drain(c: PahoClient, seconds: float) -> list[tuple[float, str, bytes]]:
    out, end = [], time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            m = c.expect(left)
        except queue.Empty:
            break
        out.append((time.monotonic(), m.topic, bytes(m.payload)))
    return out


# ---- edge run with nothing configured ------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_edge_run_default_is_secure_and_finds_its_own_accounts(backend: str,
                                                               tmp_path: Path) -> None:
    """No users file: the first start makes one (and the admin, and the daemon's account);
    anonymous clients publish raw frames, a forged corrected frame and a control request, and
    none comes back; the admin login found on the box works; the daemon needs no setting."""
    users_file = tmp_path / "etc" / "users"
    cfg = write_config(tmp_path / "edge.toml", backend, users_file)
    app = start(tmp_path, backend, cfg)
    try:
        online(app)
        assert users_file.exists()
        assert stat.S_IMODE(users_file.stat().st_mode) == 0o640
        creds = app.state / "edge" / "credentials"
        assert stat.S_IMODE(creds.stat().st_mode) == 0o750
        for f in ("admin", accounts.DAEMON):
            assert stat.S_IMODE((creds / f).stat().st_mode) == 0o640
        name, password = app.admin()
        assert f"made the admin account 'admin': password {password}" in app.log()
        assert "users add kinect1 --role sensor --sensor kinect1" in app.log()
        assert accounts.DAEMON not in users.load(users_file)  # edge's own, never in the file

        watch = app.client()  # anonymous: may read both streams
        watch.subscribe("skeleton/corrected/#")
        watch.subscribe("skeleton/raw/+")
        admin = app.client(name, password)
        admin.subscribe("edge/control/reply/#")
        anon = app.client()
        intruder = standin.StandIn(1)
        for k in range(15):
            anon.publish("skeleton/raw/intruder", frame.serialize(intruder.frame_at(k / 30)))
            time.sleep(1 / 30)
        anon.publish("skeleton/corrected/forged", b"SKEL/1 seq=1 t=0\nbody 1\n")
        anon.publish("edge/control", json.dumps({"id": "anon", "cmd": "tune",
                                                 "set": {"process_noise": "7"},
                                                 "reply_to": "edge/control/reply/anon"}))
        # the admin's own request goes through: the path works, only the anonymous one failed
        mcfg = config.Mqtt(host=HOST, port=app.port, username=name, password=password)
        reply = ask.request(mcfg, {"cmd": "show"}, timeout=5.0)
        assert reply["status"] == "ok"
        assert reply["data"]["process_noise"] == config.Pipeline().process_noise
        got = drain(watch, 1.0)
        assert not got, [(t, p[:40]) for _, t, p in got]
        assert not [p for _, t, p in drain(admin, 0.3) if b'"anon"' in p]

        # client commands on the box find the admin login by themselves…
        env = {"XDG_STATE_HOME": str(app.state)}
        runner = CliRunner()
        r = runner.invoke(cli, ["--config", str(cfg), "tune", "--show", "--host", HOST,
                                "--port", str(app.port)], env=env)
        assert r.exit_code == 0, r.output
        assert f"process_noise = {config.Pipeline().process_noise}" in r.output
        # …and say what to do when they cannot read it
        r = runner.invoke(cli, ["--config", str(cfg), "tune", "--show", "--host", HOST,
                                "--port", str(app.port)],
                          env={"XDG_STATE_HOME": str(tmp_path / "elsewhere")})
        assert r.exit_code != 0
        assert "group edge" in r.output and "--user" in r.output
        for c in (watch, admin, anon):
            c.close()
    finally:
        app.stop()
    second = start(tmp_path, backend, cfg)  # the next start shows no password again
    try:
        online(second)
    finally:
        second.stop()
    assert second.log().count("password") == app.log().count("password")


def test_an_unwritable_users_file_path_falls_back_to_the_state_directory(tmp_path: Path
                                                                         ) -> None:
    (tmp_path / "not-a-dir").write_text("")
    b = config.Broker(users_file=str(tmp_path / "not-a-dir" / "users"))
    os.environ["XDG_STATE_HOME"], saved = str(tmp_path / "st"), os.environ["XDG_STATE_HOME"]
    try:
        setup = accounts.ensure(b)
        assert setup.users_file == tmp_path / "st" / "edge" / "users"
        assert setup.created and setup.admin is not None
        assert accounts.users_path(b) == setup.users_file
        again = accounts.ensure(b)
        assert not again.created and again.admin is None  # idempotent: nothing new
        access = accounts.access(b)
        assert access.users is not None
        assert access.users[accounts.DAEMON].role == "daemon"
        assert access.check("admin", setup.admin[1])[1] is None
        daemon_pw = accounts.read_login(tmp_path / "st" / "edge" / "credentials" /
                                        accounts.DAEMON)
        assert daemon_pw is not None
        assert access.check(*daemon_pw)[0] == access.users[accounts.DAEMON]
        cfg = accounts.daemon_config(config.Config(broker=b))
        assert (cfg.mqtt.username, cfg.mqtt.password) == daemon_pw
        admin = accounts.admin_config(config.Config(broker=b))
        assert admin.mqtt.username == "admin"
        remote = config.Config(broker=b, mqtt=config.Mqtt(host="192.0.2.7"))
        assert accounts.admin_config(remote).mqtt.username == ""  # only on the box itself
        assert accounts.standin(b, "cam") is not None
        assert "_edge-standin-cam" in accounts.access(b).users  # type: ignore[operator]
        with pytest.raises(config.ConfigError, match="edge's own"):
            users.add(setup.users_file, "_edge-daemon", "daemon", "", "x")
        opened = accounts.ensure(config.Broker(open=True))
        assert opened.open and accounts.access(config.Broker(open=True)).open
    finally:
        os.environ["XDG_STATE_HOME"] = saved


# ---- the check of the issue: a bench sensor, 20 anonymous subscribers --------------------

class Feed:
    """A sensor at 30 Hz from a thread, on its own account; ``t()`` is its clock now."""

    def __init__(self, app: Appliance, name: str = "bench", password: str = BENCH_PASSWORD,
                 seconds: float = 120.0) -> None:
        self.client = app.client(name, password)
        self.topic = f"skeleton/raw/{name}"
        self.stand_in = standin.StandIn(2)
        self.lock = threading.Lock()
        self.start = time.monotonic()
        self.stopped = threading.Event()
        self.seconds = seconds
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def t(self) -> float:
        return time.monotonic() - self.start

    def frame(self) -> frame.Frame:
        with self.lock:
            return self.stand_in.frame_at(self.t())

    def _run(self) -> None:
        sent = 0
        while not self.stopped.is_set() and self.t() < self.seconds:  # bounded
            self.client.publish(self.topic, frame.serialize(self.frame()))
            sent += 1
            self.stopped.wait(max(0.0, self.start + sent / 30.0 - time.monotonic()))

    def close(self) -> None:
        self.stopped.set()
        self.thread.join(5)
        self.client.close()


def bench_appliance(workdir: Path, backend: str) -> Appliance:
    cfg = write_config(workdir / "edge.toml", backend, workdir / "users")
    r = CliRunner().invoke(cli, ["--config", str(cfg), "users", "add", "bench", "--role",
                                 "sensor", "--sensor", "bench", "--password", BENCH_PASSWORD])
    assert r.exit_code == 0, r.output
    app = start(workdir, backend, cfg)
    online(app)
    return app


@pytest.mark.parametrize("backend", BACKENDS)
def test_bench_sensor_20_anonymous_subscribers_at_60_hz(backend: str, tmp_path: Path) -> None:
    app = bench_appliance(tmp_path, backend)
    subs: list[PahoClient] = []
    feed = None
    try:
        for _ in range(20):
            subs.append(c := app.client())
            c.subscribe("skeleton/corrected/#")
        feed = Feed(app)
        end = time.monotonic() + 15.0
        while time.monotonic() < end:  # until the stream is there
            try:
                if subs[0].expect(0.5).topic == "skeleton/corrected/bench":
                    break
            except queue.Empty:
                continue
        time.sleep(0.5)
        for c in subs:
            while not c.messages.empty():
                c.messages.get_nowait()
        time.sleep(3.0)
        rates = []
        for c in subs:
            got = []
            while not c.messages.empty():
                got.append(c.messages.get_nowait())
            assert {m.topic for m in got} == {"skeleton/corrected/bench"}  # nothing else
            rates.append(len(got) / 3.0)
        assert min(rates) >= 0.85 * 60.0, rates
        assert max(rates) <= 1.1 * 60.0, rates
    finally:
        if feed is not None:
            feed.close()
        for c in subs:
            c.close()
        app.stop()


# ---- poison frames between real ones, through a real broker ---------------------------------

@dataclass
class Poisoned:
    app: Appliance
    feed: Feed
    watch: PahoClient
    bad: PahoClient
    arrivals: list[float] = field(default_factory=list)


@pytest.fixture(scope="module", params=BACKENDS)
def poisoned(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[Poisoned]:
    app = bench_appliance(tmp_path_factory.mktemp(f"poison-{request.param}"), request.param)
    feed = Feed(app, seconds=600.0)
    watch = app.client()
    watch.subscribe("skeleton/corrected/bench")
    bad = app.client("bench", BENCH_PASSWORD)  # the sensor's own account: it may publish
    p = Poisoned(app, feed, watch, bad)
    try:
        yield p
    finally:
        for c in (watch, bad):
            c.close()
        feed.close()
        app.stop()


BIG = st.sampled_from([1e308, -1e308, 1e300, 1e12, -1e12, 1e6, -1e6])


@st.composite
def poison(draw: st.DrawFn) -> tuple[str, float]:
    """(how to spoil a real frame, by how much): each one parses as valid SKEL/1."""
    kind = draw(st.sampled_from(["t_abs", "t_shift", "scale", "offset", "teleport", "seq"]))
    if kind == "t_abs":
        return kind, draw(BIG)
    if kind == "t_shift":
        return kind, draw(st.one_of(BIG, st.floats(-30, 30).filter(lambda v: abs(v) > 2.5)))
    if kind == "scale":
        return kind, draw(st.sampled_from([1e3, 1e6, -1e4, 1e30]))
    if kind == "offset":
        return kind, draw(st.sampled_from([5e3, -2e6, 1e9, 40.0]))
    if kind == "teleport":
        return kind, draw(st.floats(8.0, 25.0))
    return kind, float(draw(st.sampled_from([0, 2**62, -1])))


def spoil(fr: frame.Frame, how: tuple[str, float]) -> bytes:
    kind, v = how
    t, bodies, seq = fr.t, list(fr.bodies), fr.seq
    if kind == "t_abs":
        t = v
    elif kind == "t_shift":
        t = fr.t + v
    elif kind in ("scale", "offset", "teleport"):
        b = bodies[0]
        assert b.xyz is not None
        xyz = b.xyz * v if kind == "scale" else b.xyz + np.array([v, 0.0, 0.0])
        bodies[0] = frame.Body(b.id, xyz, b.state)
    else:
        seq = int(v)
    text = frame.serialize(frame.Frame(seq, t, tuple(bodies), fr.extra))
    assert frame.parse(text)  # valid-looking: it parses
    return text


@settings(max_examples=6, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(bad=st.lists(poison(), min_size=1, max_size=6))
def test_poison_frames_between_real_ones_never_silence_the_sensor(
        poisoned: Poisoned, bad: list[tuple[str, float]]) -> None:
    p = poisoned
    watch = p.watch
    end = time.monotonic() + 15.0
    while time.monotonic() < end:  # the stream runs before the poison
        try:
            watch.expect(0.5)
            break
        except queue.Empty:
            continue
    while not watch.messages.empty():  # what came before this example
        watch.messages.get_nowait()
    time.sleep(0.6)
    first_bad = time.monotonic()
    for how in bad:
        p.bad.publish("skeleton/raw/bench", spoil(p.feed.frame(), how))
        time.sleep(1 / 60)
    last_bad = time.monotonic()
    time.sleep(1.2)
    got = []
    while not watch.messages.empty():
        got.append(watch.messages.get_nowait())

    def live_in(lo: float, hi: float) -> list[frame.Frame]:
        # paho stamps each message on arrival (time.monotonic)
        frames_ = [frame.parse(m.payload) for m in got if lo < m.timestamp <= hi]
        return [f for f in frames_ if any(not b.lost for b in f.bodies)]

    # the half second that ends one second after the last bad frame carries the sensor's
    # bodies at 60 Hz again: 25 of 30 frames, or (on a machine too loaded to deliver 60 Hz
    # at all) as many as the half second before the first bad frame did
    before = len(live_in(first_bad - 0.5, first_bad))
    live = live_in(last_bad + 0.5, last_bad + 1.0)
    assert len(live) >= min(25, 0.8 * before) and len(live) >= 10, (
        bad, len(got), before, len(live), p.app.log()[-3000:])
    for f in live:  # the real bodies, where the real sensor has them
        for b in f.bodies:
            assert b.xyz is None or float(np.abs(b.xyz).max()) < 5.0, (bad, b.id)


# ---- edge demo and broker.open ---------------------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_demo_makes_its_stand_in_account(backend: str, tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "edge.toml", backend, tmp_path / "users")
    app = start(tmp_path, backend, cfg, "demo", "--duration", "20")
    try:
        c = app.client()
        c.subscribe("skeleton/corrected/#")
        topics = {t for _, t, _ in drain(c, 4.0)}
        assert topics == {"skeleton/corrected/demo"}, app.log()
        c.close()
        assert (app.state / "edge" / "credentials" / "_edge-standin-demo").exists()
        assert not [n for n in users.load(tmp_path / "users") if n.startswith("_edge-")]
    finally:
        app.stop()


@pytest.mark.parametrize("backend", BACKENDS)
def test_open_true_keeps_the_open_broker_and_warns(backend: str, tmp_path: Path) -> None:
    cfg = write_config(tmp_path / "edge.toml", backend, tmp_path / "users", "open = true\n")
    app = start(tmp_path, backend, cfg, "broker")
    try:
        sub = app.client()
        sub.subscribe("anything/#")
        app.client().publish("anything/x", b"open lab")
        assert sub.expect(5.0).payload == b"open lab"
    finally:
        app.stop()
    assert "broker.open = true" in app.log()
    assert not (tmp_path / "users").exists()
