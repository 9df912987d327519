"""SKEL/1: parser errors name the line and problem; the serializer round-trips."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge.core import frame, topology
from edge.errors import FrameError

J = topology.get().n_joints


def _body(i: str, rng: np.random.Generator) -> frame.Body:
    return frame.Body(i, rng.uniform(-3, 3, (J, 3)), rng.integers(0, 5, J).astype(np.int8))


def test_round_trip_example() -> None:
    rng = np.random.default_rng(1)
    f = frame.Frame(7, 12.5, (_body("1", rng), frame.Body("2")), {"src": "6", "x": "y"})
    g = frame.parse(frame.serialize(f))
    assert (g.seq, g.t, g.extra) == (7, 12.5, {"src": "6", "x": "y"})
    assert g.bodies[1].lost
    b = g.bodies[0]
    assert b.xyz is not None and b.state is not None
    np.testing.assert_allclose(b.xyz, f.bodies[0].xyz, atol=5.1e-5)
    np.testing.assert_array_equal(b.state, f.bodies[0].state)


coords = st.floats(-10, 10, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(seq=st.integers(0, 2**40), t=st.floats(0, 1e6), n=st.integers(0, 6),
       seed=st.integers(0, 2**32 - 1), lost=st.lists(st.booleans(), min_size=6, max_size=6))
def test_round_trip_property(seq: int, t: float, n: int, seed: int, lost: list[bool]) -> None:
    rng = np.random.default_rng(seed)
    bodies = tuple(frame.Body(str(i)) if lost[i] else _body(str(i), rng) for i in range(n))
    f = frame.Frame(seq, t, bodies)
    data = frame.serialize(f)
    g = frame.parse(data)
    assert g.seq == seq and abs(g.t - t) <= 5e-7
    assert [b.id for b in g.bodies] == [b.id for b in bodies]
    for a, b in zip(bodies, g.bodies, strict=True):
        assert a.lost == b.lost
        if a.xyz is not None and b.xyz is not None:
            assert np.abs(a.xyz - b.xyz).max() <= 5.1e-5
            np.testing.assert_array_equal(a.state, b.state)
    assert frame.serialize(g) == data  # stable after one trip


@given(st.binary(max_size=300))
@settings(max_examples=200, deadline=None)
def test_garbage_raises_frame_error_only(data: bytes) -> None:
    try:
        frame.parse(data)
    except FrameError as exc:
        reason = exc.reason
    else:
        reason = "parsed"
    assert reason


def test_missing_joints_are_not_tracked_and_numeric_states() -> None:
    f = frame.parse("SKEL/1 seq=1 t=0.5\nbody 9\nHead 0 1 2 2\nHandLeft 1 1 1 1\n")
    b = f.bodies[0]
    assert b.state is not None and b.xyz is not None
    idx = topology.get().index
    assert b.state[idx["Head"]] == frame.T and b.state[idx["HandLeft"]] == frame.I
    assert b.state[idx["SpineBase"]] == frame.N
    assert b.xyz[idx["Head"]].tolist() == [0, 1, 2]


def test_unknown_header_keys_are_kept_and_ignored() -> None:
    f = frame.parse("SKEL/1 seq=1 t=0 fw=2.1 zone=A\n")
    assert f.extra == {"fw": "2.1", "zone": "A"} and f.bodies == ()


def test_kinect_v1_topology_by_header() -> None:
    f = frame.parse("SKEL/1 seq=1 t=0 topo=kinect_v1\nbody 1\nHipCenter 0 0 2 T\n")
    b = f.bodies[0]
    assert b.xyz is not None and b.xyz.shape == (20, 3)
    assert frame.serialize(f).startswith(b"SKEL/1 seq=1 t=0.000000 topo=kinect_v1\n")


@pytest.mark.parametrize(("text", "reason", "words"), [
    ("", "header", "line 1"),
    ("SKEL/2 seq=1 t=0\n", "header", "missing header"),
    ("SKEL/1 t=0\n", "header", "seq"),
    ("SKEL/1 seq=x t=0\n", "bad_number", "seq"),
    ("SKEL/1 seq=1 t=nan\n", "not_finite", "line 1"),
    ("SKEL/1 seq=1 t=0 t=1\n", "header", "duplicate"),
    ("SKEL/1 seq=1 t=0 topo=../../etc\n", "header", "topology"),
    ("SKEL/1 seq=1 t=0\nbody 1\nHead 0 0 inf T\n", "not_finite", "line 3"),
    ("SKEL/1 seq=1 t=0\nbody 1\nHead 0 0 x T\n", "bad_number", "line 3"),
    ("SKEL/1 seq=1 t=0\nbody 1\nNose 0 0 1 T\n", "unknown_joint", "Nose"),
    ("SKEL/1 seq=1 t=0\nbody 1\nHead 0 0 1 T\nHead 0 0 1 T\n", "duplicate", "line 4"),
    ("SKEL/1 seq=1 t=0\nbody 1\nHead 0 0 1 Q\n", "bad_state", "line 3"),
    ("SKEL/1 seq=1 t=0\nHead 0 0 1 T\n", "syntax", "line 2"),
    ("SKEL/1 seq=1 t=0\nbody 1\nHead 0 0 1\n", "syntax", "line 3"),
    ("SKEL/1 seq=1 t=0\nbody 1 gone\n", "syntax", "line 2"),
    ("SKEL/1 seq=1 t=0\nbody 1\nbody 1\n", "duplicate", "line 3"),
    ("SKEL/1 seq=1 t=0\n" + "".join(f"body {i}\n" for i in range(7)), "too_many_bodies",
     "line 8"),
])
def test_errors_name_line_and_problem(text: str, reason: str, words: str) -> None:
    with pytest.raises(FrameError, match=words) as info:
        frame.parse(text)
    assert info.value.reason == reason


def test_oversize_and_non_ascii() -> None:
    with pytest.raises(FrameError) as info:
        frame.parse(b"SKEL/1 seq=1 t=0\n" + b" " * 70000)
    assert info.value.reason == "oversize"
    with pytest.raises(FrameError) as info:
        frame.parse("SKEL/1 seq=1 t=0 name=é\n".encode())
    assert info.value.reason == "encoding"


# ---- the one-pass parser against the line-by-line reference -------------------------------

def _outcome(parse: object, data: bytes) -> object:
    try:
        f = parse(data)  # type: ignore[operator]
    except FrameError as exc:
        return ("error", str(exc), exc.reason)
    return (f.seq, f.t, f.extra, [(b.id, None if b.xyz is None else b.xyz.tolist(),
                                   None if b.state is None else b.state.tolist())
                                  for b in f.bodies])


def test_fast_path_takes_well_formed_frames() -> None:
    """What the daemon and the serializer send is parsed in one pass, not by the fallback."""
    rng = np.random.default_rng(3)
    f = frame.Frame(5, 1.5, (_body("a", rng), frame.Body("b"), _body("c", rng)), {"src": "4"})
    text = frame.serialize(f).decode()
    fast = frame._parse_fast(text, 6)
    assert fast is not None
    assert _outcome(lambda _d: fast, b"") == _outcome(frame.parse_reference, text.encode())
    partial = "SKEL/1 seq=1 t=0\nbody 9\nHead 0 1 2 T\nSpineBase 3 4 5 1\nbody 8 lost\n"
    assert frame._parse_fast(partial, 6) is not None  # joints missing and out of order too


MUTATIONS = ["", " ", "  ", "\n", "\n\n", "\r\n", "\t", "x", "nan", "inf", "1e999", "1_0", "-",
             ".", "body", "body 1", "lost", "Head", "T", "Q", "0x10", "١", "é", "\x00", "\x1c"]


@settings(max_examples=400, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 7),
       edits=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 6),
                                st.sampled_from(MUTATIONS)), max_size=3))
def test_fast_parser_answers_as_the_reference(seed: int, n: int,
                                              edits: list[tuple[int, int, str]]) -> None:
    """Well-formed frames with a few bytes replaced: the same frame, or the same error."""
    rng = np.random.default_rng(seed)
    bodies = tuple(frame.Body(str(i)) if rng.random() < 0.2 else _body(str(i), rng)
                   for i in range(n))
    text = frame.serialize(frame.Frame(seed, 0.5, bodies[:6])).decode()
    if n == 7:  # one body too many, by hand
        text += "body 99\nHead 0 0 1 T\n"
    for where, cut, new in edits:
        at = where % (len(text) + 1)
        text = text[:at] + new + text[at + cut:]
    data = text.encode("utf-8")
    assert _outcome(frame.parse, data) == _outcome(frame.parse_reference, data)


def _reference_text(f: frame.Frame) -> bytes:
    """SKEL/1 written the plain way: "%.4f" for every coordinate."""
    out = [" ".join([f"SKEL/1 seq={f.seq} t={f.t:.6f}", *(f"{k}={v}" for k, v in f.extra.items())])]
    joints = topology.get(f.topology).joints
    for b in f.bodies:
        if b.xyz is None or b.state is None:
            out.append(f"body {b.id} lost")
            continue
        out.append(f"body {b.id}")
        out += [f"{j} {x:.4f} {y:.4f} {z:.4f} {frame.LETTERS[s]}"
                for j, (x, y, z), s in zip(joints, b.xyz.tolist(), b.state.tolist(), strict=True)]
    return ("\n".join(out) + "\n").encode()


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 6),
       kind=st.sampled_from(["uniform", "halves", "zeros", "large", "near_halves"]),
       lost_last=st.booleans())
def test_serialize_writes_what_percent_4f_writes(seed: int, n: int, kind: str,
                                                 lost_last: bool) -> None:
    """Both serializers (the look-up writer for 3+ tracked bodies before the lost ones, the
    one-call format otherwise) give the plain per-line "%.4f" text: at halves of 0.1 mm and
    next to them, at ±0 and tiny negatives, far away, with lost bodies among tracked ones."""
    rng = np.random.default_rng(seed)
    bodies = []
    for i in range(n):
        xyz = rng.uniform(-5, 5, (J, 3))
        if kind == "halves":
            xyz = np.round(xyz, 4) + rng.choice([5e-5, -5e-5, 0.0], (J, 3))
        elif kind == "zeros":
            xyz = rng.choice([0.0, -0.0, -1e-5, 4e-5, -4.9999e-5, 5e-5], (J, 3))
        elif kind == "large":
            xyz = xyz * rng.choice([1.0, 1e3, 1e6], (J, 3))
        elif kind == "near_halves":  # a count of 0.1 mm ± a hair, either side of the tie
            xyz = (rng.integers(-9_999_999, 9_999_999, (J, 3))
                   + rng.choice([0.5, 0.49999, 0.500001, 0.0, 0.25], (J, 3))) / 1e4
        lost = rng.random() < 0.2
        bodies.append(frame.Body(str(i)) if lost else
                      frame.Body(str(i), xyz, rng.integers(0, 5, J).astype(np.int8)))
    if lost_last:  # SensorPipeline.tick's order
        bodies.sort(key=lambda b: b.lost)
    f = frame.Frame(seed, 0.25, tuple(bodies), {"src": "1"})
    assert frame.serialize(f) == _reference_text(f) == frame.serialize_reference(f)


def test_plain_frames_are_read_by_byte_positions(monkeypatch: pytest.MonkeyPatch) -> None:
    """What serialize writes is read by the fixed-layout reader, with float()'s values, -0.0
    kept; the reference parser agrees."""
    hits: list[bool] = []
    fixed = frame._fixed

    def spy(*args: Any) -> object:
        out = fixed(*args)
        hits.append(out is not None)
        return out

    monkeypatch.setattr(frame, "_fixed", spy)
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-9.9, 9.9, (J, 3))
    xyz[:4, 0] = [-0.0, -1e-5, 9.99994, -9.99994]
    f = frame.Frame(1, 0.5, (_body("a", rng), frame.Body("b", xyz, np.full(J, 2, np.int8)),
                             frame.Body("c")))
    data = frame.serialize(f)
    g = frame.parse(data)
    assert hits == [True]
    assert _outcome(frame.parse, data) == _outcome(frame.parse_reference, data)
    a, b = g.bodies[0].xyz, g.bodies[1].xyz
    assert a is not None and b is not None
    assert np.signbit(b[:2, 0]).all() and b[2, 0] == 9.9999
    assert [float(v) for v in data.split(b"\n")[3].split()[1:4]] == a[1].tolist()


@pytest.mark.parametrize("line", [
    "Head -0.1000 0.2000-0.3000 T", "Head --0.1000 0.2000 0.3000 T", "Head 0.1000 0.2000 0.3000 -T",
    "Head  -0.1000 0.2000 0.3000 T", "Head -0.10000 0.2000 0.3000 T", "Head 10.1000 0.2 0.3 T",
    "Head +0.1000 0.2000 0.3000 T", "Head -0.1000 0.2000 0.3000 TT", "Head -.1000 0.2000 0.3000 T",
    "Head -0.1000 0.2000 0.3000 0", "Head -0.1000 0.2000 0.3000 -", "Head-0.1000 0.2000 0.3000 T",
    "Head 0.1000 0.2000 0.3000 T ", "Head 0.1000 0.2000 0.3000-T", "Head 0.1000 0.20000.3000 T",
])
def test_near_plain_lines_answer_as_the_reference(line: str) -> None:
    """A line of a serialize-like frame changed where the fixed-layout reader looks."""
    rng = np.random.default_rng(6)
    text = frame.serialize(frame.Frame(1, 0.5, (_body("1", rng), _body("2", rng)))).decode()
    lines = text.split("\n")
    at = next(i for i, x in enumerate(lines) if x.startswith("Head "))
    data = "\n".join([*lines[:at], line, *lines[at + 1:]]).encode()
    assert _outcome(frame.parse, data) == _outcome(frame.parse_reference, data)
