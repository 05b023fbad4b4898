"""Demo specs that found no holding grasp, remembered so that later runs skip them.

Recording a demo that never holds costs its full search (`RecordSettings.max_rounds` x
`grasps_per_round` trials, about half a minute each); `lensdff run --full`,
`lensdff benchmark --full` and `lensdff tune tau` would pay it again on every run. A
failure is stored in `$LENSDFF_HOME/demo-failures.json` under a key of everything the
search depends on that a run can see: the spec, its scene seed, the vision-language
backend, the record settings and the lensdff version. `--retry-demos` forgets them.

The file is a cache: a missing or unreadable one means "nothing failed yet"; it is
written whole to a temporary file and renamed, so a crash never leaves half of it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from dataclasses import asdict
from pathlib import Path

from lensdff.app.plan import DemoSpec
from lensdff.app.record import RecordSettings
from lensdff.shared import __version__
from lensdff.shared.config import lensdff_home

log = logging.getLogger(__name__)

FAILURES_FILE = "demo-failures.json"


def failures_path() -> Path:
    return lensdff_home() / FAILURES_FILE


def failure_key(spec: DemoSpec, scene_seed: int, backend: str, settings: RecordSettings) -> str:
    """One line naming the spec, readable, with a digest of what else decides the search."""
    digest = hashlib.sha1(
        json.dumps([__version__, backend, asdict(settings)], sort_keys=True).encode()
    ).hexdigest()[:12]
    return f"{spec.object_name}/{spec.primitive}/{spec.prompt}@{scene_seed}#{digest}"


class DemoFailures:
    """The remembered failures in one file (see the module docstring)."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or failures_path()
        self._failed: dict[str, str] = self._load()

    def _load(self) -> dict[str, str]:
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as error:
            log.warning(
                "ignoring unreadable %s (%s): every demo spec will be tried", self.path, error
            )
            return {}
        if not isinstance(data, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in data.items()
        ):
            log.warning("ignoring %s: not an object of strings", self.path)
            return {}
        return data

    def __contains__(self, key: str) -> bool:
        return key in self._failed

    def __len__(self) -> int:
        return len(self._failed)

    def why(self, key: str) -> str | None:
        return self._failed.get(key)

    def add(self, key: str, reason: str) -> None:
        self._failed[key] = reason
        self._write()

    def clear(self) -> None:
        self._failed.clear()
        if self.path.exists():
            self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=self.path.parent, prefix=".demo-failures-")
        try:
            with os.fdopen(handle, "w") as stream:
                json.dump(self._failed, stream, indent=1, sort_keys=True)
            os.replace(temporary, self.path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
