"""Recordings: JSON Lines, one MQTT message a line.

``{"t": <arrival or emission time, s>, "topic": "skeleton/raw/<sensor>", "payload": "<SKEL/1>"}``

Readers name the file and line of a bad record; writers flush every line, so an interrupted
recording ends on a whole line, and ``atomic_writer`` publishes a file only once it is complete.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import IO, TypeGuard

from edge.errors import RecordingError

_ESCAPED = bytes(i for i in range(32) if i != 10) + b'"\\\x7f'  # what json escapes, but "\n"


def _quote(text: str) -> str:
    """``text`` as ``json.dumps`` writes a string (``ensure_ascii``). A SKEL/1 payload is
    printable ASCII and newlines, whose only escape is ``\\n``: that is done by one replace
    (json's own encoder, for anything else, costs 2–3× as much per payload)."""
    if text.isascii():
        data = text.encode("ascii")
        if len(data.translate(None, _ESCAPED)) == len(data):
            return '"' + text.replace("\n", "\\n") + '"'
    return json.encoder.encode_basestring_ascii(text)


_quote_topic = lru_cache(maxsize=256)(_quote)  # a recording has a few topics, each on many lines


@dataclass(frozen=True)
class Record:
    """One message: time (s), topic and SKEL/1 payload text."""

    t: float
    topic: str
    payload: str

    def to_json(self) -> str:
        """``{"t":…,"topic":…,"payload":…}``, compact: exactly what ``json.dumps`` writes
        (float repr, ASCII strings), without building an encoder for every line."""
        t = round(self.t, 6)
        if type(t) is not float or not math.isfinite(t):  # an int, NaN/Infinity: json's way
            return json.dumps({"t": t, "topic": self.topic, "payload": self.payload},
                              separators=(",", ":"))
        return (f'{{"t":{float.__repr__(t)},"topic":{_quote_topic(self.topic)},'
                f'"payload":{_quote(self.payload)}}}')


def parse_line(line: str, where: str) -> Record:
    """Decode one JSON line; ``where`` (``file:line``) goes into the error message."""
    try:
        obj = json.loads(line)
    except json.JSONDecodeError as exc:
        raise RecordingError(f"{where}: not JSON ({exc.msg})") from None
    if not isinstance(obj, dict):
        raise RecordingError(f"{where}: expected an object with t, topic, payload")
    t, topic, payload = obj.get("t"), obj.get("topic"), obj.get("payload")
    if not _is_time(t):
        raise RecordingError(f"{where}: t must be a finite number, got {t!r}")
    if not isinstance(topic, str) or not isinstance(payload, str):
        raise RecordingError(f"{where}: topic and payload must be strings")
    return Record(float(t), topic, payload)


def _is_time(t: object) -> TypeGuard[float]:
    """A record's ``t``: a finite number (not a bool)."""
    return isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)


def _open(path: str | os.PathLike[str]) -> IO[str]:
    """The recording at ``path`` for reading; a RecordingError naming it if it cannot be."""
    try:
        return open(path, encoding="utf-8")  # (the caller closes it)
    except OSError as exc:
        raise RecordingError(f"{path}: {exc.strerror}") from None


def read(path: str | os.PathLike[str], errors: list[str] | None = None) -> Iterator[Record]:
    """Yield the records of a file in order. With ``errors`` given, bad lines are noted there
    and skipped; without it the first bad line raises. A last line that has no newline and is
    not a record is a write cut off by a crash (a killed process's append can end mid-line):
    it is skipped (and noted in ``errors``), as it was never a whole record."""
    name = str(path)
    with _open(path) as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line or line.isspace():  # (as "not line.strip()", without copying the line)
                continue
            try:
                yield parse_line(line, f"{name}:{lineno}")
            except RecordingError as exc:
                if not line.endswith("\n"):  # (only the file's last line can lack one)
                    if errors is not None:
                        errors.append(f"{exc}: a write cut off, skipped")
                    return
                if errors is None:
                    raise
                errors.append(str(exc))


def in_order(path: str | os.PathLike[str]) -> bool:
    """Whether the file's records come in time order (ties in file order), so ``read`` can feed
    them to ``edge clean`` as they come instead of holding the whole recording to sort it (an
    hour of six people at 30 Hz is over a gigabyte as records). One quick pass: the time of a
    line as edge writes it is read from its ``{"t":`` prefix, any other line is decoded; bad
    lines are left to ``read`` to report."""
    last = -math.inf
    with _open(path) as fh:
        for line in fh:
            t: object = None
            if line.startswith('{"t":'):
                with contextlib.suppress(ValueError):
                    t = float(line[5:line.index(",", 5)])
            if t is None:
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                t = obj.get("t") if isinstance(obj, dict) else None
            if _is_time(t):
                if t < last:
                    return False
                last = t
    return True


class Writer:
    """Append records to an open text stream, one flushed line each."""

    def __init__(self, fh: IO[str]) -> None:
        self.fh = fh
        self.count = 0

    def write(self, record: Record) -> None:
        self.fh.write(record.to_json() + "\n")
        self.fh.flush()
        self.count += 1

    def write_all(self, records: Iterable[Record]) -> int:
        for r in records:
            self.fh.write(r.to_json() + "\n")
            self.count += 1
        self.fh.flush()
        return self.count


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike[str]) -> Iterator[Writer]:
    """A Writer on a temporary file that replaces ``path`` (fsynced) only on success."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            yield Writer(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _whole(path: str | os.PathLike[str], size: int) -> int:
    """The length of the file up to the end of its last whole line (``size``: its length)."""
    with open(path, "rb") as fh:
        end = size
        while end > 0:
            start = max(end - 65536, 0)
            fh.seek(start)
            cut = fh.read(end - start).rfind(b"\n")
            if cut >= 0:
                return start + cut + 1
            end = start
    return 0


class _Lines:
    """An append-only text file written a whole line at a time, straight to the fd. A write
    that fails (a full disk) is cut back to the last whole line and raised as RecordingError,
    so the file never ends in a torn line and what was there before is kept."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.name = str(path)
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        size = os.fstat(self.fd).st_size
        self.good = _whole(path, size)
        if self.good < size:  # a line torn by a crash: appends start after the last whole
            os.ftruncate(self.fd, self.good)  # one, not glued to it

    def write(self, text: str) -> int:
        data = memoryview(text.encode())
        try:
            while data:
                data = data[os.write(self.fd, data):]
        except OSError as exc:
            with contextlib.suppress(OSError):
                os.ftruncate(self.fd, self.good)
            raise RecordingError(f"{self.name}: {exc.strerror or exc}; it keeps the lines "
                                 "written before") from None
        self.good += len(text.encode())
        return len(text)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        try:
            os.fsync(self.fd)
        except OSError as exc:
            raise RecordingError(f"{self.name}: {exc.strerror or exc}") from None
        finally:
            os.close(self.fd)


@contextlib.contextmanager
def appender(path: str | os.PathLike[str]) -> Iterator[Writer]:
    """A Writer that appends line by line (live recording) and fsyncs on close; a full disk is
    a RecordingError, with the file cut back to its last whole line."""
    try:
        fh = _Lines(path)
    except OSError as exc:
        raise RecordingError(f"{path}: {exc.strerror or exc}") from None
    try:
        yield Writer(fh)  # type: ignore[arg-type]  # the part of IO[str] a Writer uses
    finally:
        fh.close()
