"""The house as contracts: a pure ``edge/core/``, no import cycles, no module over ~500 lines.

The contracts live in pyproject.toml (``[tool.importlinter]``) and are run with import-linter's
own ``lint-imports``, as ``scripts/check`` does. One test breaks the contract on purpose, in a copy
of the package, to show the check can fail.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = Path(sys.executable).with_name("lint-imports")
MAX_LINES = 520  # "about 500": a module that needs more is two ideas
# the edge modules core may use, beside itself
CORE_MAY_USE = {"edge", "edge.config", "edge.errors"}

pytestmark = pytest.mark.skipif(not LINT.exists(), reason="import-linter is not installed")


def _contracts() -> list[dict[str, object]]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return list(cfg["tool"]["importlinter"]["contracts"])


def _lint(cwd: Path, pythonpath: Path) -> subprocess.CompletedProcess[str]:
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(pythonpath), "HOME": str(cwd)}
    return subprocess.run([str(LINT), "--no-logo", "--no-cache"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120, check=False)


def test_contracts_are_kept() -> None:
    out = _lint(ROOT, ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


def test_a_core_module_importing_paho_breaks_the_contract(tmp_path: Path) -> None:
    """The deliberate bad import: a copy of the package whose pipeline imports paho."""
    shutil.copytree(ROOT / "edge", tmp_path / "edge",
                    ignore=shutil.ignore_patterns("__pycache__", "static", "data"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    bad = tmp_path / "edge" / "core" / "pipeline.py"
    bad.write_text(bad.read_text() + "\nimport paho.mqtt.client  # noqa\n")
    out = _lint(tmp_path, tmp_path)
    assert out.returncode != 0, out.stdout
    assert "edge.core.pipeline -> paho" in out.stdout


def test_the_contract_names_every_io_module() -> None:
    """A new module outside core is forbidden to core without anyone remembering to add it."""
    core = next(c for c in _contracts() if c["id"] == "core-pure")
    forbidden = set(core["forbidden_modules"])  # type: ignore[call-overload]
    top = {f"edge.{p.stem}" for p in (ROOT / "edge").iterdir()
           if (p.suffix == ".py" or (p / "__init__.py").exists())
           and p.stem not in ("__init__", "__main__", "core", "data")}
    missing = top - forbidden - CORE_MAY_USE
    assert not missing, f"add to [tool.importlinter] core-pure forbidden_modules: {missing}"


def test_no_import_cycles() -> None:
    graph = grimp.build_graph("edge", exclude_type_checking_imports=True)  # runtime imports
    cycles = []
    for m in sorted(graph.modules):
        for dep in graph.find_modules_directly_imported_by(m):
            if dep.startswith("edge") and graph.chain_exists(dep, m):
                cycles.append(f"{m} -> {dep}")
    assert not cycles, cycles


def test_no_module_over_about_500_lines() -> None:
    big = {str(p.relative_to(ROOT)): n for p in (ROOT / "edge").rglob("*.py")
           if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not big, big
