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
from functools import cache

import numpy as np
import numpy.typing as npt

from edge.core import topology
from edge.errors import FrameError

MAGIC = "SKEL/1"

# State codes. Raw: N, I, T. Corrected: T, I, F (fitted), E (estimated).
N, I, T, F, E = 0, 1, 2, 3, 4  # noqa: E741 - the wire letters
LETTERS = "NITFE"
STATE_OF = {"N": N, "I": I, "T": T, "F": F, "E": E, "0": N, "1": I, "2": T}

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


def _number(text: str, lineno: int, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FrameError(f"line {lineno}: bad number {text!r} for {what}", "bad_number") from None
    if not math.isfinite(value):
        raise FrameError(f"line {lineno}: {what} is {text}, not finite", "not_finite")
    return value


def _header(line: str) -> tuple[int, float, dict[str, str]]:
    words = line.split()
    if not words or words[0] != MAGIC:
        shown = line[:40]
        raise FrameError(f"line 1: missing header, expected {MAGIC!r}, got {shown!r}", "header")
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
    t = _number(keys.pop("t"), 1, "t")
    return seq, t, keys


def parse(
    payload: bytes | bytearray | str, *, max_bodies: int = MAX_BODIES, max_bytes: int = MAX_BYTES
) -> Frame:
    """Parse one SKEL/1 message. Raises FrameError naming the line and the problem."""
    if len(payload) > max_bytes:
        raise FrameError(f"message of {len(payload)} bytes exceeds {max_bytes}", "oversize")
    if isinstance(payload, (bytes, bytearray)):
        try:
            text = payload.decode("ascii")
        except UnicodeDecodeError:
            raise FrameError("message is not ASCII text", "encoding") from None
    else:
        text = payload
    lines = text.splitlines()
    if not lines:
        raise FrameError("line 1: empty message", "header")
    seq, t, extra = _header(lines[0])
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
        row[0] = _number(words[1], lineno, "x")
        row[1] = _number(words[2], lineno, "y")
        row[2] = _number(words[3], lineno, "z")
        state[j] = code
    if xyz is not None and state is not None:
        bodies.append(Body(body_id, xyz, state))
    return Frame(seq, t, tuple(bodies), extra)


@cache
def _body_format(name: str) -> str:
    joints = topology.get(name).joints
    return "\n".join(f"{j} %.4f %.4f %.4f %s" for j in joints)


def serialize(frame: Frame) -> bytes:
    """Encode a Frame as SKEL/1 (4 decimals: 0.1 mm). ``parse(serialize(f))`` round-trips."""
    head = [f"{MAGIC} seq={frame.seq} t={frame.t:.6f}"]
    head.extend(f"{k}={v}" for k, v in frame.extra.items())
    out = [" ".join(head)]
    fmt = _body_format(frame.topology)
    for body in frame.bodies:
        if body.xyz is None or body.state is None:
            out.append(f"body {body.id} lost")
            continue
        out.append(f"body {body.id}")
        cells: list[object] = []
        letters = [LETTERS[s] for s in body.state.tolist()]
        for (x, y, z), s in zip(body.xyz.tolist(), letters, strict=True):
            cells += (x, y, z, s)
        out.append(fmt % tuple(cells))
    return ("\n".join(out) + "\n").encode("ascii")
