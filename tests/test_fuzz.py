"""Fuzzing and abuse (issue 7): structured and stateful properties of the SKEL/1 parser and the
pipeline behind it, a bounded coverage-guided run (atheris), and the raw-socket abuse suite
(scripts/abuse.py) against both brokers while the daemon serves a sensor.

The property that matters to clients: whatever arrives on a raw topic, the corrected stream
carries only frames that parse, with finite coordinates.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import BACKENDS, PASSWORD, BrokerProcess
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule
from test_daemon import start_daemon
from test_faults import Sensor, Watch, _rss_mb

from edge import config
from edge.core import frame, sanity, topology
from edge.core.pipeline import SensorPipeline
from edge.errors import FrameError

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT / "fuzz" / "corpus" / "frame"
V2 = topology.get("kinect_v2")
FUZZ_RUNS = 20_000  # atheris iterations in the suite (about a second); fuzz/ runs it longer

sys.path.insert(0, str(ROOT / "fuzz"))
sys.path.insert(0, str(ROOT / "scripts"))


# ---- structured inputs ---------------------------------------------------------------------

numbers = st.one_of(
    st.floats(-5, 5, allow_nan=False).map(lambda v: f"{v:.4f}"),
    st.sampled_from(["nan", "inf", "-inf", "1e999", "-0", "0x10", "1_0", "+1", ".", "-",
                     "1e308", "1e-320", "", "3.4.5", "١"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
)
states = st.sampled_from([*"NITFE012", "X", "t", "3", ""])
joint_names = st.one_of(st.sampled_from(V2.joints), st.text("abcXYZ_", max_size=8))


@st.composite
def raw_texts(draw: st.DrawFn) -> str:
    """Frames that are mostly valid, with each part mutated now and then."""
    head = ["SKEL/1", f"seq={draw(st.integers(-5, 2**70))}", f"t={draw(numbers)}"]
    head += draw(st.lists(st.sampled_from(["src=3", "topo=kinect_v1", "topo=nope", "x=y", "=",
                                           "seq=2", "novalue", "k=v=w"]), max_size=2))
    head = draw(st.permutations(head)) if draw(st.booleans()) else head
    lines = [" ".join(head)]
    for b in range(draw(st.integers(0, 8))):
        bid = draw(st.sampled_from([str(b + 1), str(b), "x", "lost", "1 2"]))
        lines.append(f"body {bid}" + (" lost" if draw(st.booleans()) and b % 3 == 0 else ""))
        for _ in range(draw(st.integers(0, 6))):
            cells = [draw(joint_names), draw(numbers), draw(numbers), draw(numbers), draw(states)]
            if draw(st.integers(0, 20)) == 0:
                cells = cells[: draw(st.integers(0, 4))]
            lines.append(" ".join(cells))
    sep = draw(st.sampled_from(["\n", "\r\n", "\n\n", "\x0b", "\x1c"]))
    return sep.join(lines) + draw(st.sampled_from(["", "\n", " ", "\x00"]))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw_texts())
def test_parser_on_structured_mutations(text: str) -> None:
    """Refused with a FrameError, or a frame that serializes to text that parses again; the
    one-pass parser answers as the reference parser does."""
    from check import same_as_reference

    same_as_reference(text.encode("utf-8"))
    try:
        f = frame.parse(text.encode("utf-8"))
    except FrameError as exc:
        if not exc.reason:
            raise AssertionError("a FrameError without a reason") from exc
        return
    assert len(f.bodies) <= frame.MAX_BODIES
    data = frame.serialize(f)
    g = frame.parse(data)
    assert [(b.id, b.lost) for b in g.bodies] == [(b.id, b.lost) for b in f.bodies]
    for b in g.bodies:
        assert b.xyz is None or np.isfinite(b.xyz).all()
    assert frame.serialize(g) == data


# ---- the pipeline as a state machine -------------------------------------------------------

SCALES = [1e-3, 1.0, 50.0, 1e4, 1e12]  # m: a real Kinect sees ±5 m; the rest is hostile


def hostile_bodies(ids: list[str], scale: float = 1.0, tracked: float = 1.0,
                   seed: int = 0) -> tuple[frame.Body, ...]:
    """Bodies around (0, 0, 2.5)·scale m; a joint is tracked with probability ``tracked``,
    else inferred or not tracked."""
    rng = np.random.default_rng(seed)
    bodies = []
    for i in ids:
        xyz = (np.array([0.0, 0.0, 2.5]) + rng.normal(0, 0.3, (V2.n_joints, 3))) * scale
        state = np.where(rng.random(V2.n_joints) < tracked, frame.T,
                         rng.choice([frame.N, frame.I], V2.n_joints)).astype(np.int8)
        bodies.append(frame.Body(i, xyz, state))
    return tuple(bodies)


class PipelineMachine(RuleBasedStateMachine):
    """Raw frames in any order, with any clock, then ticks: every output must be a frame a
    client can parse, with finite coordinates, no more bodies than allowed, ids it was given."""

    @initialize(method=st.sampled_from(["edge", "paper"]), rate=st.sampled_from([30.0, 60.0]))
    def start(self, method: str, rate: float) -> None:
        self.cfg = config.Pipeline(method=method, rate=rate)
        self.pipe = SensorPipeline(self.cfg, V2)
        self.now = 1000.0
        self.t = 0.0
        self.seq = 0
        self.sent: list[frame.Frame] = []
        self.ids: set[str] = set()
        self.rng = np.random.default_rng(0)

    @rule(ids=st.lists(st.sampled_from("123456789"), unique=True, max_size=7),
          scale=st.sampled_from(SCALES), tracked=st.floats(0.0, 1.0),
          dt=st.floats(0.0, 0.2), seed=st.integers(0, 2**16))
    def push(self, ids: list[str], scale: float, tracked: float, dt: float, seed: int) -> None:
        bodies = hostile_bodies(ids[: self.cfg.max_bodies], scale, tracked, seed)
        self.seq += 1
        self.t += dt
        self.now += dt
        f = frame.parse(frame.serialize(frame.Frame(self.seq, self.t, tuple(bodies))))
        self.ids |= {b.id for b in f.bodies}
        self.sent.append(f)
        self.pipe.push(f, self.now)

    @rule()
    def duplicate(self) -> None:
        if self.sent:
            self.pipe.push(self.sent[-1], self.now)

    @rule(back=st.integers(1, 5))
    def out_of_order(self, back: int) -> None:
        if len(self.sent) > back:
            self.pipe.push(self.sent[-1 - back], self.now)

    @rule(jump=st.floats(-1e6, 1e6))
    def clock_jump(self, jump: float) -> None:
        self.t += jump

    @rule(dt=st.floats(0.0, 2.0))
    def tick(self, dt: float) -> None:
        self.now += dt
        out = self.pipe.tick(self.now)
        if out is None or sanity.unsendable(out, self.cfg.max_bodies):
            return  # the daemon drops (and counts) what its guard refuses
        data = frame.serialize(out)
        g = frame.parse(data, max_bodies=self.cfg.max_bodies)  # FrameError here: a bad frame
        assert {b.id for b in g.bodies} <= self.ids
        for b in g.bodies:
            assert b.xyz is None or np.isfinite(b.xyz).all(), data[:200]

    @rule(noise=st.floats(1e-6, 1e4), gate=st.one_of(st.just(0.0), st.floats(0.01, 1000.0)),
          blend=st.floats(0.0, 1.0), max_predict=st.floats(0.0, 2.0))
    def tune(self, noise: float, gate: float, blend: float, max_predict: float) -> None:
        self.cfg = config.with_overrides(config.Config(pipeline=self.cfg), {
            "pipeline.process_noise": noise, "pipeline.gate": gate, "pipeline.blend": blend,
            "pipeline.max_predict": max_predict}).pipeline
        self.pipe.configure(self.cfg)

    @invariant()
    def bounded(self) -> None:
        if hasattr(self, "pipe"):
            assert self.pipe.active <= self.cfg.max_bodies


PipelineMachine.TestCase.settings = settings(max_examples=25, stateful_step_count=25,
                                             deadline=None,
                                             suppress_health_check=[HealthCheck.too_slow])
test_pipeline_state_machine = PipelineMachine.TestCase


def _bodies(ids: list[str], seed: int = 0) -> tuple[frame.Body, ...]:
    return hostile_bodies(ids, seed=seed)


def _replay(steps: list[tuple[str, dict[str, Any]]]) -> list[frame.Frame]:
    """Run a state machine case found by hypothesis again: the frames the pipeline sent."""
    cfg = config.Pipeline(method="edge", rate=30.0)
    pipe = SensorPipeline(cfg, V2)
    now, t, seq, out = 1000.0, 0.0, 0, []
    for op, kw in steps:
        if op == "push":
            seq += 1
            t += kw["dt"]
            now += kw["dt"]
            f = frame.Frame(seq, t, hostile_bodies(kw["ids"], kw["scale"], kw["tracked"],
                                                   kw["seed"]))
            pipe.push(frame.parse(frame.serialize(f)), now)
        elif op == "tune":
            cfg = config.with_overrides(config.Config(pipeline=cfg), {
                f"pipeline.{k}": v for k, v in kw.items()}).pipeline
            pipe.configure(cfg)
        elif (got := pipe.tick(now)) is not None:
            out.append(got)
    return out


# What the state machine found in edge/pipeline.py while it was being reworked (the daemon's
# guard keeps such frames off the stream, and an exception no longer stops it); kept as
# regressions, each the case hypothesis reported.
def test_pipeline_never_repeats_a_body_id() -> None:
    sent = _replay([
        ("push", {"dt": 0.0, "ids": ["1", "2", "3", "4"], "scale": 0.001, "seed": 0,
                  "tracked": 0.0}),
        ("push", {"dt": 0.125, "ids": ["1", "2", "5", "6", "7", "3"], "scale": 0.001,
                  "seed": 0, "tracked": 0.0}),
        ("tick", {})])
    assert all(sanity.unsendable(f, 6) is None for f in sent)


def test_pipeline_never_sends_more_than_max_bodies() -> None:
    sent = _replay([
        ("push", {"dt": 0.0, "ids": ["5", "7", "3"], "scale": 0.001, "seed": 0, "tracked": 0.0}),
        ("push", {"dt": 0.125, "ids": ["4", "1", "2", "6"], "scale": 0.001, "seed": 0,
                  "tracked": 0.0}),
        ("tick", {})])
    assert all(sanity.unsendable(f, 6) is None for f in sent)


def test_pipeline_takes_any_gate_in_range() -> None:
    _replay([
        ("push", {"dt": 0.0, "ids": ["1"], "scale": 0.001, "seed": 1, "tracked": 0.0}),
        ("tune", {"blend": 0.0, "gate": 1.4672192508980782e-183, "max_predict": 0.0,
                  "process_noise": 1.0}),
        ("push", {"dt": 0.125, "ids": ["1"], "scale": 0.001, "seed": 0, "tracked": 0.0}),
        ("tick", {})])


def test_daemon_guard_refuses_what_a_client_would() -> None:
    ok = frame.Frame(1, 0.0, _bodies(["1", "2"]))
    assert sanity.unsendable(ok, 6) is None
    assert "repeated" in str(sanity.unsendable(frame.Frame(1, 0.0, (*_bodies(["1"]),
                                                                    frame.Body("1"))), 6))
    assert "bodies" in str(sanity.unsendable(frame.Frame(1, 0.0, _bodies(list("1234567"))), 6))
    nan = _bodies(["1"])[0]
    assert nan.xyz is not None
    nan.xyz[3, 1] = np.nan
    assert "finite" in str(sanity.unsendable(frame.Frame(1, 0.0, (nan,)), 6))


# ---- coverage-guided (atheris) -------------------------------------------------------------

def test_corpus_holds_the_property() -> None:
    """The kept corpus, through the harness's property without atheris (always runs)."""
    spec = importlib.util.spec_from_file_location("harness_check", ROOT / "fuzz" / "check.py")
    assert CORPUS.is_dir() and len(list(CORPUS.iterdir())) >= 5
    assert sum(p.stat().st_size for p in CORPUS.iterdir()) < 64_000  # small, in the repo
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for p in sorted(CORPUS.iterdir()):
        module.check(p.read_bytes())
        module.check_stream(p.read_bytes())  # between real frames: never a silenced sensor
    poison = [p.name for p in CORPUS.glob("poison_*")]
    assert len(poison) >= 6, poison  # issue 13: time, place and teleport cases are kept


@pytest.mark.skipif(importlib.util.find_spec("atheris") is None,
                    reason="atheris not installed (pip install atheris)")
def test_atheris_bounded_run(tmp_path: Path) -> None:
    """A few thousand coverage-guided iterations from the kept corpus; a crash fails."""
    scratch = tmp_path / "new"
    scratch.mkdir()
    r = subprocess.run([sys.executable, str(ROOT / "fuzz" / "fuzz_frame.py"), str(scratch),
                        str(CORPUS), f"-runs={FUZZ_RUNS}", "-max_total_time=20",
                        f"-artifact_prefix={tmp_path}/"],
                       capture_output=True, text=True, timeout=90, cwd=ROOT, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"Done {FUZZ_RUNS} runs" in r.stderr or "Done" in r.stderr, r.stderr[-1000:]


# ---- the abuse suite against both brokers --------------------------------------------------

@pytest.mark.parametrize("backend", BACKENDS)
def test_abuse_leaves_both_serving_nothing_malformed(
        backend: str, tmp_path: Path, broker_factory: Callable[..., BrokerProcess]) -> None:
    import abuse

    b = broker_factory(backend, connect_timeout=1.0)
    d = start_daemon(b, tmp_path)
    things: list[Any] = []
    try:
        things.append(watch := Watch(b.port, ("skeleton/corrected/k1", "edge/status")))
        things.append(Sensor(b.port))
        watch.wait(20)
        target = abuse.Target(b.host, b.port, b.pid, sensor=("k1", PASSWORD))  # a broken camera
        lines: list[str] = []
        rss0 = _rss_mb(b)
        assert abuse.run(target, rounds=2, scale=0.3, out=lines.append), "\n".join(lines)
        after = time.monotonic()
        watch.wait(30, after=after)  # still serving the corrected stream
        assert d.proc.poll() is None, d.log()
        assert not watch.malformed, watch.malformed[:3]
        assert watch.lost_frames() == [], "frames lost while being abused"
        status = json.loads(watch.other_message(
            "edge/status", 5.0, lambda p: sum(json.loads(p)["dropped"].values()) >= 15))
        assert status["online"] is True  # the bad SKEL/1 frames were dropped and counted
        rss = [mb for _, mb in target.rss]
        assert rss[-1] - rss0 < 40 and rss[-1] - rss[1] < 15, target.rss  # MB: a plateau
    finally:
        for t in reversed(things):
            t.close()
        d.stop()


def test_abuse_script_runs(tmp_path: Path, broker_factory: Callable[..., BrokerProcess]) -> None:
    """scripts/abuse as a command: --quick against a broker, exit 0."""
    b = broker_factory("amqtt")
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "abuse.py"), "--port",
                        str(b.port), "--rounds", "1", "--quick", "--pid", str(b.pid)],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "abrupt disconnects" in r.stdout and "NOT SERVING" not in r.stdout
