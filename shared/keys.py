"""The key-expression layout; nothing else builds Zenoh keys.

    <prefix>/<service>/<verb>                  queryable of one verb, e.g. lensdff/planner/grasp
    <prefix>/<service>/instance/<instance_id>/<verb>
                                               the same verb of one instance only
    <prefix>/alive/<service>/<instance_id>     liveliness token of one running instance

Every instance declares both queryables of each verb: the verb's key (any instance: what
HTTP and a bare Zenoh get reach, the router picking one) and its instance key, which the
client uses to spread requests over the instances it discovers through their liveliness
tokens (`lensdff.shared.client`). The instance chunk is a plain chunk, not a verbatim
`@` one, so the access-control rule `<prefix>/<service>/**` covers it; no verb may begin
with it.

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
INSTANCE_CHUNK = "instance"

# Plain chunks only: no wildcards (*, **), no $ or ? or #, no empty chunks.
_CHUNKS = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


def _check(kind: str, value: str) -> str:
    if not _CHUNKS.match(value):
        raise ValueError(
            f"{kind} {value!r} is not a valid key part: use letters, digits, '_' or '-' "
            "in '/'-separated chunks, without wildcards"
        )
    return value


def _check_verb(verb: str) -> str:
    if _check("verb", verb).split("/", 1)[0] == INSTANCE_CHUNK:
        raise ValueError(f"verb {verb!r} may not begin with {INSTANCE_CHUNK!r}: instance keys do")
    return verb


@lru_cache(maxsize=1024)  # every request builds its key; checked once per distinct key
def _verb_key(prefix: str, service: str, verb: str) -> str:
    return f"{prefix}/{_check('service', service)}/{_check_verb(verb)}"


@lru_cache(maxsize=4096)
def _instance_key(prefix: str, service: str, instance_id: str, verb: str) -> str:
    return (
        f"{prefix}/{_check('service', service)}/{INSTANCE_CHUNK}/"
        f"{_check('instance id', instance_id)}/{_check_verb(verb)}"
    )


@dataclass(frozen=True)
class KeySpace:
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        _check("prefix", self.prefix)

    def verb(self, service: str, verb: str) -> str:
        return _verb_key(self.prefix, service, verb)

    def instance_verb(self, service: str, instance_id: str, verb: str) -> str:
        """The key of `verb` on one instance of `service` (its queryable alone matches)."""
        return _instance_key(self.prefix, service, instance_id, verb)

    def liveliness(self, service: str, instance_id: str) -> str:
        return f"{self.prefix}/{LIVELINESS_CHUNK}/{_check('service', service)}/{instance_id}"

    def liveliness_all(self, service: str | None = None) -> str:
        return f"{self.prefix}/{LIVELINESS_CHUNK}/{service or '*'}/*"

    def parse_liveliness(self, key: str) -> tuple[str, str] | None:
        """(service, instance_id) of a liveliness token's key under this prefix, else None."""
        head = f"{self.prefix}/{LIVELINESS_CHUNK}/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) != 2 or not all(_CHUNKS.match(part) for part in parts):
            return None
        return parts[0], parts[1]
