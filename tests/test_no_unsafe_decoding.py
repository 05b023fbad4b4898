"""Nothing from the wire (or a file) is unpickled or evaluated: a scan of the product code.

Walks the syntax tree of every module under services/ and shared/ and fails on calls
that can run code hidden in data: eval/exec/compile/__import__, pickle/marshal/shelve/
dill loading, yaml.load without a safe loader, `allow_pickle=True` anywhere, and
torch.load without `weights_only=True`. Mentioning a name (e.g. catching
`pickle.UnpicklingError`) is allowed; calling one of these is not.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT_DIRS = ("services", "shared")
BUILTIN_CALLS = {"eval", "exec", "compile", "__import__"}
MODULE_CALLS = {
    ("pickle", "load"),
    ("pickle", "loads"),
    ("pickle", "Unpickler"),
    ("cPickle", "loads"),
    ("marshal", "load"),
    ("marshal", "loads"),
    ("shelve", "open"),
    ("dill", "load"),
    ("dill", "loads"),
    ("joblib", "load"),
    ("jsonpickle", "decode"),
}


def product_files() -> list[Path]:
    files = [p for d in PRODUCT_DIRS for p in sorted((ROOT / d).rglob("*.py"))]
    return [p for p in files if "__pycache__" not in p.parts]


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


def unsafe_calls(source: str, filename: str = "<source>") -> list[str]:
    """'file:line: what' for every unsafe call in `source`."""
    tree = ast.parse(source, filename)
    aliases: dict[str, str] = {}  # local name -> module or module.attr it stands for
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                aliases[alias.asname or alias.name] = alias.name
        elif isinstance(node, ast.ImportFrom) and node.module:
            for alias in node.names:
                aliases[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        if name is None:
            continue
        head, _, rest = name.partition(".")
        resolved = aliases.get(head, head) + (f".{rest}" if rest else "")
        where = f"{filename}:{node.lineno}"
        if resolved.removeprefix("builtins.") in BUILTIN_CALLS:
            found.append(f"{where}: {resolved}() runs code")
        module, _, attr = resolved.rpartition(".")
        if (module.split(".")[-1], attr) in MODULE_CALLS:
            found.append(f"{where}: {resolved}() can unpickle")
        if attr == "load" and module.split(".")[-1] == "torch":
            weights_only = _keyword(node, "weights_only")
            if not (isinstance(weights_only, ast.Constant) and weights_only.value is True):
                found.append(f"{where}: torch.load without weights_only=True can unpickle")
        if attr == "load" and module.split(".")[-1] == "yaml":
            loader = _keyword(node, "Loader")
            if loader is None or "Safe" not in (_dotted(loader) or ""):
                found.append(f"{where}: yaml.load without a SafeLoader")
        allow_pickle = _keyword(node, "allow_pickle")
        if allow_pickle is not None and not (
            isinstance(allow_pickle, ast.Constant) and allow_pickle.value is False
        ):
            found.append(f"{where}: allow_pickle must be False")
    return found


def test_the_product_code_never_unpickles_or_evaluates() -> None:
    files = product_files()
    assert len(files) > 20, f"found only {len(files)} modules under {PRODUCT_DIRS}"
    found = [hit for path in files for hit in unsafe_calls(path.read_text(), str(path))]
    assert not found, "unsafe decoding:\n" + "\n".join(found)


@pytest.mark.parametrize(
    "source",
    [
        "eval(text)",
        "exec(code)",
        "import builtins\nbuiltins.eval(x)",
        "import pickle\npickle.loads(payload)",
        "import pickle as p\np.load(f)",
        "from pickle import loads\nloads(b)",
        "import marshal\nmarshal.loads(b)",
        "import torch\ntorch.load(path)",
        "import torch\ntorch.load(path, weights_only=False)",
        "import numpy as np\nnp.load(f, allow_pickle=True)",
        "import yaml\nyaml.load(text)",
        "import shelve\nshelve.open(path)",
    ],
)
def test_the_scan_catches_each_unsafe_call(source: str) -> None:
    assert unsafe_calls(source)


@pytest.mark.parametrize(
    "source",
    [
        "model.eval()",
        "import pickle\nerrors = (pickle.UnpicklingError,)",
        "import torch\ntorch.load(path, map_location='cpu', weights_only=True)",
        "import numpy as np\nnp.load(f, allow_pickle=False)\nnp.load(f)",
        "import yaml\nyaml.load(text, Loader=yaml.SafeLoader)",
        "import json\njson.loads(text)",
    ],
)
def test_the_scan_passes_safe_code(source: str) -> None:
    assert unsafe_calls(source) == []
