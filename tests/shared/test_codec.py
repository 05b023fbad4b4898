"""The wire codec: round trips of every message, and typed errors for malformed payloads."""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lensdff.shared import codec
from lensdff.shared import messages as m
from lensdff.shared.errors import BadRequestError
from strategies import MESSAGES


def assert_same(a: Any, b: Any, where: str = "message") -> None:
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_every_message_type_has_a_strategy() -> None:
    assert set(MESSAGES) == set(m.message_types().values())


@pytest.mark.parametrize("message_type", list(MESSAGES), ids=lambda t: t.__name__)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_round_trip(message_type: type[m.Message], data: st.DataObject) -> None:
    message = data.draw(MESSAGES[message_type])
    payload, encoding = codec.encode(message)
    decoded = codec.decode(payload, message_type)
    assert type(decoded) is message_type
    assert_same(message.model_dump(), decoded.model_dump())
    # Both forms decode: a frame always, plain JSON exactly when there are no arrays.
    assert_same(
        message.model_dump(), codec.decode(codec.encode_frame(message), message_type).model_dump()
    )
    if encoding == codec.ENCODING_JSON:
        assert json.loads(payload)["schema_version"] == m.SCHEMA_VERSION


def test_large_arrays_round_trip() -> None:
    rng = np.random.default_rng(1)
    observation = m.Observation(
        rgb=rng.integers(0, 256, (480, 640, 3), np.uint8),
        depth_m=rng.uniform(0.1, 3, (480, 640)).astype(np.float32),
        K=np.array([[615.0, 0, 320], [0, 615, 240], [0, 0, 1]]),
        T_world_camera=np.eye(4),
    )
    request = m.GraspRequest(
        prompt="a red mug", primitive="cylindrical", observations=[observation] * 4
    )
    ping = m.PingRequest(payload=rng.integers(0, 256, 12_000_000, np.uint8))
    for message in (request, ping):
        payload, encoding = codec.encode(message)
        assert encoding == codec.ENCODING_FRAME
        assert_same(message.model_dump(), codec.decode(payload, type(message)).model_dump())
    assert len(codec.encode(ping)[0]) < 12_000_000 + 1024  # raw bytes, no JSON numbers


def test_send_buffer_frames_equal_fresh_ones_whatever_came_before() -> None:
    """The reused send buffer shrinks and grows; stale bytes must never reach the wire."""
    rng = np.random.default_rng(2)
    # Sizes chosen to shrink a little (allocation kept), a lot (reallocated) and grow;
    # odd lengths make the padding after each array and after the header matter.
    for size in (1_000_003, 999_997, 13, 2_000_001, 5, 0, 700_001):
        message = m.PingReply(service="planner", payload=rng.integers(1, 256, size, np.uint8))
        sent, encoding = codec.encode_for_send(message)
        assert (bytes(sent), encoding) == codec.encode(message)
    small = m.HealthRequest()
    assert codec.encode_for_send(small) == codec.encode(small)  # plain JSON: no buffer


def test_frame_layout_is_as_documented() -> None:
    message = m.PingReply(service="planner", payload=np.arange(5, dtype=np.uint8))
    frame = codec.encode_frame(message)
    magic, version, flags, header_len = struct.unpack_from("<4sHHI", frame)
    assert (magic, version, flags) == (b"LDFF", 1, 0)
    header = json.loads(frame[12 : 12 + header_len])
    assert header["type"] == "PingReply"
    assert header["body"]["payload"] == {"$array": 0}
    assert header["arrays"] == [{"dtype": "|u1", "shape": [5], "offset": 0, "nbytes": 5}]
    data_start = 12 + header_len + (-(12 + header_len)) % 8
    assert frame[data_start : data_start + 5] == bytes(range(5))


def test_empty_payload_and_plain_json_requests() -> None:
    assert isinstance(codec.decode(b"", m.HealthRequest), m.HealthRequest)
    assert codec.decode(b'{"prompts": ["a mug"]}', m.TextRequest).prompts == ["a mug"]


def _frame(header: Any, data: bytes = b"") -> bytes:
    raw = json.dumps(header).encode()
    prefix = struct.pack("<4sHHI", b"LDFF", 1, 0, len(raw))
    return prefix + raw + bytes((-(len(prefix) + len(raw))) % 8) + data


PING_HEADER = {"type": "PingRequest", "body": {"payload": {"$array": 0}}}


@pytest.mark.parametrize(
    ("payload", "fragment"),
    [
        (b"\x00\xff\x13garbage", "neither a LensDFF frame"),
        (b"[1, 2, 3]", "must be an object"),
        (b'{"schema_version": 99}', "schema_version 99 is not supported"),
        (b'{"bogus": 1}', "bogus"),
        (b"LDFF\x01", "truncated"),
        (struct.pack("<4sHHI", b"LDFF", 7, 0, 0), "version 7"),
        (struct.pack("<4sHHI", b"LDFF", 1, 0, 10_000), "runs past the payload"),
        (_frame({"type": "Health", "body": {}, "arrays": []}), "holds a 'Health'"),
        (
            _frame(
                {
                    **PING_HEADER,
                    "arrays": [{"dtype": "<f4", "shape": [2], "offset": 0, "nbytes": 8}],
                },
                bytes(8),
            ),
            "uint8 array",
        ),
        (
            _frame(
                {
                    **PING_HEADER,
                    "arrays": [{"dtype": ">u2", "shape": [2], "offset": 0, "nbytes": 4}],
                },
                bytes(8),
            ),
            "little-endian",
        ),
        (
            _frame(
                {
                    **PING_HEADER,
                    "arrays": [{"dtype": "|O", "shape": [2], "offset": 0, "nbytes": 16}],
                },
                bytes(16),
            ),
            "not one of",
        ),
        (
            _frame(
                {
                    **PING_HEADER,
                    "arrays": [{"dtype": "|u1", "shape": [4], "offset": 0, "nbytes": 3}],
                },
                bytes(8),
            ),
            "needs 4 bytes",
        ),
        (
            _frame(
                {
                    **PING_HEADER,
                    "arrays": [{"dtype": "|u1", "shape": [-4], "offset": 0, "nbytes": 4}],
                },
                bytes(8),
            ),
            "non-negative",
        ),
        (
            _frame(
                {
                    **PING_HEADER,
                    "arrays": [{"dtype": "|u1", "shape": [10**12], "offset": 0, "nbytes": 10**12}],
                },
                bytes(8),
            ),
            "run past",
        ),
        (_frame({**PING_HEADER, "arrays": []}), "refers to array 0"),
        (
            _frame({"type": "PingRequest", "body": {"payload": [1, 2, 3]}, "arrays": []}),
            "never as JSON lists",
        ),
    ],
)
def test_malformed_payloads_are_typed_bad_requests(payload: bytes, fragment: str) -> None:
    with pytest.raises(BadRequestError) as raised:
        codec.decode(payload, m.PingRequest)
    assert fragment in str(raised.value)


def test_nan_is_refused_where_finite_is_required() -> None:
    cloud = m.ObjectCloud(
        points_world=np.zeros((2, 3), np.float32),
        normals_world=np.zeros((2, 3), np.float32),
        colors_rgb=np.zeros((2, 3), np.uint8),
        features=np.zeros((2, 4), np.float16),
    )
    frame = bytearray(
        codec.encode_frame(
            m.PerceiveReply(
                backend="b",
                cloud=cloud,
                mask=np.zeros((2, 2), bool),
                language_feature=np.zeros(4, np.float32),
                score=1.0,
                candidate_scores=[1.0],
                bbox_xyxy=(0, 0, 1, 1),
            )
        )
    )
    # The first array is points_world; poison its first float with NaN.
    header_len = struct.unpack_from("<I", frame, 8)[0]
    data_start = 12 + header_len + (-(12 + header_len)) % 8
    frame[data_start : data_start + 4] = np.array([np.nan], np.float32).tobytes()
    with pytest.raises(BadRequestError, match="NaN or inf"):
        codec.decode(bytes(frame), m.PerceiveReply)


def test_inconsistent_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="depth_m has shape"):
        m.Observation(
            rgb=np.zeros((4, 4, 3), np.uint8),
            depth_m=np.zeros((4, 5), np.float32),
            K=np.eye(3),
            T_world_camera=np.eye(4),
        )
    T = np.eye(4)
    T[0, 0] = 2
    with pytest.raises(ValueError, match="not orthonormal"):
        m.Observation(
            rgb=np.zeros((4, 4, 3), np.uint8),
            depth_m=np.zeros((4, 4), np.float32),
            K=np.eye(3),
            T_world_camera=T,
        )
