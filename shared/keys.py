"""The key-expression layout; nothing else builds Zenoh keys.

    <prefix>/<service>/<verb>                  queryable of one verb, e.g. lensdff/planner/grasp
    <prefix>/alive/<service>/<instance_id>     liveliness token of one running instance

`prefix` (default "lensdff", env LENSDFF_PREFIX) may have several chunks ("site1/robot2")
so several robots can share one router. Verbs may have chunks too ("demos/add").
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

DEFAULT_PREFIX = "lensdff"
SERVICES: tuple[str, ...] = ("perception", "distill", "planner", "evaluator")
LIVELINESS_CHUNK = "alive"

# Plain chunks only: no wildcards (*, **), no $ or ? or #, no empty chunks.
_CHUNKS = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


def _check(kind: str, value: str) -> str:
    if not _CHUNKS.match(value):
        raise ValueError(
            f"{kind} {value!r} is not a valid key part: use letters, digits, '_' or '-' "
            "in '/'-separated chunks, without wildcards"
        )
    return value


@lru_cache(maxsize=1024)  # every request builds its key; checked once per distinct key
def _verb_key(prefix: str, service: str, verb: str) -> str:
    return f"{prefix}/{_check('service', service)}/{_check('verb', verb)}"


@dataclass(frozen=True)
class KeySpace:
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        _check("prefix", self.prefix)

    def verb(self, service: str, verb: str) -> str:
        return _verb_key(self.prefix, service, verb)

    def liveliness(self, service: str, instance_id: str) -> str:
        return f"{self.prefix}/{LIVELINESS_CHUNK}/{_check('service', service)}/{instance_id}"

    def liveliness_all(self, service: str | None = None) -> str:
        return f"{self.prefix}/{LIVELINESS_CHUNK}/{service or '*'}/*"
