"""Every float of every message is finite, and physical quantities have ranges.

The float fields are found by walking the message classes' annotations (nested parts,
lists, tuples, maps, optionals: `strategies.float_paths`), so a float field added later
is covered without touching this file. NaN, +inf and -inf in each one must be a
`bad_request` whose message and details name the field, through the wire codec as a
service decodes it.
"""

from __future__ import annotations

import json
import typing
from collections.abc import Iterator
from typing import Annotated, Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lensdff.shared import codec
from lensdff.shared import messages as m
from lensdff.shared.arrays import ArraySpec
from lensdff.shared.errors import BadRequestError
from strategies import HUGE_FLOAT_MIN, MESSAGES, NON_FINITE, Path, float_paths


def nested(path: Path, value: Any) -> Any:
    """A JSON value holding `value` at `path` and nothing else."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    return [nested(rest, value)] if isinstance(head, int) else {head: nested(rest, value)}


def dotted(path: Path) -> str:
    return ".".join(str(p) for p in path)


CASES = [
    (message_type, path)
    for message_type in m.message_types().values()
    for path in float_paths(message_type)
]


def test_the_walk_finds_the_float_fields() -> None:
    """Guards the walker itself: known float fields of each kind are among those found."""
    found = {(t.__name__, dotted(p)) for t, p in CASES}
    for expected in [
        ("OptimizeRequest", "table_z_m"),  # optional, top level
        ("SampleRequest", "table_z_m"),
        ("GraspRequest", "table_z_m"),
        ("GraspRequest", "observations.0.stamp_s"),  # in a list of parts
        ("EvaluateRequest", "grasps.0.energy"),
        ("EvaluateRequest", "grasps.0.energy_terms.k"),  # a map's value
        ("EvaluateRequest", "scene.objects.0.mass_kg"),  # two levels of parts
        ("PerceiveReply", "candidate_scores.0"),  # a list of floats
        ("FieldReply", "retrieval_validated.k"),
        ("Health", "uptime_s"),
        ("PingRequest", "delay_s"),
        ("TauRequest", "tau"),
    ]:
        assert expected in found
    assert len(CASES) >= 50
    assert not any("bbox_xyxy" in dotted(p) for _, p in CASES)  # ints are not floats


@pytest.mark.parametrize(
    ("message_type", "path"), CASES, ids=[f"{t.__name__}.{dotted(p)}" for t, p in CASES]
)
@pytest.mark.parametrize("value", NON_FINITE, ids=["nan", "inf", "-inf"])
def test_non_finite_float_is_bad_request_naming_the_field(
    message_type: type[m.Message], path: Path, value: float
) -> None:
    # Python's json writes NaN / Infinity / -Infinity, which the codec's parser reads.
    payload = json.dumps(nested(path, value)).encode()
    with pytest.raises(BadRequestError) as raised:
        codec.decode(payload, message_type)
    errors = raised.value.details["errors"]
    assert {"field": dotted(path), "error": "Input should be a finite number"} in errors
    assert raised.value.code == "bad_request"
    # The field is named in the message itself unless the message lists 5 errors first.
    assert dotted(path) in raised.value.message or len(errors) > 5


@pytest.mark.parametrize(
    ("message_type", "path"), CASES, ids=[f"{t.__name__}.{dotted(p)}" for t, p in CASES]
)
def test_every_float_field_has_a_range_that_refuses_huge_values(
    message_type: type[m.Message], path: Path
) -> None:
    """No float field is unbounded: 1e13 and -1e308 are out of every range (the fuzz
    generators' `huge_floats` rely on it)."""
    assert HUGE_FLOAT_MIN <= 1e13
    for value in (1e13, -1e308):
        with pytest.raises(BadRequestError) as raised:
            codec.decode(json.dumps(nested(path, value)).encode(), message_type)
        assert any(e["field"] == dotted(path) for e in raised.value.details["errors"]), value


@pytest.mark.parametrize("message_type", list(MESSAGES), ids=lambda t: t.__name__)
@settings(
    max_examples=5,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
@given(data=st.data())
def test_valid_message_with_one_non_finite_leaf_is_refused_for_that_leaf_only(
    message_type: type[m.Message], data: Any
) -> None:
    """A valid frame with one float leaf of its body set to NaN/inf: that field, alone."""
    message = data.draw(MESSAGES[message_type])
    frame = codec.encode_frame(message)
    assert isinstance(codec.decode(frame, message_type), message_type)
    header, blob = _split(frame)
    leaves = list(_float_leaves(header["body"]))
    if not leaves:
        return
    path = data.draw(st.sampled_from(leaves))
    value = data.draw(st.sampled_from(NON_FINITE))
    header["body"] = _replaced(header["body"], path, value)
    with pytest.raises(BadRequestError) as raised:
        codec.decode(_join(header, blob), message_type)
    assert raised.value.details["errors"] == [
        {"field": dotted(path), "error": "Input should be a finite number"}
    ]


def test_every_float_array_type_refuses_non_finite() -> None:
    specs: list[tuple[str, ArraySpec]] = []
    for model in [*m.message_types().values(), *m.part_types().values()]:
        for name, info in model.model_fields.items():
            for spec in _array_specs(info.annotation, list(info.metadata)):
                specs.append((f"{model.__name__}.{name}", spec))
    floats = [(where, spec) for where, spec in specs if np.dtype(spec.dtype).kind == "f"]
    assert len(floats) >= 20  # points, normals, poses, joints, features, depth, K ...
    assert [where for where, spec in floats if not spec.finite] == []


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_array_values_are_bad_request(value: float) -> None:
    points = np.zeros((30, 3), np.float32)
    points[7, 1] = value
    message = m.SampleRequest.model_construct(
        primitive="pinch", points_world=points, num_grasps=1, seed=0, table_z_m=None
    )
    with pytest.raises(BadRequestError, match=r"points_world: expected float32 .* NaN or inf"):
        codec.decode(codec.encode_frame(message), m.SampleRequest)
    joints = np.zeros(m.NUM_HAND_JOINTS)
    joints[3] = value
    with pytest.raises(ValueError, match="joints_pre_rad"):
        m.Grasp(
            primitive="pinch",
            T_world_palm=np.eye(4),
            joints_pre_rad=joints,
            joints_target_rad=np.zeros(m.NUM_HAND_JOINTS),
        )


@pytest.mark.parametrize(
    ("message_type", "field", "inside", "outside"),
    [
        (m.OptimizeRequest, "table_z_m", [-10.0, 0.0, 0.7, 10.0], [-10.001, 10.5, 1e308]),
        (m.SampleRequest, "table_z_m", [-10.0, 10.0], [-11.0, 1e9]),
        (m.GraspRequest, "table_z_m", [0.0, -9.99], [10.01, -1e308]),
        (m.GraspRequest, "tau", [-1.0, 0.3, 1.0], [1.0001, -2.0]),
        (m.TauRequest, "tau", [-1.0, 1.0], [1.5, -1e308]),
        (m.PingRequest, "delay_s", [0.0, m.MAX_PING_DELAY_S], [-0.1, 1e308]),
    ],
)
def test_physical_quantities_have_ranges(
    message_type: type[m.Message], field: str, inside: list[float], outside: list[float]
) -> None:
    for value in outside:
        with pytest.raises(BadRequestError) as raised:
            codec.decode(json.dumps({field: value}).encode(), message_type)
        assert any(e["field"] == field for e in raised.value.details["errors"]), value
    for value in inside:  # other fields may be missing; this one is not what is wrong
        try:
            codec.decode(json.dumps({field: value}).encode(), message_type)
        except BadRequestError as error:
            assert all(e["field"] != field for e in error.details["errors"]), value


@pytest.mark.parametrize(
    ("part", "path", "inside", "outside"),
    [
        ("Grasp", ("grasps", 0, "energy"), [-1e12, 0.0, 3.5e3], [1.1e12, -1e308]),
        ("Grasp", ("grasps", 0, "energy_terms", "collision"), [0.0, 1e6], [2e12]),
        ("Observation", ("observations", 0, "stamp_s"), [0.0, 1.8e9], [-1.0, 1e11]),
    ],
)
def test_nested_quantities_have_ranges(
    part: str, path: Path, inside: list[float], outside: list[float]
) -> None:
    message_type = m.EvaluateRequest if path[0] == "grasps" else m.GraspRequest
    for value in outside:
        with pytest.raises(BadRequestError) as raised:
            codec.decode(json.dumps(nested(path, value)).encode(), message_type)
        assert any(e["field"] == dotted(path) for e in raised.value.details["errors"]), value
    for value in inside:
        with pytest.raises(BadRequestError) as raised:  # the rest of the message is missing
            codec.decode(json.dumps(nested(path, value)).encode(), message_type)
        assert all(e["field"] != dotted(path) for e in raised.value.details["errors"]), value


def test_ranges_are_in_the_schema_descriptions() -> None:
    schema = m.OptimizeRequest.model_json_schema()
    table = next(a for a in schema["properties"]["table_z_m"]["anyOf"] if a.get("type"))
    assert (table["minimum"], table["maximum"]) == (-10.0, 10.0)
    assert "10" in table["description"]


def _array_specs(tp: Any, metadata: list[Any]) -> Iterator[ArraySpec]:
    for meta in metadata:
        if isinstance(meta, ArraySpec):
            yield meta
    if typing.get_origin(tp) is Annotated:
        yield from _array_specs(typing.get_args(tp)[0], list(tp.__metadata__))
    elif typing.get_origin(tp) is not None:
        for arg in typing.get_args(tp):
            if arg is not Ellipsis:
                yield from _array_specs(arg, [])


def _float_leaves(value: Any, path: Path = ()) -> Iterator[Path]:
    if isinstance(value, float):
        yield path
    elif isinstance(value, dict) and set(value) != {"$array"}:
        for key, item in value.items():
            yield from _float_leaves(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from _float_leaves(item, (*path, index))


def _replaced(value: Any, path: Path, new: Any) -> Any:
    if not path:
        return new
    head, rest = path[0], path[1:]
    if isinstance(value, dict):
        return {k: (_replaced(v, rest, new) if k == head else v) for k, v in value.items()}
    return [_replaced(v, rest, new) if i == head else v for i, v in enumerate(value)]


_PREFIX_SIZE = 12


def _split(frame: bytes) -> tuple[dict[str, Any], bytes]:
    header_len = int.from_bytes(frame[8:12], "little")
    header = json.loads(frame[_PREFIX_SIZE : _PREFIX_SIZE + header_len])
    start = _PREFIX_SIZE + header_len
    return header, frame[start + (-start) % 8 :]


def _join(header: dict[str, Any], data: bytes) -> bytes:
    text = json.dumps(header, separators=(",", ":")).encode()
    prefix = codec.MAGIC + (1).to_bytes(2, "little") + bytes(2) + len(text).to_bytes(4, "little")
    return prefix + text + bytes((-(len(prefix) + len(text))) % 8) + data
