"""Record and replay against a live appliance; a recording cleaned offline matches the daemon."""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PASSWORD, BrokerProcess, PahoClient
from hypothesis import given, settings
from hypothesis import strategies as st
from test_daemon import OUT, RAW, Publisher, messages, start_daemon, wait_for

from edge.cli import cli
from edge.core import frame, recording
from edge.errors import RecordingError


def _poses(records: list[recording.Record]) -> tuple[np.ndarray, np.ndarray]:
    ts, xyz = [], []
    for r in records:
        f = frame.parse(r.payload)
        live = [b for b in f.bodies if b.xyz is not None]
        if live:
            ts.append(f.t)
            xyz.append(np.stack([b.xyz for b in sorted(live, key=lambda b: b.id)]))
    return np.array(ts), np.array(xyz)


def test_record_clean_matches_live_and_replay_drives_the_daemon(
        amqtt_broker: BrokerProcess, tmp_path: Path,
        mqtt_client: Callable[..., PahoClient]) -> None:
    d = start_daemon(amqtt_broker, tmp_path)
    try:
        sub = mqtt_client(amqtt_broker)
        sub.subscribe(OUT)
        pub = Publisher(mqtt_client(amqtt_broker, user="k1"), bodies=2, duration=6.0)
        wait_for(sub, OUT)
        rec = tmp_path / "session.jsonl"
        conn = ["--host", amqtt_broker.host, "--port", str(amqtt_broker.port)]
        r = CliRunner().invoke(cli, ["record", *conn, str(rec), "--topic", RAW, "--topic", OUT,
                                     "--duration", "3"])
        pub.close()
        assert r.exit_code == 0, r.output
        lines = rec.read_text().splitlines()
        assert lines and all(json.loads(line)["payload"] for line in lines)
        records = list(recording.read(rec))
        raw = [x for x in records if x.topic == RAW]
        live = [x for x in records if x.topic == OUT]
        assert len(raw) >= 60 and len(live) >= 120
        cleaned = tmp_path / "clean.jsonl"
        r = CliRunner().invoke(cli, ["clean", str(rec), str(cleaned)])
        assert r.exit_code == 0, r.output
        t_live, x_live = _poses(live)
        t_off, x_off = _poses(list(recording.read(cleaned)))
        # the live daemon started earlier than the recording: compare once both have settled
        keep = t_live > t_live[0] + 1.0
        idx = np.clip(np.searchsorted(t_off, t_live[keep]), 1, len(t_off) - 1)
        nearest = np.where(np.abs(t_off[idx] - t_live[keep]) < np.abs(t_off[idx - 1]
                                                                       - t_live[keep]),
                           idx, idx - 1)
        err = np.linalg.norm(x_off[nearest] - x_live[keep], axis=-1)
        assert np.median(err) < 0.01, np.median(err)  # the same pipeline, to a centimetre

        # replay the raw part into the appliance: the daemon corrects it again
        sub2 = mqtt_client(amqtt_broker)
        sub2.subscribe("skeleton/corrected/#")
        stop = threading.Event()
        result: list[object] = []
        t = threading.Thread(target=lambda: result.append(CliRunner().invoke(
            cli, ["replay", *conn, "--user", "k1", "--password", PASSWORD, str(rec),
                  "--speed", "2"])), daemon=True)
        t.start()
        got = wait_for(sub2, OUT, timeout=10)
        assert frame.parse(got).bodies
        t.join(15)
        stop.set()
        assert result and getattr(result[0], "exit_code", 1) == 0
    finally:
        d.stop()


def test_replay_reads_a_recording_as_it_sends_it(
        amqtt_broker: BrokerProcess, mqtt_client: Callable[..., PahoClient]) -> None:
    """``edge replay`` sends each record as it reads it: the next record is not read until the
    one before is on the broker (a recording is never held whole, so an hour of it replays
    on a Pi), and a loop reads the file again, its frames moved on in ``seq`` and ``t``."""
    from edge import config
    from edge import record as rec

    sub, out = mqtt_client(amqtt_broker), mqtt_client(amqtt_broker)
    sub.subscribe(RAW)
    out.subscribe(RAW)
    recs = [recording.Record(0.05 * k, RAW, f"SKEL/1 seq={k} t={0.05 * k:.6f}\nbody 1 lost\n")
            for k in range(3)]

    def source() -> Iterator[recording.Record]:
        for k, r in enumerate(recs):
            if k:  # (a replay that read ahead would wait here for a message never sent)
                wait_for(sub, RAW, timeout=10)
            yield r

    stop = threading.Event()
    mq = config.Mqtt(host=amqtt_broker.host, port=amqtt_broker.port, username="k1",
                     password=PASSWORD)
    n = rec.replay(mq, source, 4.0, True, stop, lambda k: k >= 6 and stop.set())
    assert n == 6
    got = [frame.parse(p) for _, p in zip(range(6), (p for _, p in messages(out, 10, RAW)),
                                          strict=False)]
    span = 0.1 + 1.0 / 30.0
    assert [(f.seq, round(f.t, 4)) for f in got] == [
        (0, 0.0), (1, 0.05), (2, 0.1),
        (1_000_000, round(span, 4)), (1_000_001, round(span + 0.05, 4)),
        (1_000_002, round(span + 0.1, 4))]


def test_a_broker_that_refuses_the_box_s_own_admin_login_is_read_anonymously(
        amqtt_broker: BrokerProcess, tmp_path: Path) -> None:
    """On a box with its own accounts (``edge run`` made an admin), a client command aimed at
    another broker on the machine without ``--user`` brings the box's admin login, found by
    itself; that broker has accounts of its own and refuses it. The command goes on as anyone
    may (reading is zero-config) instead of failing: recording from it works."""
    from edge import accounts, config

    users_file = tmp_path / "users"
    cfg = tmp_path / "edge.toml"
    cfg.write_text(f'[broker]\nusers_file = "{users_file}"\n')
    env = {"XDG_STATE_HOME": str(tmp_path / "state")}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        setup = accounts.ensure(config.Broker(users_file=str(users_file)))
        assert setup.admin is not None  # the box's admin, whose login the command will find
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    out = tmp_path / "r.jsonl"
    r = CliRunner().invoke(cli, ["--config", str(cfg), "record", "--host", amqtt_broker.host,
                                 "--port", str(amqtt_broker.port), str(out), "--duration", "1"],
                           env=env)
    assert r.exit_code == 0, r.output
    assert "refused this box's admin login" in r.output
    assert "messages recorded" in r.output


def test_watch_shows_a_stream_and_says_when_its_login_is_refused(
        amqtt_broker: BrokerProcess, mqtt_client: Callable[..., PahoClient]) -> None:
    """``edge watch --once``: the rate and bodies of a live stream; a refused login is said
    (exit 2) instead of an empty screen."""
    conn = ["--host", amqtt_broker.host, "--port", str(amqtt_broker.port)]
    pub = Publisher(mqtt_client(amqtt_broker, user="k1"), bodies=2, duration=6.0)
    try:
        r = CliRunner().invoke(cli, ["watch", *conn, "--topic", RAW, "--once",
                                     "--duration", "2"])
    finally:
        pub.close()
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if x.startswith(RAW))
    assert "bodies 2" in line and float(line.split()[1]) > 10.0, line
    r = CliRunner().invoke(cli, ["watch", *conn, "--user", "k1", "--password", "wrong",
                                 "--once", "--duration", "1"])
    assert r.exit_code == 2 and "refused" in r.output, r.output


def test_record_is_whole_lines_when_interrupted(tmp_path: Path) -> None:
    """A writer interrupted mid-session leaves only whole, parseable lines."""
    path = tmp_path / "r.jsonl"
    rec = recording.Record(1.0, RAW, "SKEL/1 seq=1 t=0\n")
    try:
        with recording.appender(path) as w:
            for _ in range(10):
                w.write(rec)
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert [json.loads(x)["t"] for x in path.read_text().splitlines()] == [1.0] * 10


def test_a_line_torn_by_a_crash_is_skipped_and_never_glued_to(tmp_path: Path) -> None:
    """A killed writer's append can end mid-line (Linux cuts a write short at a page boundary
    for a fatal signal): reading skips that torn end and says so, and the next appender starts
    after the last whole line instead of gluing its first record to the fragment."""
    path = tmp_path / "r.jsonl"
    whole = [recording.Record(float(k), RAW, "x" * 5000) for k in range(3)]
    torn = whole[0].to_json()[:2345]
    path.write_text("".join(r.to_json() + "\n" for r in whole[:2]) + torn)
    errors: list[str] = []
    assert list(recording.read(path, errors=errors)) == whole[:2]
    assert len(errors) == 1 and "cut off" in errors[0]
    assert list(recording.read(path)) == whole[:2]  # (no error: a crash is no bad input)
    with recording.appender(path) as w:
        w.write(whole[2])
    assert list(recording.read(path)) == whole  # appended after the last whole line
    path.write_text(torn + "\n" + whole[0].to_json() + "\n")  # torn, then more: bad input
    with pytest.raises(RecordingError, match=":1: not JSON"):
        list(recording.read(path))


def test_shift_moves_seq_and_t() -> None:
    from edge.record import shift

    assert shift("SKEL/1 seq=5 t=1.5 src=2\nbody 1 lost\n", 10, 2.0) == \
        "SKEL/1 seq=15 t=3.500000 src=2\nbody 1 lost\n"


@settings(max_examples=300, deadline=None)
@given(t=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10)),
       topic=st.text(max_size=20),
       payload=st.one_of(st.text(max_size=60),
                         st.text(alphabet=st.characters(min_codepoint=9, max_codepoint=127),
                                 max_size=60)))
def test_a_record_line_is_what_json_dumps_writes(t: float, topic: str, payload: str) -> None:
    """``Record.to_json`` (its own quoting of the usual printable-ASCII-and-newline payload)
    writes exactly what ``json.dumps`` writes, for any time, topic and payload."""
    rec = recording.Record(t, topic, "SKEL/1 seq=1 t=0\n" + payload)
    assert rec.to_json() == json.dumps({"t": round(rec.t, 6), "topic": rec.topic,
                                        "payload": rec.payload}, separators=(",", ":"))


def test_a_recording_in_time_order_streams_through_edge_clean(tmp_path: Path) -> None:
    """A recording in time order (as ``edge record`` writes) is cleaned as it is read: the
    first corrected frames come out after a handful of raw ones, never after the whole file
    (an hour of six people is over a gigabyte as records); one out of order is sorted first,
    with the same output, and a record whose time is not finite is a bad line, named."""
    from edge import config
    from edge.core import clean

    raw = [recording.Record(0.05 + k / 30.0, RAW, frame.serialize(f).decode("ascii"))
           for k, f in enumerate(_frames(90))]
    path = tmp_path / "in.jsonl"
    path.write_text("".join(r.to_json() + "\n" for r in raw))
    assert recording.in_order(path)
    pulled = 0

    def lazily() -> Iterator[recording.Record]:
        nonlocal pulled
        for r in recording.read(path):
            pulled += 1
            yield r

    out = clean.run(lazily(), config.Config(), ordered=True)
    first = next(out)
    assert pulled <= 3 and first.topic == OUT  # taken as it comes, not drained to be sorted
    streamed = [first, *out]
    again = list(reversed(list(recording.read(path))))  # the same records, sorted first
    assert streamed == list(clean.run(again, config.Config()))
    # out of order: edge clean sorts it first, and writes the same file
    shuffled = tmp_path / "shuffled.jsonl"
    shuffled.write_text("".join(r.to_json() + "\n" for r in raw[45:] + raw[:45]))
    assert not recording.in_order(shuffled)
    runner = CliRunner()
    for src in (path, shuffled):
        r = runner.invoke(cli, ["clean", str(src), str(tmp_path / f"{src.stem}.out")])
        assert r.exit_code == 0, r.output
    assert (tmp_path / "in.out").read_bytes() == (tmp_path / "shuffled.out").read_bytes()
    assert (tmp_path / "in.out").read_text().splitlines() == [r.to_json() for r in streamed]
    # a time that is not a finite number: that line is named and skipped, the rest cleaned
    bad = tmp_path / "nan.jsonl"
    lines = path.read_text().splitlines(True)
    lines[10] = '{"t":NaN' + lines[10][lines[10].index(","):]
    bad.write_text("".join(lines))
    r = runner.invoke(cli, ["clean", str(bad), str(tmp_path / "nan.out")])
    assert r.exit_code == 0 and "nan.jsonl:11: t must be a finite number" in r.output
    assert "89 raw frames in" in r.output
    # a file that changes between the check and the read is refused, not mis-ordered
    with pytest.raises(RecordingError, match="out of time order"):
        list(clean.run(again, config.Config(), ordered=True))


def _frames(n: int) -> list[frame.Frame]:
    """``n`` frames of the stand-in's two people at 30 Hz."""
    from edge.sensors import standin

    people = standin.StandIn(2)
    return [people.frame_at(k / 30.0) for k in range(n)]
