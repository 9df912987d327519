"""RIG/1: one text message per corrected frame, the humanoid rig of all its bodies (docs/rig.md).

::

    RIG/1 seq=<int> t=<float s>[ key=value ...]
    body <id>[ lost]
    <Bone> <qw> <qx> <qy> <qz> <length> <state>[ <ox> <oy> <oz>]
    ...

Every bone of ``rig.NAMES`` appears once per tracked body, in any order. ``q`` is the bone's
rotation relative to its parent (Hips: to the camera frame), ``length`` the head → tail
distance (m), ``state`` the worst joint state of the bone (T, F, I, E). The bones whose head is
not their parent's tail (Hips, the shoulders, the thumbs, the upper legs: ``rig.Table.offset``)
carry the head's offset in the parent's frame (m); the Hips' offset is the hips' position.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from functools import cache

import numpy as np
import numpy.typing as npt

from edge import config
from edge.core import fixed, frame, recording, rig
from edge.errors import FrameError

MAGIC = "RIG/1"
NORM_TOLERANCE = 1e-3  # |‖q‖ − 1| accepted; the parser renormalises

_INDEX = {n: i for i, n in enumerate(rig.NAMES)}


class _Block:
    """One tracked body being parsed."""

    def __init__(self, body_id: str) -> None:
        n = len(rig.NAMES)
        self.id = body_id
        self.rot = np.zeros((n, 4))
        self.length = np.zeros(n)
        self.offset = np.zeros((n, 3))
        self.state = np.zeros(n, dtype=np.int8)
        self.seen: set[int] = set()

    def line(self, words: list[str], lineno: int, tab: rig.Table) -> None:
        b = _INDEX.get(words[0])
        if b is None:
            raise FrameError(f"line {lineno}: unknown bone {words[0][:40]!r}", "unknown_joint")
        if b in self.seen:
            raise FrameError(f"line {lineno}: duplicate bone {words[0]!r}", "duplicate")
        want = 10 if tab.offset[b] else 7
        if len(words) != want:
            raise FrameError(f"line {lineno}: {words[0]} needs {want - 1} values", "syntax")
        q = np.array([frame.number(w, lineno, words[0]) for w in words[1:5]])
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > NORM_TOLERANCE:
            raise FrameError(f"line {lineno}: {words[0]} quaternion norm {norm:.4f}, not 1",
                             "bad_number")
        self.rot[b] = q / norm
        self.length[b] = frame.number(words[5], lineno, "length")
        if self.length[b] < 0:
            raise FrameError(f"line {lineno}: negative length", "bad_number")
        code = frame.STATE_OF.get(words[6])
        if code is None:
            raise FrameError(f"line {lineno}: unknown state {words[6]!r}", "bad_state")
        self.state[b] = code
        if want == 10:
            self.offset[b] = [frame.number(w, lineno, "offset") for w in words[7:10]]
        self.seen.add(b)

    def body(self, lineno: int) -> rig.RigBody:
        if len(self.seen) != len(rig.NAMES):
            missing = [n for i, n in enumerate(rig.NAMES) if i not in self.seen]
            raise FrameError(f"line {lineno}: body {self.id} lacks {', '.join(missing[:3])}",
                             "syntax")
        return rig.RigBody(self.id, self.rot, self.length, self.offset, self.state)


def parse(payload: bytes | bytearray | str, *, max_bodies: int = frame.MAX_BODIES,
          max_bytes: int = frame.MAX_BYTES) -> rig.RigFrame:
    """Parse one RIG/1 message. Raises FrameError naming the line and the problem."""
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
    seq, t, extra = frame.header(lines[0], MAGIC)
    tab = rig.table()
    bodies: list[rig.RigBody] = []
    ids: set[str] = set()
    block: _Block | None = None
    lineno = 1
    for lineno, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words:
            continue
        if words[0] == "body":
            if block is not None:
                bodies.append(block.body(lineno))
                block = None
            if len(words) not in (2, 3) or (len(words) == 3 and words[2] != "lost"):
                raise FrameError(f"line {lineno}: expected 'body <id>[ lost]'", "syntax")
            if words[1] in ids:
                raise FrameError(f"line {lineno}: duplicate body {words[1]!r}", "duplicate")
            ids.add(words[1])
            if len(ids) > max_bodies:
                raise FrameError(f"line {lineno}: more than {max_bodies} bodies",
                                 "too_many_bodies")
            if len(words) == 3:
                bodies.append(rig.RigBody(words[1]))
            else:
                block = _Block(words[1])
            continue
        if block is None:
            raise FrameError(f"line {lineno}: bone line outside a tracked body block", "syntax")
        block.line(words, lineno, tab)
    if block is not None:
        bodies.append(block.body(lineno))
    return rig.RigFrame(seq, t, tuple(bodies), extra)


_LETTERS = np.frombuffer(frame.LETTERS.encode("ascii"), dtype=np.uint8)


@cache
def _layout() -> tuple[fixed.Layout, npt.NDArray[np.intp]]:
    """One body block as a fixed.Layout, and which pose entries (bone · 8 + k) it prints."""
    tab = rig.table()
    parts: list[bytes | fixed.Num | fixed.Char] = []
    pick: list[int] = []
    for i, name in enumerate(rig.NAMES):
        parts.append(name.encode("ascii"))
        for _ in range(4):
            parts += [b" ", fixed.Num(6)]
        parts += [b" ", fixed.Num(4, 3), b" ", fixed.Char()]
        pick += [i * 8 + k for k in range(5)]
        if tab.offset[i]:
            for k in range(3):
                parts += [b" ", fixed.Num(4, 3)]
                pick.append(i * 8 + 5 + k)
        parts.append(b"\n")
    return fixed.layout(parts), np.array(pick, dtype=np.intp)


def serialize(fr: rig.RigFrame) -> bytes:
    """Encode a RigFrame as RIG/1: quaternions to 6 decimals, lengths and offsets to 0.1 mm.
    ``parse(serialize(f))`` round-trips to that precision. All bodies' numbers are written in
    one go (``fixed``); Python's formatting only for what does not fit (a non-finite number)."""
    head = [f"{MAGIC} seq={fr.seq} t={fr.t:.6f}"]
    head.extend(f"{k}={v}" for k, v in fr.extra.items())
    live = [b for b in fr.bodies if not b.lost]
    text = None
    if live:
        pose, states = fr.pose, fr.states
        if pose is None or states is None or len(pose) != len(live):
            pose = np.stack([_pack(b) for b in live])
            states = np.stack([b.state for b in live if b.state is not None])
        lay, pick = _layout()
        text = fixed.render(lay, pose.reshape(len(live), -1).take(pick, axis=1),
                            _LETTERS.take(states))
    if live and text is None:
        return _serialize_slow(fr)
    out = [(" ".join(head) + "\n").encode("ascii")]
    start = 0
    ends = iter(np.cumsum(text[1]).tolist() if text is not None else ())
    for body in fr.bodies:
        if body.lost:
            out.append(f"body {body.id} lost\n".encode("ascii"))
            continue
        assert text is not None
        end = next(ends)
        out += [f"body {body.id}\n".encode("ascii"), text[0][start:end]]
        start = end
    return b"".join(out)


def _pack(b: rig.RigBody) -> npt.NDArray[np.float64]:
    """One body's ``(B, 8)``: rot, length, offset."""
    assert b.rot is not None and b.length is not None and b.offset is not None
    return np.concatenate((b.rot, b.length[:, None], b.offset), axis=1)


def _serialize_slow(fr: rig.RigFrame) -> bytes:
    """``serialize`` by Python's formatting, one number at a time."""
    head = [f"{MAGIC} seq={fr.seq} t={fr.t:.6f}"]
    head.extend(f"{k}={v}" for k, v in fr.extra.items())
    out = [" ".join(head)]
    tab = rig.table()
    for body in fr.bodies:
        if body.rot is None or body.length is None or body.offset is None or body.state is None:
            out.append(f"body {body.id} lost")
            continue
        out.append(f"body {body.id}")
        rot, length, off = body.rot.tolist(), body.length.tolist(), body.offset.tolist()
        for i, name in enumerate(rig.NAMES):
            w, x, y, z = rot[i]
            line = (f"{name} {w:.6f} {x:.6f} {y:.6f} {z:.6f} {length[i]:.4f} "
                    f"{frame.LETTERS[body.state[i]]}")
            if tab.offset[i]:
                ox, oy, oz = off[i]
                line += f" {ox:.4f} {oy:.4f} {oz:.4f}"
            out.append(line)
    return ("\n".join(out) + "\n").encode("ascii")


def with_rig(records: Iterable[recording.Record], cfg: config.Config
             ) -> Iterator[recording.Record]:
    """Corrected records, each followed by its rig on ``<rig.prefix>/<sensor>`` (as the daemon
    publishes it): what ``edge clean --rig`` writes."""
    prefix = cfg.daemon.corrected_prefix + "/"
    rigs: dict[str, rig.Rig] = {}
    for rec in records:
        yield rec
        name = rec.topic[len(prefix):] if rec.topic.startswith(prefix) else ""
        if not name or "/" in name:
            continue
        r = rigs.setdefault(name, rig.Rig(max_twist_speed=cfg.rig.max_twist_speed,
                                          twist_smoothing=cfg.rig.twist_smoothing))
        rf = r.update(frame.parse(rec.payload))
        if rf is not None:
            yield recording.Record(rec.t, f"{cfg.rig.prefix}/{name}",
                                   serialize(rf).decode("ascii"))
