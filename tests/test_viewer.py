"""The web viewer in a real browser, its SKEL/1 parser against edge.frame, and the examples.

The browser tests drive Debian's Chromium (``/usr/bin/chromium``) with Playwright for Python
(never ``playwright install``) and skip cleanly when either is missing. The appliance under test
is a real amqtt broker (TCP + WebSockets) and ``edge.http`` on free loopback ports, fed by a
publisher thread: retained ``edge/info`` and SKEL/1 frames from ``edge.core.frame.serialize``, 60 Hz
for sensor ``kinect`` (two bodies and a lost one, raw mirror at 30 Hz) and 30 Hz for ``k1``
(``topo=kinect_v1``, one body). A second test runs against ``edge demo`` when it exists.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import paho.mqtt.client as paho
import pytest
from amqtt.broker import Broker
from paho.mqtt.enums import CallbackAPIVersion

from edge import config
from edge import http as web
from edge.cli import cli
from edge.core import frame, topology

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = os.environ.get("EDGE_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    # the network is cut off from everything but the appliance: no name resolves
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
]
SHOT_ENV = "EDGE_VIEWER_SCREENSHOT"  # also save the screenshot here (docs/img/viewer.png)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


# -- a standing, waving person, in Kinect camera space (x sensor's left, y up, z away) ------

STAND = {
    "SpineBase": (0, 0.0, 0), "SpineMid": (0, 0.3, 0), "Neck": (0, 0.62, 0),
    "Head": (0, 0.78, 0), "SpineShoulder": (0, 0.55, 0),
    "ShoulderLeft": (-0.18, 0.52, 0), "ElbowLeft": (-0.3, 0.28, 0), "WristLeft": (-0.36, 0.05, 0),
    "HandLeft": (-0.38, -0.03, 0), "HandTipLeft": (-0.39, -0.11, 0),
    "ThumbLeft": (-0.34, -0.03, -0.03),
    "ShoulderRight": (0.18, 0.52, 0), "ElbowRight": (0.3, 0.28, 0), "WristRight": (0.36, 0.05, 0),
    "HandRight": (0.38, -0.03, 0), "HandTipRight": (0.39, -0.11, 0),
    "ThumbRight": (0.34, -0.03, -0.03),
    "HipLeft": (-0.09, -0.05, 0), "KneeLeft": (-0.1, -0.48, 0), "AnkleLeft": (-0.1, -0.88, 0),
    "FootLeft": (-0.1, -0.93, -0.08),
    "HipRight": (0.09, -0.05, 0), "KneeRight": (0.1, -0.48, 0), "AnkleRight": (0.1, -0.88, 0),
    "FootRight": (0.1, -0.93, -0.08),
    # kinect_v1 names
    "HipCenter": (0, 0.0, 0), "Spine": (0, 0.3, 0), "ShoulderCenter": (0, 0.55, 0),
}
WAVING = ("ElbowRight", "WristRight", "HandRight", "HandTipRight", "ThumbRight")
# corrected states other than T, per body (kinect_v2 only); raw: I and N
CORRECTED_STATES = {"HandLeft": frame.F, "HandTipLeft": frame.E, "ThumbLeft": frame.I}
RAW_STATES = {"HandLeft": frame.I, "HandTipLeft": frame.N}


def pose(topo: topology.Topology, t: float, k: int, raw: bool = False
         ) -> tuple[frame.Xyz, frame.States]:
    """Body k at time t (s): swaying sideways, right arm waving; raw adds 15 mm noise."""
    xyz = np.array([STAND[j] for j in topo.joints], dtype=np.float64)
    xyz += (-0.6 + 1.2 * k + 0.2 * math.sin(0.7 * t + k), 0.1, 2.6 + 0.3 * k)
    a = 1.2 * math.sin(2.0 * t + k)  # rad, about the camera z axis at the shoulder
    if "ShoulderRight" in topo.index:
        s = xyz[topo.index["ShoulderRight"]].copy()
        for name in WAVING:
            if name in topo.index:
                d = xyz[topo.index[name]] - s
                xyz[topo.index[name], :2] = (s[0] + d[0] * math.cos(a) - d[1] * math.sin(a),
                                             s[1] + d[0] * math.sin(a) + d[1] * math.cos(a))
    state = np.full(topo.n_joints, frame.T, dtype=np.int8)
    if topo.name == "kinect_v2":
        for name, code in (RAW_STATES if raw else CORRECTED_STATES).items():
            state[topo.index[name]] = code
    if raw:
        rng = np.random.default_rng(int(t * 1000) + k)
        xyz += rng.normal(0.0, 0.015, xyz.shape)
    return xyz, state


def info(tcp: int, ws: int, http_port: int) -> dict[str, Any]:
    return {
        "name": "edge", "version": "0.1.0", "format": "SKEL/1", "rate": 60.0,
        "topics": {"raw": "skeleton/raw/+", "corrected": "skeleton/corrected/+",
                   "status": "edge/status",
                   "control": "edge/control", "info": "edge/info"},
        "listeners": {"mqtt": tcp, "ws": ws, "http": http_port},
        "states": {"T": "tracked", "I": "inferred", "F": "fitted", "E": "estimated",
                   "N": "not tracked"},
        "topologies": {n: topology.get(n).describe() for n in topology.names()},
    }


class Publisher(threading.Thread):
    """Retained edge/info, then kinect at 60 Hz (+ its raw frames at 30 Hz) and k1 at 30 Hz."""

    def __init__(self, tcp: int, ws: int, http_port: int) -> None:
        super().__init__(name="publisher", daemon=True)
        self.tcp, self.ws, self.http_port = tcp, ws, http_port
        self.stop = threading.Event()
        self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id="test-publisher")

    def run(self) -> None:
        c = self.client
        c.connect("127.0.0.1", self.tcp)
        c.loop_start()
        c.publish("edge/info", json.dumps(info(self.tcp, self.ws, self.http_port)), qos=1,
                  retain=True).wait_for_publish(5)
        v2, v1 = topology.get("kinect_v2"), topology.get("kinect_v1")
        t0 = time.monotonic()
        n = 0
        while not self.stop.is_set():
            t = time.monotonic() - t0
            bodies = [frame.Body(str(k), *pose(v2, t, k)) for k in range(2)] + [frame.Body("7")]
            c.publish("skeleton/corrected/kinect",
                      frame.serialize(frame.Frame(n, t, tuple(bodies), {"src": str(n // 2)})))
            if n % 2 == 0:
                raw = tuple(frame.Body(str(k), *pose(v2, t, k, raw=True)) for k in range(2))
                c.publish("skeleton/raw/kinect",
                          frame.serialize(frame.Frame(n // 2, t, raw)))
                body = frame.Body("0", *pose(v1, t, 0))
                c.publish("skeleton/corrected/k1",
                          frame.serialize(frame.Frame(n // 2, t, (body,), {"topo": "kinect_v1"})))
            n += 1
            self.stop.wait(max(0.0, t0 + n / 60.0 - time.monotonic()))
        c.loop_stop()
        c.disconnect()


class Recorder:
    """A second subscriber: the state counts of recent corrected frames, by (sensor, seq)."""

    def __init__(self, tcp: int, topic: str = "skeleton/corrected/+") -> None:
        self.lock = threading.Lock()
        self.frames: dict[tuple[str, int], dict[str, int]] = {}
        self.arrivals: dict[str, list[float]] = {}
        self.client = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"rec-{os.getpid()}")
        self.client.on_connect = lambda c, *_: c.subscribe(topic)
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", tcp)
        self.client.loop_start()

    def _on_message(self, _c: Any, _u: Any, msg: paho.MQTTMessage) -> None:
        f = frame.parse(bytes(msg.payload))
        counts = dict.fromkeys(frame.LETTERS, 0)
        for b in f.bodies:
            for code in [] if b.state is None else b.state.tolist():
                counts[frame.LETTERS[code]] += 1
        name = msg.topic.rsplit("/", 1)[-1]
        with self.lock:
            self.arrivals.setdefault(name, []).append(time.monotonic())
            self.frames[(name, f.seq)] = counts
            while len(self.frames) > 3000:
                del self.frames[next(iter(self.frames))]

    def rate(self, sensor: str, window: float = 2.0) -> float:
        """Messages per second over the last ``window`` s, as the viewer measures it."""
        now = time.monotonic()
        with self.lock:
            a = [t for t in self.arrivals.get(sensor, []) if now - t <= window]
            self.arrivals[sensor] = a
        return (len(a) - 1) / (a[-1] - a[0]) if len(a) > 1 else 0.0

    def counts(self, sensor: str, seq: int) -> dict[str, int]:
        with self.lock:
            return self.frames[(sensor, seq)]

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


# kinect: 2 bodies × (22 T + I + F + E); k1: one body of 20 T
EXPECT_STATES = {"tracked": 2 * 22 + 20, "inferred": 2, "fitted": 2, "estimated": 2}


class Loop:
    """An asyncio loop in a thread: the broker and the HTTP server live on it."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="loop")
        self.thread.start()

    def run(self, coro: Any, timeout: float = 20.0) -> Any:
        fut: Future[Any] = asyncio.run_coroutine_threadsafe(coro, self.loop)
        return fut.result(timeout)

    def close(self) -> None:
        async def cancel_the_rest() -> None:
            tasks = asyncio.all_tasks() - {asyncio.current_task()}
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

        self.run(cancel_the_rest())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5)


@dataclass
class Appliance:
    tcp: int
    ws: int
    http: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http}/"


@pytest.fixture(scope="module")
def appliance() -> Iterator[Appliance]:
    """amqtt (TCP + WebSockets) + edge.http + the publisher, on free loopback ports."""
    app = Appliance(free_port(), free_port(), free_port())
    loop = Loop()

    async def start_broker() -> Broker:  # amqtt builds futures: make it on its own loop
        b = Broker({
            "listeners": {"default": {"type": "tcp", "bind": f"127.0.0.1:{app.tcp}"},
                          "ws": {"type": "ws", "bind": f"127.0.0.1:{app.ws}"}},
            "plugins": {"amqtt.plugins.authentication.AnonymousAuthPlugin":
                        {"allow_anonymous": True}},
        })
        await b.start()
        return b

    broker = loop.run(start_broker())
    server = loop.run(web.serve(config.Http(host="127.0.0.1", port=app.http), app.ws))
    pub = Publisher(app.tcp, app.ws, app.http)
    pub.start()
    try:
        yield app
    finally:
        pub.stop.set()
        pub.join(5)
        server.close()
        loop.run(server.wait_closed())
        loop.run(broker.shutdown())
        loop.close()


# -- the browser ----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip package playwright missing")
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} missing (Debian package chromium)")
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


@dataclass
class Page:
    page: Any
    requests: list[str]
    errors: list[str]

    def overlay(self) -> dict[str, str]:
        return dict(self.page.eval_on_selector(
            "#overlay", "el => Object.fromEntries(Object.entries(el.dataset))"))

    def sensors(self) -> dict[str, dict[str, str]]:
        rows = self.page.eval_on_selector_all(
            "#sensors tbody tr", "rows => rows.map(r => Object.assign({}, r.dataset))")
        return {r["sensor"]: r for r in rows}

    def wait(self, predicate: str, timeout: float = 20.0) -> None:
        js = "() => { const d = document.getElementById('overlay').dataset; return %s; }"
        self.page.wait_for_function(js % predicate, timeout=timeout * 1000)


@pytest.fixture
def page(browser: Any) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    p = Page(pg, [], [])
    pg.on("request", lambda r: p.requests.append(r.url))
    pg.on("websocket", lambda ws: p.requests.append(ws.url))
    pg.on("pageerror", lambda e: p.errors.append(f"pageerror: {e}"))
    pg.on("console", lambda m: p.errors.append(f"console: {m.text}") if m.type == "error" else None)
    yield p
    context.close()


def host_of(url: str) -> str | None:
    return urlsplit(url.removeprefix("blob:")).hostname


def check_live_page(p: Page, url: str, sensors: dict[str, tuple[int, float]],
                    shots: Path, recorder: Recorder, nominal: float = 0.25) -> dict[str, str]:
    """Load the viewer; check bodies, rates, state colours, motion, raw overlay, requests.

    ``sensors`` maps name → (bodies, nominal corrected rate in Hz). The rate shown must equal
    the rate a second subscriber measures (±10 %), and that one the nominal rate (±``nominal``:
    the machine is small and shared with a software-rendering browser). Returns the overlay
    data of the
    paused frame whose states were checked against ``recorder``'s copy of the stream.
    """
    t0 = time.monotonic()
    p.page.goto(url)
    total = sum(b for b, _ in sensors.values())
    p.wait(f"d.info === 'true' && d.connected === 'true' && d.bodies === '{total}'")
    first_frame = time.monotonic() - t0
    assert first_frame < 10, f"bodies took {first_frame:.1f} s to appear"
    time.sleep(2.5)  # a full rate window (2 s)

    d = p.overlay()
    assert d["webgl"] == "ok"
    assert d["views"] == str(total), "one body view per corrected body in the scene"
    rows = p.sensors()
    assert set(rows) == set(sensors)
    measured = {name: recorder.rate(name) for name in sensors}
    for name, (bodies, rate) in sensors.items():
        assert rows[name]["bodies"] == str(bodies), name
        assert float(rows[name]["rate"]) == pytest.approx(measured[name], rel=0.1), name
        assert measured[name] == pytest.approx(rate, rel=nominal), name
        assert 0 <= float(rows[name]["age"]) < 500, name
    assert float(d["rate"]) == pytest.approx(sum(measured.values()), rel=0.1)

    # moving: new frames arrive and the bodies go somewhere
    seq0 = {n: int(r["seq"]) for n, r in rows.items()}
    pos0 = p.page.evaluate("edgeViewer.snapshot('Head')")
    time.sleep(0.5)
    seq1 = {n: int(r["seq"]) for n, r in p.sensors().items()}
    pos1 = p.page.evaluate("edgeViewer.snapshot('Head')")
    for name, (_, rate) in sensors.items():
        assert seq1[name] - seq0[name] >= rate * 0.5 * 0.5, name
    assert pos0 != pos1
    p.page.screenshot(path=str(shots / "viewer.png"))

    # the state colours match the stream: pause on a frame, compare with the same seq as a
    # second subscriber received it, and with the colours on the meshes
    p.page.check("#pause")
    time.sleep(0.6)  # > one overlay refresh
    frozen = p.overlay()
    seqs = {n: int(r["seq"]) for n, r in p.sensors().items()}
    expect = dict.fromkeys(frame.LETTERS, 0)
    for name, seq in seqs.items():
        for letter, n in recorder.counts(name, seq).items():
            expect[letter] += n
    shown = {letter: int(frozen[key]) for letter, key in
             (("T", "tracked"), ("I", "inferred"), ("F", "fitted"), ("E", "estimated"))}
    assert shown == {k: expect[k] for k in "TIFE"}
    colors = p.page.evaluate("edgeViewer.colors.state")
    drawn = p.page.evaluate("edgeViewer.colorCounts()")
    assert drawn == {colors[k]: v for k, v in shown.items() if v}
    assert (colors["T"], colors["F"], colors["E"]) == ("#ffffff", "#3b82f6", "#ef4444")
    p.page.uncheck("#pause")

    # the raw overlay: on shows the mirrored raw bodies, off removes them
    p.page.check("#raw-toggle")
    p.wait("d.raw === 'on' && Number(d.rawBodies) > 0")
    p.page.check("#raw-beside")
    time.sleep(0.5)
    raw_colors = p.page.evaluate("edgeViewer.colorCounts(true)")
    assert raw_colors, "raw joints drawn"
    p.page.screenshot(path=str(shots / "viewer-raw.png"))
    p.page.uncheck("#raw-toggle")
    p.wait(f"d.raw === 'off' && d.rawBodies === '0' && d.views === '{total}'")

    assert not p.errors, p.errors
    hosts = {host_of(u) for u in p.requests}
    assert hosts == {"127.0.0.1"}, p.requests
    assert any(u.startswith("ws://127.0.0.1:") for u in p.requests)
    return frozen


def test_viewer_draws_the_corrected_stream(appliance: Appliance, page: Page,
                                           tmp_path: Path) -> None:
    recorder = Recorder(appliance.tcp)
    try:
        d = check_live_page(page, appliance.url, {"kinect": (2, 60.0), "k1": (1, 30.0)},
                            tmp_path, recorder)
    finally:
        recorder.close()
    for key, n in EXPECT_STATES.items():
        assert int(d[key]) == n, key
    out = os.environ.get(SHOT_ENV)
    if out:
        shutil.copy(tmp_path / "viewer.png", out)


def test_viewer_raw_overlay_counts(appliance: Appliance, page: Page) -> None:
    page.page.goto(appliance.url)
    page.wait("d.bodies === '3'")
    page.page.check("#raw-toggle")
    page.wait("d.rawBodies === '2' && d.views === '5'")
    colors = page.page.evaluate("edgeViewer.colors.raw")
    counts = page.page.evaluate("edgeViewer.colorCounts(true)")
    # raw: 23 T + 1 I per body drawn; the N joint (HandTipLeft) is not drawn
    assert counts == {colors["T"]: 46, colors["I"]: 2}
    # a reload revalidates the cached files (304s) and must come back the same
    page.page.reload()
    page.wait("d.bodies === '3' && d.raw === 'off'")
    assert not page.errors, page.errors


def test_viewer_says_so_when_websockets_are_off(page: Page) -> None:
    loop = Loop()
    port = free_port()
    server = loop.run(web.serve(config.Http(host="127.0.0.1", port=port), 0))
    try:
        page.page.goto(f"http://127.0.0.1:{port}/")
        page.page.wait_for_selector("#message:not([hidden])")
        assert "WebSockets is off" in page.page.inner_text("#message")
    finally:
        server.close()
        loop.run(server.wait_closed())
        loop.close()


def _has_commands(*names: str) -> bool:
    commands = getattr(cli, "commands", {})
    return all(n in commands for n in names)


@pytest.mark.skipif(not _has_commands("demo", "broker"), reason="edge demo/broker not there yet")
def test_viewer_against_edge_demo(page: Page, tmp_path: Path) -> None:
    tcp, ws, http_port = free_port(), free_port(), free_port()
    cfg = tmp_path / "edge.toml"
    # http.port in the file too: edge demo does not hand --http-port to its broker child (yet)
    cfg.write_text(f"[broker]\nport = {tcp}\nws_port = {ws}\n"
                   f"users_file = \"{tmp_path / 'users'}\"\n\n"
                   f"[http]\nhost = \"127.0.0.1\"\nport = {http_port}\n")
    env = {**os.environ, "EDGE_CONFIG": str(cfg)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "edge", "demo", "--host", "127.0.0.1", "--port", str(tcp),
         "--ws-port", str(ws), "--http-port", str(http_port), "--bodies", "2",
         "--duration", "120"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    recorder = None
    try:
        wait_port(http_port, 30)
        wait_port(tcp, 30)
        recorder = Recorder(tcp)
        # the daemon's own rate under this load is its tests' business: ±40 % here
        d = check_live_page(page, f"http://127.0.0.1:{http_port}/", {"demo": (2, 60.0)},
                            tmp_path, recorder, nominal=0.4)
        drawn = sum(int(d[k]) for k in ("tracked", "inferred", "fitted", "estimated"))
        assert 0 < drawn <= 2 * 25
        out = os.environ.get(SHOT_ENV)
        if out:  # the docs' picture: the demo's recorded motion looks like people
            shutil.copy(tmp_path / "viewer.png", out)
    finally:
        if recorder is not None:
            recorder.close()
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# -- skel.js against edge.frame -------------------------------------------------------------

NODE = shutil.which("node")

def run_skel_js(messages: list[str], tmp_path: Path) -> list[Any]:
    """Parse messages with edge/static/skel.js under node; JSON-ready results."""
    mod = tmp_path / "skel.mjs"
    shutil.copy(web.STATIC / "skel.js", mod)  # .mjs: an ES module whatever node's default
    (tmp_path / "in.json").write_text(json.dumps({
        "messages": messages,
        "topologies": {n: topology.get(n).describe() for n in topology.names()}}))
    script = tmp_path / "run.mjs"
    script.write_text(
        "import { readFileSync } from 'node:fs';\n"
        "import { parse, indexTopologies, countStates } from './skel.mjs';\n"
        "const input = JSON.parse(readFileSync(process.argv[2], 'utf8'));\n"
        "const topos = indexTopologies(input.topologies);\n"
        "const out = input.messages.map((m) => {\n"
        "  const f = parse(m, topos);\n"
        "  if (!f) return null;\n"
        "  return { seq: f.seq, t: f.t, topo: f.topo, extra: f.extra,\n"
        "    counts: countStates(f.bodies), bodies: f.bodies.map((b) => ({ id: b.id,\n"
        "    lost: b.lost, xyz: b.xyz && Array.from(b.xyz), state: b.state && Array.from(b.state)\n"
        "  })) };\n"
        "});\n"
        "console.log(JSON.stringify(out));\n")
    out = subprocess.run([NODE or "node", str(script), str(tmp_path / "in.json")],
                         capture_output=True, text=True, timeout=60, check=True)
    result: list[Any] = json.loads(out.stdout)
    return result


@pytest.mark.skipif(NODE is None, reason="node missing")
def test_skel_js_parses_what_edge_frame_parses(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    frames = []
    for i in range(40):
        topo = topology.get("kinect_v1" if i % 4 == 3 else "kinect_v2")
        bodies = []
        for k in range(int(rng.integers(0, 4))):
            if rng.random() < 0.2:
                bodies.append(frame.Body(f"b{k}"))
                continue
            xyz = rng.normal(0.0, 1.0, (topo.n_joints, 3)) + np.array([0.0, 0.0, 2.5])
            state = rng.integers(0, 5, topo.n_joints).astype(np.int8)
            bodies.append(frame.Body(str(k * 7 + i), xyz, state))
        extra = {"src": str(i)} | ({"topo": topo.name} if topo.name != "kinect_v2" else {})
        frames.append(frame.serialize(frame.Frame(i, i / 60.0, tuple(bodies), extra)).decode())
    # a body that omits joints (they are N at the origin), CRLF line ends, and bad messages
    frames.append("SKEL/1 seq=5 t=1.5\r\nbody 3\r\nHead 0.1 1.2 2.3 T\r\nNeck 0 1 2 2\r\n")
    bad = ["", "SKEL/2 seq=1 t=0", "SKEL/1 seq=1", "SKEL/1 seq=x t=0", "SKEL/1 seq=1 t=0 topo=no"]
    got = run_skel_js([*frames, *bad], tmp_path)
    assert got[len(frames):] == [None] * len(bad)
    for text, js in zip(frames, got, strict=False):
        f = frame.parse(text)
        assert js is not None
        assert (js["seq"], js["topo"]) == (f.seq, f.topology)
        assert js["t"] == pytest.approx(f.t)
        assert js["extra"] == f.extra
        counts = dict.fromkeys(frame.LETTERS, 0)
        assert [b["id"] for b in js["bodies"]] == [b.id for b in f.bodies]
        for jb, pb in zip(js["bodies"], f.bodies, strict=True):
            assert jb["lost"] == pb.lost
            if pb.lost:
                continue
            assert pb.xyz is not None
            assert pb.state is not None
            np.testing.assert_allclose(np.array(jb["xyz"]).reshape(-1, 3), pb.xyz, atol=1e-9)
            assert jb["state"] == pb.state.tolist()
            for code in pb.state.tolist():
                counts[frame.LETTERS[code]] += 1
        assert js["counts"] == counts


# -- the Python example ---------------------------------------------------------------------

def test_subscribe_example_prints_rates_and_bodies(appliance: Appliance) -> None:
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "python" / "subscribe.py"), "--host", "127.0.0.1",
         "--port", str(appliance.tcp), "--seconds", "3.2"],
        capture_output=True, text=True, timeout=60, check=True)
    lines = out.stdout.splitlines()
    assert lines[0] == f"subscribed to skeleton/corrected/+ on 127.0.0.1:{appliance.tcp}"
    last: dict[str, list[str]] = {}
    for line in lines[1:]:
        words = line.split()
        last[words[0]] = words
    assert set(last) == {"kinect", "k1"}
    expect: dict[str, tuple[float, int, Callable[[list[str]], bool]]] = {
        "kinect": (60.0, 2, lambda w: w[w.index("F") + 1] == "2"),
        "k1": (30.0, 1, lambda w: w[w.index("T") + 1] == "20"),
    }
    for name, (rate, bodies, states_ok) in expect.items():
        words = last[name]
        assert float(words[1]) == pytest.approx(rate, rel=0.15), words
        assert words[3] == str(bodies)
        assert states_ok(words), words
