"""Imports run one way: services and the application use `shared/`; `shared/` uses no
service and not the application; the application reaches services through the client and
the messages only; no service imports another service or the application.

Every import statement counts, at module level or inside a function (a lazy import is
still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("perception", "distill", "planner", "evaluator")


def imported_modules(source: Path) -> set[str]:
    """The dotted names `source` imports (`from a.b import c` gives a.b and a.b.c)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source.read_text(), str(source))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def offending(folder: str, forbidden: tuple[str, ...]) -> list[str]:
    found = []
    for source in sorted((ROOT / folder).rglob("*.py")):
        for name in sorted(imported_modules(source)):
            if any(name == f or name.startswith(f"{f}.") for f in forbidden):
                found.append(f"{source.relative_to(ROOT)} imports {name}")
    return found


def test_imported_modules_sees_nested_and_from_imports(tmp_path: Path) -> None:
    # The checks below are only as good as this: a lazy import inside a function counts.
    source = tmp_path / "example.py"
    source.write_text("import os\n\ndef f():\n    from lensdff.planner.optimize import optimize\n")
    assert {"os", "lensdff.planner.optimize", "lensdff.planner.optimize.optimize"} <= (
        imported_modules(source)
    )
    assert offending_in(source, ("lensdff.planner",))


def offending_in(source: Path, forbidden: tuple[str, ...]) -> list[str]:
    return [
        name
        for name in imported_modules(source)
        if any(name == f or name.startswith(f"{f}.") for f in forbidden)
    ]


def test_shared_imports_no_service_and_not_the_application() -> None:
    forbidden = (*(f"lensdff.{name}" for name in SERVICES), "lensdff.app")
    assert offending("shared", forbidden) == []


def test_the_application_reaches_services_only_through_the_client() -> None:
    assert offending("app", tuple(f"lensdff.{name}" for name in SERVICES)) == []


@pytest.mark.parametrize("service", SERVICES)
def test_a_service_imports_no_other_service_and_not_the_application(service: str) -> None:
    others = tuple(f"lensdff.{name}" for name in SERVICES if name != service)
    assert offending(f"services/{service}", (*others, "lensdff.app")) == []


@pytest.mark.parametrize("service", SERVICES)
def test_every_service_has_the_same_shape(service: str) -> None:
    folder = ROOT / "services" / service
    assert (folder / "service.py").is_file() and (folder / "config.py").is_file()
    lines = len((folder / "service.py").read_text().splitlines())
    assert lines <= 250, f"services/{service}/service.py has {lines} lines (at most 250)"
