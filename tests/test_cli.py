"""CLI commands through click's CliRunner, and the golden recording."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from edge.cli import cli
from edge.core import frame

DATA = Path(__file__).parent / "data"
GOLDEN = DATA / "Ges01_wavehand.corrected.jsonl"


def _import_and_clean(tmp_path: Path, *extra: str) -> Path:
    runner = CliRunner()
    raw, out = tmp_path / "raw.jsonl", tmp_path / "out.jsonl"
    r = runner.invoke(cli, ["import", "laban", str(DATA / "Ges01_wavehand.csv"), str(raw)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["clean", str(raw), str(out), *extra])
    assert r.exit_code == 0, r.output
    assert "154 raw frames in" in r.output
    return out


def test_golden_recording(tmp_path: Path) -> None:
    """A real MIT-licensed Kinect v2 recording → the expected corrected output (±1 mm).

    Regenerate after a deliberate change of defaults with EDGE_REGEN_GOLDEN=1.
    """
    out = _import_and_clean(tmp_path)
    if os.environ.get("EDGE_REGEN_GOLDEN"):
        GOLDEN.write_text(out.read_text())
    got = [json.loads(line) for line in out.read_text().splitlines()]
    want = [json.loads(line) for line in GOLDEN.read_text().splitlines()]
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert abs(g["t"] - w["t"]) < 1e-6 and g["topic"] == w["topic"]
        fg, fw = frame.parse(g["payload"]), frame.parse(w["payload"])
        assert [b.id for b in fg.bodies] == [b.id for b in fw.bodies]
        for bg, bw in zip(fg.bodies, fw.bodies, strict=True):
            if bg.xyz is None or bw.xyz is None:
                assert bg.lost and bw.lost
                continue
            assert np.abs(bg.xyz - bw.xyz).max() < 1e-3
            np.testing.assert_array_equal(bg.state, bw.state)


def test_clean_is_byte_identical_run_to_run(tmp_path: Path) -> None:
    a = _import_and_clean(tmp_path / "a").read_bytes()
    b = _import_and_clean(tmp_path / "b").read_bytes()
    assert a == b


def test_clean_rate_and_method_options(tmp_path: Path) -> None:
    out = _import_and_clean(tmp_path, "--rate", "90", "--method", "paper")
    ts = np.array([json.loads(x)["t"] for x in out.read_text().splitlines()])
    assert abs(np.median(np.diff(ts)) - 1 / 90) < 1e-4


def test_clean_bad_option_names_key(tmp_path: Path) -> None:
    raw = tmp_path / "raw.jsonl"
    raw.write_text("")
    r = CliRunner().invoke(cli, ["clean", str(raw), str(tmp_path / "o"), "--set", "gate=-2"])
    assert r.exit_code != 0 and "pipeline.gate = '-2'" in r.output
    assert not (tmp_path / "o").exists()


def test_clean_counts_bad_frames_and_lines(tmp_path: Path) -> None:
    raw = tmp_path / "raw.jsonl"
    good = frame.serialize(frame.Frame(1, 0.0, ())).decode()
    raw.write_text(
        json.dumps({"t": 0.0, "topic": "skeleton/raw/a", "payload": "garbage"}) + "\n"
        + "{not json\n"
        + json.dumps({"t": 0.1, "topic": "skeleton/raw/a", "payload": good}) + "\n")
    r = CliRunner().invoke(cli, ["clean", str(raw), str(tmp_path / "o.jsonl")])
    assert r.exit_code == 0, r.output
    assert "dropped: header 1" in r.output and "bad lines: 1" in r.output


def test_import_ntu_if_available(tmp_path: Path) -> None:
    src = Path(__file__).parents[1] / "../shared/data/kinect_v2/ntu_rgbd"
    files = sorted(src.glob("*.skeleton")) if src.exists() else []
    if not files:
        import pytest

        pytest.skip("NTU RGB+D data not present (research use only, never bundled)")
    out = tmp_path / "n.jsonl"
    r = CliRunner().invoke(cli, ["import", "ntu", str(files[0]), str(out), "--sensor", "k2"])
    assert r.exit_code == 0, r.output
    first = json.loads(out.read_text().splitlines()[0])
    assert first["topic"] == "skeleton/raw/k2"
    assert frame.parse(first["payload"]).bodies
