"""One validated config: errors name key, value and what is accepted; files written atomically."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from edge import config
from edge.errors import ConfigError


def test_defaults_and_example_round_trip(tmp_path: Path) -> None:
    text = config.example()
    assert all(line.startswith("#") or line.startswith("[") or not line
               for line in text.splitlines())
    uncommented = "\n".join(line[2:] if line.startswith("# ") and " = " in line else line
                            for line in text.splitlines())
    p = tmp_path / "edge.toml"
    p.write_text(uncommented)
    assert config.load(p) == config.Config()
    assert tomllib.loads(uncommented)["pipeline"]["rate"] == 60.0


@pytest.mark.parametrize(("data", "words"), [
    ({"pipeline": {"rate": 0}}, r"pipeline\.rate = 0: expected float from 1 to 500"),
    ({"pipeline": {"rate": "fast"}}, "pipeline.rate = 'fast'"),
    ({"pipeline": {"method": "magic"}}, r"one of 'edge', 'paper'"),
    ({"pipeline": {"rtae": 1}}, "unknown key pipeline.rtae"),
    ({"pipline": {}}, r"unknown section \[pipline\]"),
    ({"broker": {"port": 70000}}, "broker.port = 70000"),
    ({"http": {"enabled": "maybe"}}, "true or false"),
    ({"pipeline": {"window": 2.5}}, "pipeline.window = 2.5"),
    ({"pipeline": {"rate": True}}, "pipeline.rate = True"),
])
def test_bad_values_are_refused_by_name(data: dict[str, dict[str, object]], words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        config.from_dict(data)


def test_overrides_parse_strings_all_or_nothing() -> None:
    cfg = config.with_overrides(config.Config(), {"pipeline.rate": "30", "http.enabled": "off"})
    assert cfg.pipeline.rate == 30.0 and cfg.http.enabled is False
    with pytest.raises(ConfigError, match=r"pipeline\.gate"):
        config.with_overrides(cfg, {"pipeline.rate": "50", "pipeline.gate": "-1"})
    with pytest.raises(ConfigError, match=r"section\.key"):
        config.with_overrides(cfg, {"rate": "50"})


def test_load_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        config.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[pipeline\nrate = 1\n")
    with pytest.raises(ConfigError, match=str(bad)):
        config.load(bad)


def test_env_var_names_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    p = tmp_path / "e.toml"
    p.write_text("[pipeline]\nrate = 90\n")
    monkeypatch.setenv("EDGE_CONFIG", str(p))
    assert config.load().pipeline.rate == 90.0


def test_save_overrides_is_atomic_and_keeps_only_changes(tmp_path: Path) -> None:
    p = tmp_path / "edge.toml"
    p.write_text("[mqtt]\nhost = \"box\"\n")
    cfg = config.save_overrides(p, {"pipeline.process_noise": "3"})
    assert cfg.mqtt.host == "box" and cfg.pipeline.process_noise == 3.0
    again = config.load(p)
    assert again == cfg
    assert "rate" not in p.read_text()
    assert list(tmp_path.iterdir()) == [p]  # no temporary file left behind
    p.chmod(0o600)
    cfg = config.save_overrides(p, {"pipeline.process_noise": "2"})
    assert p.stat().st_mode & 0o777 == 0o600  # a rewrite keeps who may read the file
    with pytest.raises(ConfigError):
        config.save_overrides(p, {"pipeline.rate": "-3"})
    assert config.load(p) == cfg  # a refused change leaves the file as it was


def test_docs_show_the_current_example() -> None:
    """docs/configuration.md embeds `edge config example`; regenerate it when a key changes."""
    docs = (Path(__file__).parents[1] / "docs/configuration.md").read_text()
    assert config.example() in docs, "docs/configuration.md is stale: paste `edge config example`"
