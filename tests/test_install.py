"""scripts/install and scripts/uninstall into a scratch root; the units checked there by
``systemd-analyze verify`` and ``systemd-analyze security`` (the score docs/service.md gives)."""

from __future__ import annotations

import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from edge import config, discovery

ROOT = Path(__file__).resolve().parent.parent
UNITS = ("edge.service", "edge-broker.service", "edge-correct.service", "edge.target")
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
MAX_EXPOSURE = 1.5  # systemd-analyze security's 0–10 scale; 1.5 is well inside "OK"


def unit_entries(path: Path) -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment of a unit file, repeats kept."""
    out, section = [], ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def values(path: Path, key: str) -> list[str]:
    return [v for _, k, v in unit_entries(path) if k == key]


@pytest.mark.parametrize(("unit", "command"), [("edge.service", "run"),
                                               ("edge-broker.service", "broker"),
                                               ("edge-correct.service", "correct")])
def test_the_services_declare_what_the_issue_asks(unit: str, command: str) -> None:
    path = ROOT / "systemd" / unit
    assert values(path, "ExecStart") == [f"/opt/edge/bin/edge --config /etc/edge/edge.toml "
                                         f"{command}"]
    for key, want in [("Type", "notify"), ("Restart", "on-failure"), ("User", "edge"),
                      ("NoNewPrivileges", "yes"), ("ProtectSystem", "strict"),
                      ("ProtectHome", "yes"), ("PrivateTmp", "yes"), ("StateDirectory", "edge"),
                      ("ConfigurationDirectory", "edge"), ("PartOf", "edge.target"),
                      ("WantedBy", "edge.target")]:
        assert values(path, key) == [want], key
    for key in ("WatchdogSec", "MemoryMax", "RestrictAddressFamilies", "Documentation"):
        assert values(path, key), key
    assert float(values(path, "WatchdogSec")[0]) >= 10


def test_one_layout_at_a_time() -> None:
    """edge.service (`edge run`) and the two-service layout bind the same ports: each conflicts
    with the other, and edge.target pulls in only what is enabled into it."""
    one = ROOT / "systemd" / "edge.service"
    assert set(" ".join(values(one, "Conflicts")).split()) == {"edge-broker.service",
                                                                "edge-correct.service"}
    for unit in ("edge-broker.service", "edge-correct.service"):
        assert values(ROOT / "systemd" / unit, "Conflicts") == ["edge.service"]
    target = ROOT / "systemd" / "edge.target"
    assert not values(target, "Wants") and not values(target, "Requires")
    assert values(one, "ReadWritePaths") == ["-/etc/edge"]  # edge tune persists settings


def test_the_daemon_survives_a_broker_restart() -> None:
    """Ordered after the broker and wanting it, but nothing that would stop it with the broker."""
    path = ROOT / "systemd" / "edge-correct.service"
    assert "edge-broker.service" in " ".join(values(path, "After")).split()
    assert "edge-broker.service" in " ".join(values(path, "Wants")).split()
    for key in ("Requires", "BindsTo", "Requisite"):
        assert not values(path, key), key
    assert not [v for v in values(path, "PartOf") if "broker" in v]


def test_scripts_parse_and_explain_themselves() -> None:
    for name in ("install", "uninstall"):
        script = ROOT / "scripts" / name
        subprocess.run(["bash", "-n", str(script)], check=True, timeout=10)
        text = script.read_text()
        assert "set -euo pipefail" in text
        assert 'cd "$(dirname "$0")/.."' in text
        usage = subprocess.run([str(script), "--help"], capture_output=True, text=True,
                               timeout=10, check=True)
        assert "--root DIR" in usage.stdout
        bad = subprocess.run([str(script), "--bogus"], capture_output=True, text=True, timeout=10,
                             check=False)
        assert bad.returncode == 3
        assert "unknown option" in bad.stderr


@dataclass
class Installed:
    root: Path
    runs: list[subprocess.CompletedProcess[str]]
    edited: str


def _install(root: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    out = subprocess.run([str(ROOT / "scripts" / "install"), "--root", str(root), "--no-deps",
                          *extra], capture_output=True, text=True, timeout=180, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    """Installed three times: into an empty root; again with an /etc/passwd and a config the
    admin edited; and once more, which must change nothing."""
    root = tmp_path_factory.mktemp("root")
    runs = [_install(root)]
    for name in ("passwd", "group", "shadow", "gshadow"):
        (root / "etc" / name).touch()
    conf = root / "etc" / "edge" / "edge.toml"
    example = conf.read_text()
    assert example == config.example()
    assert example.index("[broker]") < example.index("# port = 1883") < example.index("[mqtt]")
    edited = example.replace("# port = 1883", "port = 1884", 1)  # the broker's
    conf.write_text(edited)
    runs.append(_install(root))
    runs.append(_install(root))
    return Installed(root, runs, edited)


def test_layout(installed: Installed) -> None:
    r = installed.root
    prefix = r / "opt" / "edge"
    assert (prefix / "pyvenv.cfg").read_text().count("include-system-site-packages = true") == 1
    assert (prefix / "bin" / "edge").read_text().startswith("#!/opt/edge/bin/python\n")
    for unit in UNITS:
        assert (r / "etc/systemd/system" / unit).read_text() == (ROOT / "systemd" / unit
                                                                  ).read_text()
    assert (r / "etc/sysusers.d/edge.conf").read_text() == (
        ROOT / "systemd/sysusers.d/edge.conf").read_text()
    assert (prefix / "share/doc/edge/service.md").exists()
    # the venv's own edge, not the work tree's
    probe = subprocess.run([str(prefix / "bin" / "python"), "-c",
                            "import edge; print(edge.__file__, edge.__version__)"],
                           capture_output=True, text=True, timeout=30, cwd=r, check=True)
    where, version = probe.stdout.split()
    assert Path(where).is_relative_to(prefix)
    assert version == __import__("edge").__version__


def test_enabled(installed: Installed) -> None:
    if shutil.which("systemctl") is None:
        pytest.skip("no systemctl")
    etc = installed.root / "etc/systemd/system"
    assert (etc / "multi-user.target.wants/edge.target").is_symlink()
    wants = etc / "edge.target.wants"
    layout = ["edge-broker.service", "edge-correct.service"]  # the default: two services
    assert sorted(p.name for p in wants.iterdir()) == layout
    for unit in layout:
        assert (wants / unit).readlink() == Path("/etc/systemd/system") / unit


def test_one_process_layout_and_back(tmp_path: Path) -> None:
    """--one enables edge.service instead of the two services; installing again without it
    goes back: never both layouts in edge.target at once."""
    if shutil.which("systemctl") is None:
        pytest.skip("no systemctl")
    wants = tmp_path / "etc/systemd/system/edge.target.wants"
    _install(tmp_path, "--one")
    assert sorted(p.name for p in wants.iterdir()) == ["edge.service"]
    _install(tmp_path)
    assert sorted(p.name for p in wants.iterdir()) == ["edge-broker.service",
                                                       "edge-correct.service"]


def test_user_created_once_and_only_where_there_is_a_passwd(installed: Installed) -> None:
    first, second, third = installed.runs
    assert "not creating the edge user" in first.stdout
    lines = (installed.root / "etc/passwd").read_text().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["edge"]
    home, shell = lines[0].split(":")[5:7]
    assert (home, shell) == ("/var/lib/edge", "/usr/sbin/nologin")
    assert "not creating" not in second.stdout + third.stdout


def test_config_example_kept_once_edited(installed: Installed) -> None:
    first, second, third = installed.runs
    assert "example config" in first.stdout
    assert "kept the existing" in second.stdout
    assert "kept the existing" in third.stdout
    conf = installed.root / "etc/edge/edge.toml"
    assert conf.read_text() == installed.edited
    assert installed.edited != config.example()
    assert conf.stat().st_mode & 0o777 == 0o664
    assert (installed.root / "etc/edge").stat().st_mode & 0o7777 == 0o2775


def test_avahi_file_rendered_from_the_config(installed: Installed) -> None:
    got = (installed.root / "etc/avahi/services/edge.service").read_text()
    cfg = config.load(installed.root / "etc/edge/edge.toml")
    assert cfg.broker.port == 1884
    assert got == discovery.avahi_xml(cfg)
    assert "<port>1884</port>" in got


def _analysis_root(installed: Installed) -> Path:
    """The scratch root plus the system's own units, which edge's units refer to."""
    if SYSTEMD_ANALYZE is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    lib = installed.root / "usr/lib/systemd/system"
    if not lib.exists():
        shutil.copytree("/usr/lib/systemd/system", lib, symlinks=True)
    return installed.root


def test_systemd_analyze_verify(installed: Installed) -> None:
    root = _analysis_root(installed)
    out = subprocess.run([str(SYSTEMD_ANALYZE), "verify", f"--root={root}", *UNITS],
                         capture_output=True, text=True, timeout=60, cwd=root, check=False)
    assert out.returncode == 0, out.stderr
    assert [ln for ln in (out.stdout + out.stderr).splitlines() if "edge" in ln] == []


@pytest.mark.parametrize("unit", UNITS[:3])
def test_systemd_analyze_security(installed: Installed, unit: str) -> None:
    root = _analysis_root(installed)
    out = subprocess.run([str(SYSTEMD_ANALYZE), "security", "--offline=yes", f"--root={root}",
                          f"--threshold={round(MAX_EXPOSURE * 10)}", unit],
                         capture_output=True, text=True, timeout=60, cwd=root, check=False)
    m = re.search(rf"Overall exposure level for {re.escape(unit)}: (\d+\.\d)", out.stdout)
    assert m, out.stdout + out.stderr
    score = float(m.group(1))
    assert out.returncode == 0, out.stdout
    assert score <= MAX_EXPOSURE, out.stdout
    doc = (ROOT / "docs" / "service.md").read_text()
    assert re.search(rf"^\| `{re.escape(unit)}` \| {m.group(1)} ", doc, re.M), (
        f"docs/service.md should record {unit}'s measured exposure {score}")


def test_uninstall_then_purge(installed: Installed) -> None:
    """Runs last in this module: removes what the tests above looked at."""
    r = installed.root
    run = [str(ROOT / "scripts" / "uninstall"), "--root", str(r)]
    for _ in range(2):  # the second time is harmless
        out = subprocess.run(run, capture_output=True, text=True, timeout=60, check=False)
        assert out.returncode == 0, out.stdout + out.stderr
        assert not (r / "opt/edge").exists()
        left = sorted(p.relative_to(r).as_posix() for p in r.rglob("*edge*")
                      if not p.is_relative_to(r / "usr/lib/systemd"))
        assert left == ["etc/edge", "etc/edge/edge.toml"], left
    out = subprocess.run([*run, "--purge"], capture_output=True, text=True, timeout=60,
                         check=False)
    assert out.returncode == 0, out.stdout + out.stderr
    assert not (r / "etc/edge").exists()
    assert "edge:" not in (r / "etc/passwd").read_text()
