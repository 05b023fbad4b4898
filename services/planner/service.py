"""Planner service, Zenoh endpoints: grasp initialisation, optimisation, the grasp endpoint."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from lensdff.shared.runtime import Service, run_service


class PlannerService(Service):
    name = "planner"


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(PlannerService, argv)


if __name__ == "__main__":
    sys.exit(main())
