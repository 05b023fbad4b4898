"""Offline tools that belong to a service: they work on its internals (its store folder,
its training data), not through its verbs, so the command line runs each as a process of
its own, `python -m <module>`, with the same flags as the `lensdff` subcommand."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Sequence

# `lensdff <subcommand>` -> the module that implements it.
OFFLINE_TOOLS = {
    "train-vision": "lensdff.perception.training",
    "render-grasp": "lensdff.evaluator.render",
}
DEMO_STORE_TOOL = "lensdff.distill.tools"  # `lensdff demo export|import`


def run_offline_tool(module: str, argv: Sequence[str], *, relay_output: bool = False) -> int:
    """Run a service's offline tool as a child process; its exit status is ours.

    relay_output: capture what it prints and print it again from this process (so that
    a caller who redirected sys.stdout and sys.stderr sees it)."""
    command = [sys.executable, "-m", module, *argv]
    if not relay_output:
        return subprocess.run(command, check=False).returncode
    done = subprocess.run(command, check=False, capture_output=True, text=True)
    print(done.stdout, end="")
    print(done.stderr, end="", file=sys.stderr)
    return done.returncode
