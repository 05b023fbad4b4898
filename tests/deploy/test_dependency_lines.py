"""Each service runs on the shared dependencies plus its own extra (pyproject.toml), as its
image installs them (docker/Dockerfile): every module of the service imports in a process
where the distributions outside that set cannot be imported.
"""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import tomllib
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[2]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
SERVICES = ("perception", "distill", "planner", "evaluator")


def _name(text: str) -> str:
    return re.sub(r"[-_.]+", "-", text).lower()


def closure(requirements: list[str]) -> set[str]:
    """The distributions `requirements` install, with everything they require in turn."""
    seen: set[str] = set()
    todo = [Requirement(text) for text in requirements]
    while todo:
        requirement = todo.pop()
        if requirement.marker is not None and not requirement.marker.evaluate({"extra": ""}):
            continue
        name = _name(requirement.name)
        if name in seen:
            continue
        seen.add(name)
        try:
            todo.extend(Requirement(text) for text in metadata.requires(name) or [])
        except metadata.PackageNotFoundError:
            continue  # a marker-less optional part nobody installed here
    return seen


def image_site(folder: Path, allowed: set[str]) -> Path:
    """A folder holding only the installed distributions in `allowed` (links to their
    top-level modules and metadata) and the project's packages: the image's site-packages."""
    for dist in metadata.distributions():
        if _name(dist.metadata["Name"]) not in allowed or _name(dist.metadata["Name"]) == "lensdff":
            continue
        for top in {Path(str(file)).parts[0] for file in dist.files or []}:
            source = Path(str(dist.locate_file(top)))
            if top == ".." or top.endswith(".pth") or not source.exists():
                continue
            if not (folder / top).exists():
                (folder / top).symlink_to(source)
    package_dir = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    (folder / "lensdff").mkdir()
    for name, source in package_dir["package-dir"].items():
        (folder / name.replace(".", "/")).symlink_to(ROOT / source, target_is_directory=True)
    return folder


IMPORT_ALL = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    package = importlib.import_module(f"lensdff.{sys.argv[1]}")
    for module in pkgutil.walk_packages(package.__path__, f"{package.__name__}."):
        importlib.import_module(module.name)
    print("imported", sys.argv[1])
    """
)


def test_the_closure_sees_transitive_requirements() -> None:
    # Only as good as this: matplotlib comes with pytorch-kinematics, a shared dependency.
    shared = closure(PROJECT["dependencies"])
    assert {"torch", "pytorch-kinematics", "matplotlib"} <= shared
    assert "pybullet" not in shared and "open3d" not in shared


def test_the_image_site_hides_what_is_not_allowed(tmp_path: Path) -> None:
    site = image_site(tmp_path, closure(PROJECT["dependencies"]))
    check = "import numpy, lensdff.shared.settings\ntry:\n import pybullet\nexcept ImportError:\n"
    check += " print('hidden')"
    run = subprocess.run(
        [sys.executable, "-S", "-c", check],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(site)},
        timeout=120,
    )
    assert run.stdout.strip() == "hidden", run.stderr


@pytest.mark.parametrize("service", SERVICES)
def test_a_service_imports_with_only_its_own_extra(service: str, tmp_path: Path) -> None:
    extras = PROJECT["optional-dependencies"]
    site = image_site(tmp_path, closure(PROJECT["dependencies"] + extras[service]))
    run = subprocess.run(
        [sys.executable, "-S", "-c", IMPORT_ALL, service],
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(site), "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"},
        timeout=300,
    )
    assert run.returncode == 0, f"{service} needs more than its extra:\n{run.stderr[-3000:]}"
