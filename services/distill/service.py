"""Distill service, Zenoh endpoints: the demo store and sparse-view feature distillation."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from lensdff.shared.runtime import Service, run_service


class DistillService(Service):
    name = "distill"


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(DistillService, argv)


if __name__ == "__main__":
    sys.exit(main())
