"""The sanity gate in front of each sensor's pipeline (edge.core.sanity), pure, and the offline
runner that calls it where the daemon does (issue 13)."""

from __future__ import annotations

import numpy as np
import pytest

from edge import config
from edge.core import clean, frame, sanity, topology
from edge.core.pipeline import SensorPipeline
from edge.core.recording import Record

STATES = np.full(25, frame.T, dtype=np.int8)


def body(x: float = 0.0, bid: str = "1") -> frame.Body:
    xyz = np.zeros((25, 3))
    xyz[:, 1] = np.linspace(1.0, -0.8, 25)
    xyz[:, 0] = x
    xyz[:, 2] = 2.0
    return frame.Body(bid, xyz, STATES)


def fr(t: float, *bodies: frame.Body, seq: int = 1) -> frame.Frame:
    return frame.Frame(seq, t, bodies or (body(),))


def warm(tr: sanity.Tracker, n: int = 10, t0: float = 100.0) -> float:
    """n real frames at 30 Hz, sensor clock t0 + arrival; the next arrival."""
    for i in range(n):
        assert tr.check(fr(t0 + i / 30), i / 30) == sanity.PUSH
    return n / 30


@pytest.mark.parametrize("t", [1e308, -1e308, 1e12, float("inf"), float("nan")])
def test_no_clock_reading_at_all(t: float) -> None:
    tr = sanity.Tracker()
    assert tr.check(fr(t), 0.0).reason == sanity.BAD_TIME  # even as the first frame
    assert tr.reference() is None


def test_future_and_past_frames_are_dropped_and_never_move_the_clock() -> None:
    tr = sanity.Tracker()
    now = warm(tr)
    ref = tr.reference()
    for shift, reason in ((0.6, sanity.FUTURE), (5.0, sanity.FUTURE), (-2.0, sanity.PAST),
                          (-1e6, sanity.PAST)):
        assert tr.check(fr(100.0 + now + shift), now).reason == reason
        assert tr.check(fr(100.0 + now), now).reason is None  # the real one between
        now += 1 / 30
    assert tr.reference() == pytest.approx(ref)
    assert tr.check(fr(100.0 + now + 0.2), now).reason is None  # network jitter: fine


def test_a_sensor_that_restarts_with_a_new_clock_is_followed_after_five_frames() -> None:
    tr = sanity.Tracker()
    now = warm(tr)
    verdicts = [tr.check(fr(5000.0 + now + i / 30), now + i / 30) for i in range(5)]
    assert [v.reason for v in verdicts[:4]] == [sanity.FUTURE] * 4
    assert verdicts[4].reason is None and verdicts[4].reset  # start the sensor's filters again
    assert tr.check(fr(5000.0 + now + 5 / 30), now + 5 / 30) == sanity.PUSH


def test_bad_frames_between_real_ones_never_resync() -> None:
    tr = sanity.Tracker()
    now = warm(tr)
    for i in range(30):
        assert tr.check(fr(9999.0, seq=i), now).reason == sanity.FUTURE
        assert tr.check(fr(100.0 + now), now).reason is None
        now += 1 / 30


def test_coordinates_outside_any_room() -> None:
    tr = sanity.Tracker()
    now = warm(tr)
    v = tr.check(fr(100.0 + now, body(5000.0)), now)
    assert v.reason == sanity.OUT_OF_ROOM and "5000" in v.detail
    far = body()
    assert far.xyz is not None
    far = frame.Body("1", far.xyz * 1e30, STATES)
    assert tr.check(fr(100.0 + now, far), now).reason == sanity.OUT_OF_ROOM


def test_a_teleport_is_dropped_and_a_real_move_restarts_only_that_body() -> None:
    tr = sanity.Tracker()
    now = 0.0
    for i in range(10):
        assert tr.check(fr(100.0 + now, body(0.0), body(1.0, "2")), now) == sanity.PUSH
        now = (i + 1) / 30
    assert tr.check(fr(100.0 + now, body(12.0), body(1.0, "2")), now).reason == sanity.TELEPORT
    assert tr.check(fr(100.0 + now + 0.01, body(0.0), body(1.0, "2")), now + 0.01) == \
        sanity.PUSH  # the real frame after the bad one is fine
    now += 1 / 30
    # body 1 really is 8 m away now (another person took its id): 5 frames agree, it restarts
    got = [tr.check(fr(100.0 + now + i / 30, body(8.0), body(1.0, "2")), now + i / 30)
           for i in range(5)]
    assert [v.reason for v in got[:4]] == [sanity.TELEPORT] * 4
    assert got[4].reason == sanity.TELEPORT and got[4].restart == ("1",) and not got[4].reset
    nxt = tr.check(fr(100.0 + now + 5 / 30, body(8.0), body(1.0, "2")), now + 5 / 30)
    assert nxt == sanity.PUSH  # the next frame is the new track's first


def test_restart_frame_makes_the_pipeline_start_that_body_again() -> None:
    pc = config.Pipeline()
    pipe = SensorPipeline(pc, topology.get("kinect_v2"))
    for i in range(5):
        assert pipe.push(fr(i / 30, body(0.0), body(1.0, "2")), i / 30) is None
    now = 5 / 30
    moved = fr(now, body(8.0), body(1.0, "2"))
    assert pipe.push(sanity.restart_frame(moved, ("1",)), now) is None  # the moved frame: held
    out = pipe.tick(now + 0.001)
    assert out is not None
    assert [(b.id, b.lost) for b in out.bodies if b.id == "1"] == [("1", True)]
    assert pipe.push(fr(now + 1 / 30, body(8.0), body(1.0, "2")), now + 1 / 30) is None
    out = pipe.tick(now + 1 / 30 + 0.001)
    assert out is not None
    shown = [b for b in out.bodies if b.id == "1"]
    assert len(shown) == 1 and shown[0].xyz is not None  # once, and back
    assert float(np.abs(shown[0].xyz[:, 0] - 8.0).max()) < 0.5  # there, not dragged from 0


def test_clean_drops_what_the_daemon_drops_and_goes_on() -> None:
    """edge clean: poison records between real ones are counted by reason; the output runs on."""
    records = [Record(i / 30, "skeleton/raw/s", frame.serialize(fr(i / 30, seq=i)).decode())
               for i in range(90)]
    poison = [fr(1e308), fr(1.0 + 50), fr(1.0, body(1e4)), fr(-1e9)]
    records += [Record(1.0 + k / 100, "skeleton/raw/s", frame.serialize(p).decode())
                for k, p in enumerate(poison)]
    stats = clean.Stats()
    out = list(clean.run(records, config.Config(), stats))
    assert stats.dropped[sanity.BAD_TIME] == 1
    assert stats.dropped[sanity.FUTURE] == 1
    assert stats.dropped[sanity.PAST] == 1
    assert stats.dropped[sanity.OUT_OF_ROOM] == 1
    after = [r for r in out if 1.5 < r.t <= 2.5]
    assert len(after) >= 59
    assert all(frame.parse(r.payload).bodies for r in after)


def test_the_batched_centres_are_each_bodys_own() -> None:
    """``_centres`` (one stacked mean for the frame) gives bit for bit what ``centre`` gives
    body by body, and the largest |coordinate|, NaN when a coordinate is not a number."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        bodies = []
        for i in range(int(rng.integers(0, 7))):
            if rng.random() < 0.2:
                bodies.append(frame.Body(str(i)))
                continue
            xyz = rng.normal(size=(25, 3)) * rng.choice([1e-3, 1.0, 40.0])
            bodies.append(frame.Body(str(i), xyz, STATES))
        got = sanity._centres(tuple(bodies))
        assert got is not None
        for b, c in zip(bodies, got[0], strict=True):
            ref = sanity.centre(b)
            assert (c is None) == (ref is None)
            if c is not None and ref is not None:
                assert c.tobytes() == ref.tobytes()
        tracked = [b.xyz for b in bodies if b.xyz is not None]
        assert got[1] == (np.abs(np.stack(tracked)).max() if tracked else 0.0)
    bad = body()
    assert bad.xyz is not None
    bad.xyz[3, 1] = np.nan
    got = sanity._centres((body(), bad))
    assert got is not None and np.isnan(got[1])
    assert sanity._centres((body(), frame.Body("2", np.zeros((3, 3)), STATES[:3]))) is None
