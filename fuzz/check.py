"""The properties the fuzzers check on one input, without atheris (tests/test_fuzz.py runs them
over the kept corpus on every machine; fuzz_frame.py runs ``check`` under coverage guidance):
``check`` for the parser, ``check_stream`` for the input arriving between a sensor's real frames
(the ``poison_*`` seeds: times and places no sensor produces)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from edge.core import frame
from edge.errors import FrameError


def check(data: bytes) -> None:
    """``frame.parse`` raises FrameError (with a reason), or returns a Frame that serializes
    to text that parses back to the same frame (coordinates to 0.1 mm) and serializes the same
    again: nothing the parser lets through makes the daemon write what its clients cannot read.
    And the one-pass parser answers exactly as the line-by-line reference parser."""
    same_as_reference(data)
    try:
        f = frame.parse(data)
    except FrameError as exc:
        if not exc.reason:
            raise AssertionError("a FrameError without a reason") from exc
        return
    out = frame.serialize(f)
    g = frame.parse(out)
    assert g.seq == f.seq, (f.seq, g.seq)
    assert abs(g.t - f.t) <= max(5e-7, abs(f.t) * 1e-12), (f.t, g.t)
    assert [(b.id, b.lost) for b in g.bodies] == [(b.id, b.lost) for b in f.bodies]
    for a, b in zip(f.bodies, g.bodies, strict=True):
        if a.xyz is not None and b.xyz is not None and a.state is not None:
            assert np.isfinite(b.xyz).all()
            assert np.allclose(a.xyz, b.xyz, rtol=1e-9, atol=5.1e-5)
            assert (a.state == b.state).all()
    assert frame.serialize(g) == out, "serialize is not stable"


def outcome(parse: Callable[[bytes], frame.Frame], data: bytes) -> object:
    """What ``parse`` makes of ``data``: the error's message and reason, or the frame as plain
    values (ids, lost flags, coordinates and states as lists)."""
    try:
        f = parse(data)
    except FrameError as exc:
        return ("error", str(exc), exc.reason)
    return (f.seq, f.t, f.extra, [(b.id, None if b.xyz is None else b.xyz.tolist(),
                                   None if b.state is None else b.state.tolist())
                                  for b in f.bodies])


def same_as_reference(data: bytes) -> None:
    """The one-pass parser answers exactly as the line-by-line reference parser: the same
    frame, or the same error message and reason."""
    fast, ref = outcome(frame.parse, data), outcome(frame.parse_reference, data)
    assert fast == ref, (data[:200], fast, ref)


REAL_RATE = 30.0  # Hz: the real sensor around the input
POISON_AT = 1.0  # s: when the input arrives, between two real frames


def _real_frame(seq: int, t: float) -> frame.Frame:
    """A plausible person 2 m in front of the camera, swaying slowly: 25 tracked joints."""
    k = np.arange(25, dtype=np.float64)
    xyz = np.stack([0.1 * np.sin(k + t), 1.0 - 0.07 * k, 2.0 + 0.02 * np.cos(k)], axis=1)
    xyz[:, 0] += 0.2 * np.sin(t)
    return frame.Frame(seq, t, (frame.Body("1", xyz, np.full(25, frame.T, dtype=np.int8)),))


def check_stream(data: bytes) -> None:
    """Whatever arrives between real frames on a sensor's raw topic, that sensor's corrected
    output is back at 60 Hz, with the real body where the real sensor puts it, within a second
    of it: the sanity gate (``edge.core.sanity``) keeps it from poisoning the sensor's state.
    The offline runner is used, which drops and pushes exactly what the daemon does."""
    from edge import config
    from edge.core import clean, recording

    try:
        bad = frame.parse(data)
    except FrameError:
        return
    if bad.topology != "kinect_v2":  # another topology is another pipeline (the daemon too)
        return
    records = [recording.Record(i / REAL_RATE, "skeleton/raw/s",
                                frame.serialize(_real_frame(i, i / REAL_RATE)).decode())
               for i in range(int(2.5 * REAL_RATE))]
    records.append(recording.Record(POISON_AT + 0.5 / REAL_RATE, "skeleton/raw/s",
                                    frame.serialize(bad).decode()))
    records.sort(key=lambda r: r.t)
    out = list(clean.run(records, config.Config()))
    window = [r for r in out if POISON_AT + 0.5 < r.t <= POISON_AT + 1.0]
    live = [frame.parse(r.payload) for r in window]
    live = [f for f in live if any(not b.lost for b in f.bodies)]
    assert len(live) >= 29, f"{len(live)} corrected frames with the body in 0.5 s, not 30"
    for f in live:
        for b in f.bodies:
            if b.xyz is not None:
                assert np.isfinite(b.xyz).all() and float(np.abs(b.xyz).max()) < 5.0, b.id
