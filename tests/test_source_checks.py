"""Static checks of the source: ruff's lint rules and mypy's types (pyproject.toml's settings).

The source tree (services/<name>/, shared/, app/) is installed under other import names
(`lensdff.planner`, `lensdff.shared`, pyproject's `package-dir`), which mypy cannot map
from the tree itself; it checks a folder of links that has the installed layout.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ["services", "shared", "app", "benchmarks", "tests", "scripts"]


def _run(*command: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *command], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def test_ruff_finds_nothing():
    sources = [name for name in SOURCES if (ROOT / name).exists()]
    lint = _run("ruff", "check", *sources)
    assert lint.returncode == 0, lint.stdout + lint.stderr
    form = _run("ruff", "format", "--check", *sources)
    assert form.returncode == 0, form.stdout + form.stderr


def test_mypy_finds_nothing(tmp_path: Path):
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    package_dir: dict[str, str] = setuptools["package-dir"]
    namespace = {name.split(".")[0] for name in package_dir}
    assert len(namespace) == 1, package_dir
    (top,) = namespace
    (tmp_path / top).mkdir()
    (tmp_path / top / "__init__.py").touch()
    for name, folder in package_dir.items():
        (tmp_path / name.replace(".", "/")).symlink_to(ROOT / folder, target_is_directory=True)
    check = _run(
        "mypy",
        "--config-file",
        str(ROOT / "pyproject.toml"),
        "--cache-dir",
        str(tmp_path / ".mypy_cache"),
        "-p",
        top,
        cwd=tmp_path,
    )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "no issues found" in check.stdout
