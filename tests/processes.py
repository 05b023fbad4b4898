"""Start a service as its own process, the way a container or the local stack does."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Mapping

# A router endpoint nothing listens on: a service that got as far as its Zenoh session
# would retry there forever, so a test's timeout fails it.
NOWHERE = "tcp/127.0.0.1:9"


def run_service(
    service: str, settings: Mapping[str, str], timeout_s: float = 120.0
) -> subprocess.CompletedProcess[str]:
    """Run `python -m lensdff.<service>.service` with `settings` over an environment
    without any other LENSDFF_* variable, aimed at NOWHERE; return once it exits."""
    env = {name: value for name, value in os.environ.items() if not name.startswith("LENSDFF_")}
    env.update({"LENSDFF_ZENOH_CONNECT": NOWHERE, **settings})
    return subprocess.run(
        [sys.executable, "-m", f"lensdff.{service}.service"],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
