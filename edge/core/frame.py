"""SKEL/1: one text message per sensor frame, all of its bodies inside (docs/wire-format.md).

::

    SKEL/1 seq=<int> t=<float s>[ key=value ...]
    body <id>[ lost]
    <JointName> <x> <y> <z> <state>
    ...

One body is ``xyz (J,3) float64`` in metres (Kinect camera space) and ``state (J,) int8`` with
the codes below. Joints a body omits are not tracked (``N``) at the origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache, lru_cache
from itertools import chain

import numpy as np
import numpy.typing as npt

from edge.core import topology
from edge.errors import FrameError

MAGIC = "SKEL/1"

# State codes. Raw: N, I, T. Corrected: T, I, F (fitted), E (estimated).
N, I, T, F, E = 0, 1, 2, 3, 4  # noqa: E741 - the wire letters
LETTERS = "NITFE"
STATE_OF = {"N": N, "I": I, "T": T, "F": F, "E": E, "0": N, "1": I, "2": T}

_STATE_CODE = np.full(256, -1, dtype=np.int8)  # a state letter's byte → its code, else -1
for _letter, _code in STATE_OF.items():
    _STATE_CODE[ord(_letter)] = _code

MAX_BODIES = 6
MAX_BYTES = 65536
FEW = 3  # tracked bodies from which serialize's look-up writer costs less than a format call

Xyz = npt.NDArray[np.float64]
States = npt.NDArray[np.int8]


@dataclass(frozen=True, eq=False)
class Body:
    """One tracked person: ``xyz (J,3)`` metres and ``state (J,)`` codes, or ``lost``."""

    id: str
    xyz: Xyz | None = None
    state: States | None = None

    @property
    def lost(self) -> bool:
        return self.xyz is None


@dataclass(frozen=True, eq=False)
class Frame:
    """One sensor frame. ``t`` is the capture (raw) or pose (corrected) time on the sensor clock.

    ``extra`` keeps header keys other than ``seq`` and ``t`` (``src``, ``topo``, unknown ones) as
    strings, in their order.
    """

    seq: int
    t: float
    bodies: tuple[Body, ...] = ()
    extra: dict[str, str] = field(default_factory=dict)

    @property
    def topology(self) -> str:
        return self.extra.get("topo", "kinect_v2")


def number(text: str, lineno: int, what: str) -> float:
    """A finite float from ``text``, else FrameError naming the line and the field."""
    try:
        value = float(text)
    except ValueError:
        raise FrameError(f"line {lineno}: bad number {text!r} for {what}", "bad_number") from None
    if not math.isfinite(value):
        raise FrameError(f"line {lineno}: {what} is {text}, not finite", "not_finite")
    return value


def header(line: str, magic: str = MAGIC) -> tuple[int, float, dict[str, str]]:
    """``<magic> seq=<int> t=<s>[ key=value …]`` → (seq, t, the other keys), else FrameError
    naming what is wrong (SKEL/1 here, RIG/1 in ``rigframe``)."""
    words = line.split()
    if not words or words[0] != magic:
        shown = line[:40]
        raise FrameError(f"line 1: missing header, expected {magic!r}, got {shown!r}", "header")
    keys: dict[str, str] = {}
    for word in words[1:]:
        key, sep, value = word.partition("=")
        if not sep or not key:
            raise FrameError(f"line 1: header item {word!r} is not key=value", "header")
        if key in keys:
            raise FrameError(f"line 1: duplicate header key {key!r}", "header")
        keys[key] = value
    if "seq" not in keys or "t" not in keys:
        raise FrameError("line 1: header needs seq=<int> and t=<seconds>", "header")
    try:
        seq = int(keys.pop("seq"))
    except ValueError:
        raise FrameError("line 1: seq is not an integer", "bad_number") from None
    t = number(keys.pop("t"), 1, "t")
    return seq, t, keys


def parse(
    payload: bytes | bytearray | str, *, max_bodies: int = MAX_BODIES, max_bytes: int = MAX_BYTES
) -> Frame:
    """Parse one SKEL/1 message. Raises FrameError naming the line and the problem.

    A well-formed message is parsed in one pass over the whole text (``_parse_fast``); anything
    that pass does not accept goes to the line-by-line reference parser, which gives the same
    result or the error naming the line, so both paths answer alike.
    """
    text = _text(payload, max_bytes)
    fast = _parse_fast(text, max_bodies)
    return fast if fast is not None else _parse_lines(text, max_bodies)


def parse_reference(
    payload: bytes | bytearray | str, *, max_bodies: int = MAX_BODIES, max_bytes: int = MAX_BYTES
) -> Frame:
    """``parse`` by the line-by-line reference parser alone (tests and fuzzers compare both)."""
    return _parse_lines(_text(payload, max_bytes), max_bodies)


def _text(payload: bytes | bytearray | str, max_bytes: int) -> str:
    if len(payload) > max_bytes:
        raise FrameError(f"message of {len(payload)} bytes exceeds {max_bytes}", "oversize")
    if isinstance(payload, (bytes, bytearray)):
        try:
            return payload.decode("ascii")
        except UnicodeDecodeError:
            raise FrameError("message is not ASCII text", "encoding") from None
    return payload


# Whitespace other than space and newline sends a message to the reference parser, so the fast
# path can split lines on "\n" alone, as str.splitlines would.
_ODD_SPACE = ("\t", "\r", "\x0b", "\x0c", "\x1c", "\x1d", "\x1e", "\x1f")


@cache
def _in_order(n_joints: int) -> list[int]:
    return list(range(n_joints))


class _UnplainError(Exception):
    """A message the one-pass parser leaves to the reference parser."""


def _parse_fast(text: str, max_bodies: int) -> Frame | None:
    """The whole message at once (``_one_pass``), or None when it is not plainly well-formed:
    then the reference parser decides, and names the line when it is wrong."""
    try:
        return _one_pass(text, max_bodies)
    except (_UnplainError, KeyError, ValueError):
        return None


def _one_pass(text: str, max_bodies: int) -> Frame:
    """The whole message at once; ``_UnplainError`` (or KeyError, ValueError) when it is not
    plainly well-formed.

    Body blocks are found by splitting on ``"\\nbody "``; each block's joint lines are split
    once into tokens whose positions say what they are; the coordinates of all bodies are
    converted in one call and written into one ``(bodies, J, 3)`` array whose
    rows the bodies view. Every check of the reference parser is made.
    """
    if not text or not text.isascii() or any(c in text for c in _ODD_SPACE):
        raise _UnplainError
    chunks = text.split("\nbody ")
    head, _, before = chunks[0].partition("\n")
    if before.strip():
        raise _UnplainError
    seq, t, extra = header(head)  # the reference parser fails the same way on line 1
    topo = topology.get_checked(extra.get("topo", "kinect_v2"))
    if len(chunks) - 1 > max_bodies:
        raise _UnplainError
    index = topo.index
    wire_order, in_order = list(topo.joints), _in_order(topo.n_joints)
    ids: list[str] = []
    lost: list[bool] = []
    xs: list[str] = []
    ys: list[str] = []
    zs: list[str] = []
    rows: list[list[int]] = []
    letters: list[str] = []
    for chunk in chunks[1:]:
        line, _, block = chunk.partition("\n")
        head_words = line.split()
        if len(head_words) == 2 and head_words[1] == "lost":
            if block.strip():
                raise _UnplainError
            ids.append(head_words[0])
            lost.append(True)
            continue
        if len(head_words) != 1:
            raise _UnplainError
        if block and not block.endswith("\n"):
            block += "\n"
        # "J x y z s\n" lines become the tokens J x y z s "\n": six per line, exactly when
        # every line has five fields between single spaces (an empty field fails below)
        cells = block.replace("\n", " \n ").split(" ")
        n = len(cells) // 6
        if len(cells) != 6 * n + 1 or cells[5::6].count("\n") != n:
            raise _UnplainError
        del cells[-1]  # the "" after the last newline
        names = cells[0::6]
        if names == wire_order:  # every joint once, in wire order (what serialize writes)
            joints = in_order
        else:
            joints = list(map(index.__getitem__, names))  # KeyError: an unknown joint
            if len(set(joints)) != len(joints):
                raise _UnplainError
        letters += cells[4::6]
        xs += cells[1::6]
        ys += cells[2::6]
        zs += cells[3::6]
        rows.append(joints)
        ids.append(head_words[0])
        lost.append(False)
    # every state one letter of STATE_OF, looked up all at once
    joined = "".join(letters)
    if len(joined) != len(letters):
        raise _UnplainError
    codes = _STATE_CODE[np.frombuffer(joined.encode("ascii"), dtype=np.uint8)]
    if len(codes) and codes.min() < 0:
        raise _UnplainError
    # numpy converts each str as float() does; one call for every coordinate of the frame
    columns = np.array(xs + ys + zs, dtype=np.float64).reshape(3, -1)
    if len(set(ids)) != len(ids):
        raise _UnplainError
    n_tracked, n_joints = len(rows), topo.n_joints
    if xs and not np.isfinite(columns).all():
        raise _UnplainError
    if all(r == _in_order(n_joints) for r in rows):  # every joint, in wire order: no scatter
        xyz = columns.T.reshape(n_tracked, n_joints, 3)
        state = codes.reshape(n_tracked, n_joints)
    else:
        xyz = np.zeros((n_tracked, n_joints, 3))
        state = np.zeros((n_tracked, n_joints), dtype=np.int8)
        b_of = np.repeat(np.arange(n_tracked), [len(r) for r in rows])
        j_of = np.array([j for r in rows for j in r], dtype=np.intp)
        xyz[b_of, j_of] = columns.T
        state[b_of, j_of] = codes
    bodies: list[Body] = []
    k = 0
    for body_id, gone in zip(ids, lost, strict=True):
        if gone:
            bodies.append(Body(body_id))
        else:
            bodies.append(Body(body_id, xyz[k], state[k]))
            k += 1
    return Frame(seq, t, tuple(bodies), extra)


def _parse_lines(text: str, max_bodies: int) -> Frame:
    """The reference parser, one line at a time: every check in order, each error named."""
    lines = text.splitlines()
    if not lines:
        raise FrameError("line 1: empty message", "header")
    seq, t, extra = header(lines[0])
    topo = topology.get_checked(extra.get("topo", "kinect_v2"))
    index = topo.index
    bodies: list[Body] = []
    ids: set[str] = set()
    xyz: Xyz | None = None
    state: States | None = None
    seen: set[int] = set()
    body_id = ""
    for lineno, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words:
            continue
        if words[0] == "body":
            if xyz is not None and state is not None:
                bodies.append(Body(body_id, xyz, state))
            xyz = state = None
            if len(words) not in (2, 3) or (len(words) == 3 and words[2] != "lost"):
                raise FrameError(f"line {lineno}: expected 'body <id>[ lost]'", "syntax")
            body_id = words[1]
            if body_id in ids:
                raise FrameError(f"line {lineno}: duplicate body {body_id!r}", "duplicate")
            ids.add(body_id)
            if len(ids) > max_bodies:
                raise FrameError(f"line {lineno}: more than {max_bodies} bodies", "too_many_bodies")
            if len(words) == 3:
                bodies.append(Body(body_id))
            else:
                xyz = np.zeros((topo.n_joints, 3))
                state = np.zeros(topo.n_joints, dtype=np.int8)
                seen = set()
            continue
        if xyz is None or state is None:
            raise FrameError(f"line {lineno}: joint line outside a tracked body block", "syntax")
        if len(words) != 5:
            raise FrameError(f"line {lineno}: expected '<joint> <x> <y> <z> <state>'", "syntax")
        j = index.get(words[0])
        if j is None:
            raise FrameError(f"line {lineno}: unknown joint {words[0]!r}", "unknown_joint")
        if j in seen:
            raise FrameError(f"line {lineno}: duplicate joint {words[0]!r}", "duplicate")
        seen.add(j)
        code = STATE_OF.get(words[4])
        if code is None:
            raise FrameError(f"line {lineno}: unknown state {words[4]!r}", "bad_state")
        row = xyz[j]
        row[0] = number(words[1], lineno, "x")
        row[1] = number(words[2], lineno, "y")
        row[2] = number(words[3], lineno, "z")
        state[j] = code
    if xyz is not None and state is not None:
        bodies.append(Body(body_id, xyz, state))
    return Frame(seq, t, tuple(bodies), extra)


@lru_cache(maxsize=256)
def _frame_format(name: str, lost: tuple[bool, ...]) -> str:
    """The %-format of a frame's bodies: ``lost`` says which are lost, in order."""
    joints = "".join(f"\n{j} %.4f %.4f %.4f %s" for j in topology.get(name).joints)
    return "".join("\nbody %s lost" if gone else "\nbody %s" + joints for gone in lost) + "\n"


def serialize(frame: Frame) -> bytes:
    """Encode a Frame as SKEL/1 (4 decimals: 0.1 mm). ``parse(serialize(f))`` round-trips.

    Three or more tracked bodies (before any lost one, as ``SensorPipeline.tick`` orders
    them) are written by table look-ups over all their numbers at once (``_lines``: ~1.5× as
    fast for 6 bodies, the same for 3); fewer, or numbers those tables do not take, by one
    ``%`` format call (``serialize_reference``). Both give exactly the text of ``"%.4f"``
    for each coordinate.
    """
    bodies = frame.bodies
    k = 0
    while k < len(bodies) and bodies[k].xyz is not None and bodies[k].state is not None:
        k += 1
    if k < FEW or any(b.xyz is not None and b.state is not None for b in bodies[k:]):
        return serialize_reference(frame)
    text = _lines(frame.topology, [b.id for b in bodies[:k]],
                  [b.xyz for b in bodies[:k] if b.xyz is not None],
                  [b.state for b in bodies[:k] if b.state is not None])
    if text is None:
        return serialize_reference(frame)
    head = [f"{MAGIC} seq={frame.seq} t={frame.t:.6f}"]
    head.extend(f"{key}={v}" for key, v in frame.extra.items())
    tail = "".join([f"body {b.id} lost\n" for b in bodies[k:]])
    return b"".join(((" ".join(head) + "\n").encode("ascii"), text, tail.encode("ascii")))


def serialize_reference(frame: Frame) -> bytes:
    """``serialize`` by one ``%`` format call for the whole frame; its cells (body id, then x y
    z state per joint) are laid out by C-level zips of each body's columns."""
    head = [f"{MAGIC} seq={frame.seq} t={frame.t:.6f}"]
    head.extend(f"{k}={v}" for k, v in frame.extra.items())
    lost = tuple(b.xyz is None or b.state is None for b in frame.bodies)
    values: list[object] = []
    for body in frame.bodies:
        values.append(body.id)
        if body.xyz is not None and body.state is not None:
            x, y, z = body.xyz.T.tolist()
            values += chain.from_iterable(zip(x, y, z, [LETTERS[s] for s in body.state.tolist()],
                                              strict=True))
    return (" ".join(head) + _frame_format(frame.topology, lost) % tuple(values)).encode("ascii")


# -- the look-up writer --------------------------------------------------------------------
# A joint line is a row of 8-byte words: its name (NUL-padded), one word per coordinate
# (" 1.2345" or " -1.2345": every value under 10 m, with its sign, in one word), and
# " <state>\n"; each body's rows follow a row holding "body <id>\n". The NUL bytes are dropped
# at the end. The coordinate words come from one table of every count of 0.1 mm under 10 m.

LIMIT = 100_000  # 0.1 mm counts the table holds: |x| < 10 m


@cache
def _tables() -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.uint64]]:
    """(count of 0.1 mm + LIMIT·negative → its word ``" [-]d.dddd"``, state → ``" S\n"``)."""
    v = np.arange(LIMIT)
    cells = np.zeros((2, LIMIT, 8), dtype=np.uint8)
    digits = [v // 10000, v // 1000 % 10, v // 100 % 10, v // 10 % 10, v % 10]
    for neg in (0, 1):
        row = cells[neg]
        row[:, 0] = ord(" ")
        row[:, neg] = ord("-") if neg else ord(" ")
        row[:, neg + 1] = digits[0] + 48
        row[:, neg + 2] = ord(".")
        for k in range(4):
            row[:, neg + 3 + k] = digits[k + 1] + 48
    words = cells.reshape(-1, 8).view(np.uint64).reshape(-1)
    states = np.frombuffer(b"".join(f" {c}\n".encode().ljust(8, b"\0") for c in LETTERS),
                           dtype=np.uint64)
    return words, states


@lru_cache(maxsize=16)
def _rows(name: str) -> tuple[npt.NDArray[np.uint64], int]:
    """A topology's joint lines with their names filled in (J, W words), and the words of the
    name."""
    joints = topology.get(name).joints
    nw = max((len(j) + 7) // 8 for j in joints)
    tpl = np.zeros((len(joints), nw + 4), dtype=np.uint64)
    for i, j in enumerate(joints):
        tpl[i, :nw] = np.frombuffer(j.encode("ascii").ljust(8 * nw, b"\0"), dtype=np.uint64)
    return tpl, nw


def _lines(name: str, ids: list[str], xyz: list[Xyz], state: list[States]) -> bytes | None:
    """``body <id>`` and the joint lines of each tracked body (``xyz (J,3)``, ``state (J,)``),
    or None when a number is not finite, not under 10 m in magnitude, or within 1e-5 of 0.1 mm
    of a rounding tie (then Python's formatting decides), or an id is too long for a row.
    Otherwise ``rint(|x|·10⁴)`` is the correctly rounded count of 0.1 mm that ``"%.4f"``
    writes (|x|·10⁴ is within 1e-11 of the exact product), and the sign is x's own, as
    ``"%.4f"`` writes ``-0.0000``."""
    tpl, nw = _rows(name)
    n_joints, K = len(tpl), len(ids)
    if any(p.shape != (n_joints, 3) for p in xyz) or any(s.shape != (n_joints,) for s in state):
        return None
    width = 8 * tpl.shape[1]
    heads = [f"body {i}\n".encode("ascii") for i in ids]
    if any(len(h) > width or b"\0" in h for h in heads):  # (a NUL would be dropped)
        return None
    x = np.concatenate(xyz).reshape(K, n_joints, 3).astype(np.float64, copy=False)
    scaled = np.abs(x) * 1e4
    n = np.rint(scaled)  # half to even, as at a tie (which is excluded below)
    scaled -= n
    if not (np.abs(scaled, out=scaled).max() < 0.49999 and n.max() < LIMIT - 0.5):  # NaN: no
        return None
    index = n.astype(np.intp)
    index += LIMIT * np.signbit(x)
    words, states = _tables()
    buf = np.empty((K, n_joints + 1, tpl.shape[1]), dtype=np.uint64)
    buf[:, 1:] = tpl
    buf[:, 0] = np.frombuffer(b"".join([h.ljust(width, b"\0") for h in heads]),
                              dtype=np.uint64).reshape(K, -1)
    buf[:, 1:, nw:nw + 3] = words[index]
    buf[:, 1:, -1] = states[np.concatenate(state).reshape(K, n_joints)]
    raw = buf.view(np.uint8).reshape(-1)
    text: bytes = raw[raw != 0].tobytes()
    return text
