"""The property the fuzzers check on one input, without atheris (tests/test_fuzz.py runs it
over the kept corpus on every machine; fuzz_frame.py under coverage guidance)."""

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
