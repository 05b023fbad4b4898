"""Evaluator service, Zenoh endpoints: PyBullet scenes, rendered views and grasp trials."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from lensdff.shared.runtime import Service, run_service


class EvaluatorService(Service):
    name = "evaluator"


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(EvaluatorService, argv)


if __name__ == "__main__":
    sys.exit(main())
