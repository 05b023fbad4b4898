"""Property-based fuzzing of every verb of every service over the live stack.

Each case is a payload built with the wire codec from a generated message (tests/
strategies.py) and then, most of the time, damaged: truncated, bytes flipped, a wrong
type tag, a valid frame of another message, a header leaf replaced by an adversarial
value (wrong type, huge or negative numbers, NaN/inf, unicode, empty lists, deep nesting),
an array table entry broken (dtype, shape, offset, length), NaN/inf array data, or an
oversize payload. Every answer must be a valid reply or a typed `bad_request`/`not_found`,
within the timeout; afterwards every service still runs (same pid) and answers health.

LENSDFF_FUZZ_CASES sets the total number of cases (default 210, ~10 per verb); the full
run uses >= 2000. LENSDFF_FUZZ_REPORT names a JSON file for the outcome counts.
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
from collections import Counter, defaultdict
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import make_stack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from lensdff.shared import codec
from lensdff.shared import messages as m
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError
from lensdff.shared.keys import SERVICES
from lensdff.shared.stack import LocalStack
from lensdff.shared.verbs import VerbContract, contracts
from strategies import MESSAGES, grasps, observations, sample_requests

pytestmark = pytest.mark.slow


@dataclass(frozen=True)
class FuzzConfig:
    total_cases: int = int(os.environ.get("LENSDFF_FUZZ_CASES", "210"))
    timeout_s: float = 30.0  # an answer later than this is a hang
    small_limit_bytes: int = 16 * 1024  # the payload limit given to one verb per service
    accepted_errors: tuple[str, ...] = ("bad_request", "not_found")


CONFIG = FuzzConfig()
# One verb per service runs with a small configured limit (LENSDFF_MAX_PAYLOAD).
SMALL_LIMIT_VERBS = {
    "perception": "embed_text",
    "distill": "demos/list",
    "planner": "sample",
    "evaluator": "scene",
}
VERBS: list[tuple[str, VerbContract]] = [
    (service, verb) for service in SERVICES for verb in contracts(service).values()
]
CASES_PER_VERB = max(1, math.ceil(CONFIG.total_cases / len(VERBS)))

# Valid requests must stay cheap enough to answer within the timeout: small renders,
# few grasps, short ping delays. Damaged ones come from the same messages.
REQUESTS: dict[type[m.Message], st.SearchStrategy[Any]] = {
    **MESSAGES,
    m.PingRequest: st.builds(
        m.PingRequest,
        payload=hnp.arrays(np.uint8, st.integers(0, 4096)),
        delay_s=st.floats(0, 0.05),
    ),
    m.ObserveRequest: st.builds(
        m.ObserveRequest,
        scene=MESSAGES[m.SceneReply].map(lambda reply: reply.scene),
        view_set=st.sampled_from(["demo", "test"]),
        target=st.none() | st.sampled_from(["soup can", "mug", "plum", "nothing"]),
        width=st.integers(16, 64),
        height=st.integers(16, 64),
    ),
    m.EvaluateRequest: st.builds(
        m.EvaluateRequest,
        scene=MESSAGES[m.SceneReply].map(lambda reply: reply.scene),
        target=st.sampled_from(["soup can", "mug", "x"]),
        grasps=st.lists(grasps(), min_size=1, max_size=2),
    ),
    m.SampleRequest: sample_requests().map(
        lambda r: r.model_copy(update={"num_grasps": min(r.num_grasps, 16)})
    ),
    m.OptimizeRequest: MESSAGES[m.OptimizeRequest].map(
        lambda r: r.model_copy(update={"num_grasps": min(r.num_grasps, 4)})
    ),
    m.GraspRequest: st.builds(
        m.GraspRequest,
        prompt=st.text(min_size=1, max_size=60),
        primitive=st.sampled_from(m.PRIMITIVES),
        observations=st.lists(observations(max_side=4), min_size=1, max_size=2),
        num_grasps=st.integers(1, 4),
    ),
}
OTHER_MESSAGES = [m.PingRequest, m.TextRequest, m.DemoGetRequest, m.SceneRequest, m.Health]

ADVERSARIAL_VALUES: list[Any] = [
    None,
    True,
    -1,
    0,
    2**63,
    10**40,
    -(10**40),
    1e308,
    -1e308,
    float("nan"),
    float("inf"),
    float("-inf"),
    "",
    "x" * 20_000,
    "\u202e\u200b\u0000 💥 ﷽",
    "\ud800",  # a lone surrogate: valid JSON escape, not encodable as UTF-8
    [],
    {},
    [[]] * 200,
    {"$array": 999},
    {"$array": -1},
    {"$array": "0"},
    json.loads("[" * 500 + "]" * 500),
]
_PREFIX = struct.Struct("<4sHHI")


def split_frame(frame: bytes) -> tuple[dict[str, Any], bytes]:
    """A frame -> (header dict, data section); the layout of docs/wire-format.md."""
    _, _, _, header_len = _PREFIX.unpack_from(frame)
    header = json.loads(frame[_PREFIX.size : _PREFIX.size + header_len])
    start = _PREFIX.size + header_len
    return header, frame[start + (-start) % 8 :]


def join_frame(header: dict[str, Any], data: bytes) -> bytes:
    text = json.dumps(header, separators=(",", ":")).encode()  # NaN/inf allowed: hostile
    prefix = _PREFIX.pack(codec.MAGIC, codec.FRAME_VERSION, 0, len(text))
    return prefix + text + bytes((-(len(prefix) + len(text))) % 8) + data


def leaves(value: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Paths to every node under a JSON value (containers included, the root excluded)."""
    if path:
        yield path
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaves(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from leaves(item, (*path, index))


def replaced(value: Any, path: tuple[Any, ...], new: Any) -> Any:
    if not path:
        return new
    head, *rest = path
    if isinstance(value, dict):
        return {k: (replaced(v, tuple(rest), new) if k == head else v) for k, v in value.items()}
    return [replaced(v, tuple(rest), new) if i == head else v for i, v in enumerate(value)]


MUTATIONS = (
    "valid",
    "truncate",
    "flip_bytes",
    "wrong_type_tag",
    "other_message",
    "body_leaf",
    "array_entry",
    "nan_data",
    "plain_json_leaf",
    "random_bytes",
    "oversize",
)


@st.composite
def payloads(draw: st.DrawFn, service: str, verb: VerbContract) -> tuple[str, bytes]:
    """(mutation name, payload) for one case of `service/verb`."""
    mutation = draw(st.sampled_from(MUTATIONS))
    message = draw(REQUESTS[verb.request])
    frame = codec.encode_frame(message)
    header, data = split_frame(frame)
    if mutation == "valid":
        return mutation, codec.encode(message)[0]
    if mutation == "truncate":
        return mutation, frame[: draw(st.integers(0, max(0, len(frame) - 1)))]
    if mutation == "flip_bytes":
        damaged = bytearray(frame)
        for _ in range(draw(st.integers(1, 8))):
            damaged[draw(st.integers(0, len(damaged) - 1))] ^= draw(st.integers(1, 255))
        return mutation, bytes(damaged)
    if mutation == "wrong_type_tag":
        tag = draw(st.sampled_from(["", "Message", "ErrorReply", verb.request.__name__ + "X", 7]))
        return mutation, join_frame({**header, "type": tag}, data)
    if mutation == "other_message":
        other = draw(st.sampled_from([t for t in OTHER_MESSAGES if t is not verb.request]))
        return mutation, codec.encode_frame(draw(MESSAGES[other]))
    if mutation == "body_leaf":
        paths = list(leaves(header["body"]))
        if not paths:
            return mutation, join_frame(
                {**header, "body": draw(st.sampled_from([[], 1, "x"]))}, data
            )
        path = draw(st.sampled_from(paths))
        value = draw(st.sampled_from(ADVERSARIAL_VALUES))
        return mutation, join_frame({**header, "body": replaced(header["body"], path, value)}, data)
    if mutation == "array_entry" and header["arrays"]:
        index = draw(st.integers(0, len(header["arrays"]) - 1))
        entry = dict(header["arrays"][index])
        field = draw(st.sampled_from(["dtype", "shape", "shape_consistent", "offset", "nbytes"]))
        if field == "dtype":
            entry["dtype"] = draw(st.sampled_from(["<f8", "<f2", "|u1", "|b1", ">f4", "O", "V8"]))
        elif field == "shape":
            entry["shape"] = draw(
                st.sampled_from([[], [0], [-1, 3], [2**40, 3], [1] * 40, ["3"], [1.5]])
            )
        elif field == "shape_consistent":  # a different length, bytes to match: lengths differ
            itemsize = np.dtype(entry["dtype"]).itemsize
            rows = draw(st.integers(0, 5))
            tail = entry["shape"][1:]
            entry["shape"] = [rows, *tail]
            entry["nbytes"] = rows * int(np.prod(tail, dtype=np.int64)) * itemsize
        else:
            entry[field] = draw(st.sampled_from([-1, 2**62, len(data) + 8, None, "0"]))
        arrays = [*header["arrays"][:index], entry, *header["arrays"][index + 1 :]]
        return f"{mutation}:{field}", join_frame({**header, "arrays": arrays}, data)
    if mutation == "nan_data" and header["arrays"]:
        floats = [a for a in header["arrays"] if a["dtype"] in ("<f2", "<f4", "<f8")]
        if floats:
            entry = draw(st.sampled_from(floats))
            dtype = np.dtype(entry["dtype"])
            poison = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
            count = entry["nbytes"] // dtype.itemsize
            if count:
                damaged = bytearray(data)
                at = entry["offset"] + draw(st.integers(0, count - 1)) * dtype.itemsize
                damaged[at : at + dtype.itemsize] = np.array(poison, dtype).tobytes()
                return mutation, join_frame(header, bytes(damaged))
    if mutation == "plain_json_leaf":
        body = header["body"]  # arrays, if any, stay {"$array": i}: invalid as plain JSON
        paths = list(leaves(body))
        if paths:
            body = replaced(
                body, draw(st.sampled_from(paths)), draw(st.sampled_from(ADVERSARIAL_VALUES))
            )
        return mutation, json.dumps(body).encode()
    if mutation == "oversize" and verb.max_payload_bytes <= 1024 * 1024:
        limit = CONFIG.small_limit_bytes if SMALL_LIMIT_VERBS.get(service) == verb.name else None
        size = (limit or verb.max_payload_bytes) + draw(st.integers(1, 4096))
        return mutation, frame + bytes(max(0, size - len(frame)))
    return "random_bytes", draw(st.binary(min_size=0, max_size=512))


OUTCOMES: dict[str, Counter[str]] = defaultdict(Counter)
FAILURES: list[str] = []


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LocalStack]:
    limits = ",".join(f"{verb}={CONFIG.small_limit_bytes}" for verb in SMALL_LIMIT_VERBS.values())
    local = make_stack(tmp_path_factory.mktemp("fuzz"), env={"LENSDFF_MAX_PAYLOAD": limits})
    local.up(timeout_s=180)
    try:
        yield local
    finally:
        local.down()
        report = os.environ.get("LENSDFF_FUZZ_REPORT")
        if report:
            Path(report).write_text(
                json.dumps(
                    {
                        "cases": sum(sum(c.values()) for c in OUTCOMES.values()),
                        "verbs": len(OUTCOMES),
                        "outcomes": {k: dict(v) for k, v in sorted(OUTCOMES.items())},
                        "failures": FAILURES,
                    },
                    indent=1,
                )
            )


@pytest.fixture(scope="module")
def fuzz_client(fuzz_stack: LocalStack) -> Iterator[Client]:
    with fuzz_stack.connect() as connected:
        yield connected


def send(client: Client, service: str, verb: str, payload: bytes) -> tuple[str, float]:
    """('ok' or the error code, seconds); a reply that fails to decode is 'internal'."""
    started = time.monotonic()
    try:
        client.request_bytes(service, verb, payload, timeout_s=CONFIG.timeout_s)
        outcome = "ok"
    except LensdffError as error:
        outcome = error.code
        if outcome not in CONFIG.accepted_errors:
            FAILURES.append(f"{service}/{verb}: {error}"[:300])
    return outcome, time.monotonic() - started


@pytest.mark.parametrize(("service", "verb"), VERBS, ids=[f"{s}/{v.name}" for s, v in VERBS])
def test_every_verb_answers_hostile_payloads_typed(
    fuzz_stack: LocalStack, fuzz_client: Client, service: str, verb: VerbContract
) -> None:
    pid = fuzz_stack.processes[service].pid

    @settings(
        max_examples=CASES_PER_VERB,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=payloads(service, verb))
    def fuzz(case: tuple[str, bytes]) -> None:
        mutation, payload = case
        outcome, elapsed = send(fuzz_client, service, verb.name, payload)
        OUTCOMES[f"{service}/{verb.name}"][f"{mutation}->{outcome}"] += 1
        assert outcome == "ok" or outcome in CONFIG.accepted_errors, (mutation, outcome)
        assert elapsed < CONFIG.timeout_s
        if mutation == "oversize":
            assert outcome == "bad_request"

    fuzz()
    assert fuzz_stack.processes[service].alive() and fuzz_stack.processes[service].pid == pid
    health = fuzz_client.request(service, "health", timeout_s=5)
    assert isinstance(health, m.Health) and health.pid == pid


@pytest.mark.parametrize(("service", "verb"), sorted(SMALL_LIMIT_VERBS.items()))
def test_oversize_is_refused_before_decoding(fuzz_client: Client, service: str, verb: str) -> None:
    """Garbage past the limit is refused for its size: it is never decoded."""
    for size in (CONFIG.small_limit_bytes + 1, 4 * CONFIG.small_limit_bytes):
        started = time.monotonic()
        with pytest.raises(LensdffError) as raised:
            fuzz_client.request_bytes(service, verb, b"\xff" * size, timeout_s=5)
        assert raised.value.code == "bad_request" and raised.value.service == service
        assert f"exceeds the {CONFIG.small_limit_bytes}-byte limit of {service}/{verb}" in (
            raised.value.message
        )
        assert time.monotonic() - started < 2
    # Just under the limit, the same garbage is decoded (and refused as not a message).
    with pytest.raises(LensdffError, match="neither a LensDFF frame") as raised:
        fuzz_client.request_bytes(service, verb, b"\xff" * CONFIG.small_limit_bytes, timeout_s=5)
    assert raised.value.code == "bad_request"
