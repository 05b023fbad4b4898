"""Perception service, Zenoh endpoints: RGB-D view + prompt -> the object's points, features."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from lensdff.shared.runtime import Service, run_service


class PerceptionService(Service):
    name = "perception"


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(PerceptionService, argv)


if __name__ == "__main__":
    sys.exit(main())
