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
from operator import attrgetter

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

    Body blocks are found by splitting on ``"\\nbody "``; as ``serialize`` writes them, they are
    read by byte positions (``_plain_bodies``); else each block's joint lines are split once
    into tokens whose positions say what they are, and the coordinates of all bodies converted
    in one call into one ``(bodies, J, 3)`` array whose rows the bodies view. Every check of the
    reference parser is made."""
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
    plain = _plain_bodies(chunks[1:], topo)
    if plain is not None:
        return Frame(seq, t, plain, extra)
    index = topo.index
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
        joints = list(map(index.__getitem__, cells[0::6]))  # KeyError: an unknown joint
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
    xyz = np.zeros((n_tracked, n_joints, 3))
    state = np.zeros((n_tracked, n_joints), dtype=np.int8)
    b_of = np.repeat(np.arange(n_tracked), [len(r) for r in rows])
    j_of = np.array([j for r in rows for j in r], dtype=np.intp)
    xyz[b_of, j_of] = columns.T
    state[b_of, j_of] = codes
    return Frame(seq, t, _assemble(ids, lost, xyz, state), extra)


def _assemble(ids: list[str], lost: list[bool], xyz: Xyz, state: States) -> tuple[Body, ...]:
    """The bodies ``ids`` in order, the tracked ones viewing the rows of ``xyz (K,J,3)`` and
    ``state (K,J)`` in turn."""
    rows = zip(xyz, state, strict=True)  # (iterating the arrays makes the row views in C)
    return tuple(Body(i) if gone else Body(i, *next(rows))
                 for i, gone in zip(ids, lost, strict=True))


def _plain_bodies(chunks: list[str], topo: topology.Topology) -> tuple[Body, ...] | None:
    """The bodies of a message as ``serialize`` writes it, else None (``_one_pass`` goes on).
    ``chunks`` (the text between ``"\nbody "``s) are ``<id> lost``, or ``<id>`` and its joint
    lines; those of all tracked bodies go to ``_fixed`` in one string."""
    if chunks and chunks[-1].endswith("\n"):
        chunks[-1] = chunks[-1][:-1]
    ids: list[str] = []
    lost: list[bool] = []
    blocks: list[str] = []
    for chunk in chunks:
        head, nl, block = chunk.partition("\n")
        if nl and block and head and " " not in head:
            blocks.append(block)
        elif not nl and head.endswith(" lost") and head[:-5] and " " not in head[:-5]:
            head = head[:-5]
        else:
            return None
        ids.append(head)
        lost.append(not nl)
    if len(set(ids)) != len(ids):
        return None
    if not blocks:
        return tuple(Body(i) for i in ids)
    arrays = _fixed("\n".join(blocks), topo.joints, len(blocks))
    return None if arrays is None else _assemble(ids, lost, *arrays)


# -- the fixed-layout reader ----------------------------------------------------------------
# Joint lines as serialize writes them ("<name> [-]d.dddd [-]d.dddd [-]d.dddd <S>") have one
# layout per joint once each " -" is made "-": the name, three 7-byte fields " d.dddd" or
# "-d.dddd", then " <S>". The lines of all bodies are then read by their byte positions, which
# depend only on the topology and the number of bodies.

_PLAIN = bytes.maketrans(b"0123456789-", b"0000000000 ")  # digits → 0, "-" → " "
_PLACES = np.array([0.0, 1e4, 0.0, 1e3, 1e2, 1e1, 1.0])  # "-d.dddd": each byte's place, 0.1 mm
_ASCII_ZERO = 48 * float(_PLACES.sum())  # what the places add up to over b"0" bytes
_SCALE = np.zeros(256)  # a field's first byte → the count of 0.1 mm in one metre, signed
_SCALE[ord(" ")], _SCALE[ord("-")] = 1e4, -1e4
_SPACED_STATE = np.full(65536, -1, dtype=np.int8)  # the two bytes " S" as one uint16 → S's code
for _letter, _code in STATE_OF.items():
    _SPACED_STATE[np.frombuffer(f" {_letter}".encode(), dtype=np.uint16)[0]] = _code


@lru_cache(maxsize=64)
def _layout(joints: tuple[str, ...], n_bodies: int
            ) -> tuple[bytes, npt.NDArray[np.intp], npt.NDArray[np.intp]] | None:
    """``n_bodies`` bodies' lines, every joint in wire order, joined as ``_PLAIN`` makes them
    (``?`` for each state); where to read each line's " <S>" (``L·2``, L = K·J lines) then its
    three 7-byte fields (``L·3·7``); where the states are. None when a name is not all letters."""
    if not all(name.isascii() and name.isalpha() for name in joints):
        return None
    lines = [f"{name}{' 0.0000' * 3} ?" for name in joints] * n_bodies
    state = np.cumsum([len(line) + 1 for line in lines]) - 2  # (L,) the byte before each "\n"
    fields = state[:, None] - 22 + np.arange(21)  # (L, 21): the 21 bytes before " <S>"
    spaced = state[:, None] + np.arange(-1, 1)  # (L, 2)
    return "\n".join(lines).encode("ascii"), np.concatenate([spaced.ravel(), fields.ravel()]), state


def _fixed(lines: str, joints: tuple[str, ...], n_bodies: int) -> tuple[Xyz, States] | None:
    """``xyz (K,J,3)`` and ``state (K,J)`` of ``K = n_bodies`` bodies from their joint lines
    (``lines``, joined by newlines) when each body has every joint once, in wire order, and
    every coordinate is written ``[-]d.dddd`` after a single space (``"%.4f"`` of a value
    under 10 m, as ``serialize`` writes it), else None.

    With each " -" made "-", the lines must be ``_layout``'s once digits are 0 and signs spaces,
    but for the states; and every "-" a sign there, from a " -" (the field's own space)."""
    layout = _layout(joints, n_bodies)
    if layout is None:
        return None
    want, where, states = layout
    text = lines.encode("ascii")
    packed = text.replace(b" -", b"-")
    plain = bytearray(packed).translate(_PLAIN)
    if len(plain) != len(want):
        return None
    np.frombuffer(plain, dtype=np.uint8)[states] = ord("?")
    cells = np.frombuffer(packed, dtype=np.uint8).take(where)
    state = _SPACED_STATE.take(cells[:2 * len(states)].view(np.uint16))  # " <S>": no "-" there
    fields = cells[2 * len(states):].reshape(-1, 7)  # (3L, 7): " d.dddd" or "-d.dddd"
    if plain != want or len(text) - len(packed) != packed.count(b"-") or state.min() < 0:
        return None  # (so every "-" is a field's sign, and came with its space)
    # n = Σ digit·place, an exact integer count of 0.1 mm; n / ±10⁴ is correctly rounded, so
    # it is the double nearest the decimal, as float() reads it (and -0.0 for "-0.0000")
    xyz = fields @ _PLACES
    xyz -= _ASCII_ZERO
    xyz /= _SCALE.take(fields[:, 0])
    return xyz.reshape(n_bodies, -1, 3), state.reshape(n_bodies, -1)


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

    Tracked bodies before any lost one (as ``SensorPipeline.tick`` orders them) are written by
    table look-ups over all their numbers at once (``_lines``); other frames, or numbers those
    tables do not take, by one ``%`` format call (``serialize_reference``). Both give exactly
    the text of ``"%.4f"`` for each coordinate.
    """
    if not frame.bodies:  # (nothing to look up)
        return serialize_reference(frame)
    ids, xyz, state = zip(*map(attrgetter("id", "xyz", "state"), frame.bodies), strict=True)
    tracked = [x is not None and s is not None for x, s in zip(xyz, state, strict=True)]
    k = tracked.index(False) if False in tracked else len(tracked)
    text = _lines(frame.topology, ids[:k], xyz[:k], state[:k]) if k else b""
    if text is None or True in tracked[k:]:  # (a tracked body after a lost one)
        return serialize_reference(frame)
    head = f"{MAGIC} seq={frame.seq} t={frame.t:.6f}"
    if frame.extra:
        head = " ".join([head, *[f"{key}={v}" for key, v in frame.extra.items()]])
    tail = "".join([f"body {i} lost\n" for i in ids[k:]]) if k < len(ids) else ""
    return b"".join((head.encode("ascii"), b"\n", text, tail.encode("ascii")))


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
# (" -1.2345", or "\0 1.2345": every value under 10 m, with its sign, in one word), and
# " <state>\n"; each body's rows follow a row holding "body <id>\n". The NUL bytes are dropped
# at the end. The coordinate words come from one table of every count of 0.1 mm under 10 m.

LIMIT = 100_000  # 0.1 mm counts the table holds: |x| < 10 m


@cache
def _tables() -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.uint64]]:
    """(±(n + 1) → the word of ±n counts of 0.1 mm, a negative index counting from the end;
    state → ``" S\n"``)."""
    v = np.arange(LIMIT)
    cells = np.zeros((2, LIMIT, 8), dtype=np.uint8)
    cells[:, :, 1] = ord(" ")
    cells[1, :, 0], cells[1, :, 1] = ord(" "), ord("-")
    cells[:, :, 2], cells[:, :, 3] = v // 10000 + 48, ord(".")
    for k in range(4):
        cells[:, :, 4 + k] = v // 10 ** (3 - k) % 10 + 48
    words = np.concatenate([np.zeros(1, dtype=np.uint64), cells[0].view(np.uint64)[:, 0],
                            cells[1, ::-1].view(np.uint64)[:, 0]])
    states = np.frombuffer(b"".join(f" {c}\n".encode().ljust(8, b"\0") for c in LETTERS),
                           dtype=np.uint64)
    return words, states


@lru_cache(maxsize=16)
def _rows(name: str, ids: tuple[str, ...]) -> tuple[npt.NDArray[np.uint64], int] | None:
    """The rows of ``ids``' bodies, ``(K, J + 1, W)`` words, with the ``body <id>`` rows and
    the joint names filled in, and the words of a name; None when an id does not fit a row."""
    joints = topology.get(name).joints
    nw = max((len(j) + 7) // 8 for j in joints)
    tpl = np.zeros((len(ids), len(joints) + 1, nw + 4), dtype=np.uint64)
    for i, j in enumerate(joints):
        tpl[:, i + 1, :nw] = np.frombuffer(j.encode("ascii").ljust(8 * nw, b"\0"), dtype=np.uint64)
    for k, body_id in enumerate(ids):
        head = f"body {body_id}\n".encode("ascii")
        if len(head) > 8 * (nw + 4) or b"\0" in head:  # (a NUL would be dropped)
            return None
        tpl[k, 0] = np.frombuffer(head.ljust(8 * (nw + 4), b"\0"), dtype=np.uint64)
    return tpl, nw


def _lines(name: str, ids: tuple[str, ...], xyz: tuple[Xyz, ...], state: tuple[States, ...]
           ) -> bytes | None:
    """``body <id>`` and the joint lines of each tracked body (``xyz (J,3)``, ``state (J,)``),
    or None when a number is not finite, not under 10 m in magnitude, or within 1e-5 of 0.1 mm
    of a rounding tie (then Python's formatting decides), or an id is too long for a row.
    Otherwise ``rint(x·10⁴)`` is the correctly rounded count of 0.1 mm that ``"%.4f"``
    writes (x·10⁴ is within 1e-11 of the exact product), with x's own sign, as ``"%.4f"``
    writes ``-0.0000``."""
    rows = _rows(name, ids)
    if rows is None:
        return None
    tpl, nw = rows
    x, s = np.concatenate(xyz), np.concatenate(state)
    if x.shape != (tpl.shape[0] * (tpl.shape[1] - 1), 3) or s.shape != x.shape[:1]:
        return None
    c = x * 1e4
    n = np.rint(c)  # half to even, as at a tie (which is excluded below)
    c -= n
    if not (np.abs(c, out=c).max() < 0.49999 and np.abs(n, out=c).max() < LIMIT - 0.5):
        return None  # (NaN: no)
    n += np.copysign(1.0, n)  # ±(count + 1), the sign of -0.0 too
    words, states = _tables()
    buf = tpl.copy()
    buf[:, 1:, nw:nw + 3] = words.take(n.astype(np.intp)).reshape(len(ids), -1, 3)
    buf[:, 1:, -1] = states.take(s).reshape(len(ids), -1)
    text: bytes = buf.tobytes().translate(None, b"\0")
    return text
