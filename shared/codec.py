"""The wire codec: the only place messages become bytes and bytes become messages.

Two payload forms (docs/wire-format.md is the normative description):

* **Frame** (any message; the only form that can carry arrays)::

      0   4 bytes  magic b"LDFF"
      4   uint16   frame format version (little-endian), currently 1
      6   uint16   flags, 0
      8   uint32   header length H in bytes
      12  H bytes  header, UTF-8 JSON: {"type", "body", "arrays"}
      ..  zero padding up to the next multiple of 8: the data section starts here
      ..  array bytes; each array at its own `offset` into the data section

  In `body` each array is replaced by `{"$array": i}`, an index into `arrays`, whose
  entries are `{"dtype": "<f4", "shape": [480, 640], "offset": 0, "nbytes": 1228800}`.
* **Plain JSON** (messages without arrays, so `curl` through the REST plugin works): the
  message's fields as one UTF-8 JSON object. An empty payload means `{}`.

Decoding never unpickles or evaluates anything; every length is checked against the
payload before it is used.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from typing import Any, TypeVar

import numpy as np
import pydantic_core
from lensdff.shared.arrays import MAX_NDIM, WIRE_ARRAYS, WIRE_DTYPES
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import Message
from pydantic import ValidationError

MAGIC = b"LDFF"
FRAME_VERSION = 1
_PREFIX = struct.Struct("<4sHHI")  # magic, version, flags, header length
ALIGNMENT = 8
MAX_HEADER_BYTES = 16 * 1024 * 1024
MAX_ARRAYS = 4096
ENCODING_FRAME = "application/octet-stream;lensdff-frame-v1"
ENCODING_JSON = "application/json"

# wire dtype string -> (its numpy dtype, the same in native byte order for the arrays we hand out)
_NUMPY_BY_WIRE = {
    wire: (np.dtype(wire), np.dtype(wire).newbyteorder("=")) for wire in WIRE_DTYPES.values()
}
# numpy dtype (any byte order) -> (wire dtype string, its little-endian numpy dtype)
_WIRE_BY_NUMPY = {
    dtype: (wire, np.dtype(wire))
    for name, wire in WIRE_DTYPES.items()
    for dtype in (np.dtype(name), np.dtype(name).newbyteorder(">"))
}

M = TypeVar("M", bound=Message)


class WireFormatError(BadRequestError):
    """The payload is not a well-formed frame or JSON message."""


def _pad(n: int) -> int:
    return (-n) % ALIGNMENT


def _dump(message: Message) -> tuple[bytes, list[np.ndarray]]:
    """The message's JSON body, with each array lifted out into the returned list."""
    arrays: list[np.ndarray] = []
    return message.model_dump_json(context={WIRE_ARRAYS: arrays}).encode(), arrays


def encode_frame(message: Message) -> bytes:
    """`message` as a frame, even when it has no arrays."""
    body, arrays = _dump(message)
    return _frame(type(message).__name__, body, arrays)


def encode(message: Message) -> tuple[bytes, str]:
    """The payload and its Zenoh encoding: plain JSON when the message has no arrays."""
    body, arrays = _dump(message)
    if arrays:
        return _frame(type(message).__name__, body, arrays), ENCODING_FRAME
    return body, ENCODING_JSON


def encode_for_send(message: Message) -> tuple[bytes | bytearray, str]:
    """As `encode`, but a frame is written into this thread's reused send buffer.

    For payloads handed straight to Zenoh, which copies them when the call is made: a
    large frame then lands in memory that is already mapped instead of a fresh
    allocation the kernel must fault in page by page (most of what a 1 MB frame costs).
    The buffer is overwritten by this thread's next `encode_for_send`.
    """
    body, arrays = _dump(message)
    if not arrays:
        return body, ENCODING_JSON
    prefix, header, chunks = _frame_parts(type(message).__name__, body, arrays)
    size = len(prefix) + len(header) + sum(len(chunk) for chunk in chunks)
    buffer = _send_buffer(size)
    with memoryview(buffer) as view:
        at = 0
        for part in (prefix, header, *chunks):
            view[at : at + len(part)] = part
            at += len(part)
    return buffer, ENCODING_FRAME


class _SendBuffer(threading.local):
    buffer: bytearray | None = None


_SEND = _SendBuffer()


def _send_buffer(size: int) -> bytearray:
    """This thread's send buffer resized to `size` bytes (its contents are stale)."""
    buffer = _SEND.buffer
    if buffer is None:
        buffer = _SEND.buffer = bytearray(size)
    elif len(buffer) > size:
        del buffer[size:]  # CPython keeps the allocation unless it shrinks below half
    elif len(buffer) < size:
        buffer.extend(bytes(size - len(buffer)))
    return buffer


def _frame(type_name: str, body: bytes, arrays: list[np.ndarray]) -> bytes:
    prefix, header, chunks = _frame_parts(type_name, body, arrays)
    return b"".join([prefix, header, *chunks])


def _frame_parts(
    type_name: str, body: bytes, arrays: list[np.ndarray]
) -> tuple[bytes, bytes, list[bytes | memoryview]]:
    """The frame's prefix, header (padded) and data chunks (arrays and padding)."""
    table = []
    chunks: list[bytes | memoryview] = []
    offset = 0
    for array in arrays:
        found = _WIRE_BY_NUMPY.get(array.dtype)
        if found is None:
            raise TypeError(f"dtype {array.dtype} cannot travel on the wire")
        wire, wire_dtype = found
        if array.dtype == wire_dtype and array.flags.c_contiguous:
            little = array  # already what travels: no copy until the payload is joined
        else:
            little = np.ascontiguousarray(array, dtype=wire_dtype)
        table.append(
            {"dtype": wire, "shape": list(little.shape), "offset": offset, "nbytes": little.nbytes}
        )
        if little.nbytes:
            chunks.append(memoryview(little).cast("B"))  # type: ignore[arg-type]
        pad = _pad(little.nbytes)
        if pad:
            chunks.append(bytes(pad))
        offset += little.nbytes + pad
    # The body is already JSON (pydantic wrote it); the type name is a Python identifier.
    table_json = json.dumps(table, separators=(",", ":")).encode()
    header = b'{"type":"%s","body":%s,"arrays":%s}' % (type_name.encode(), body, table_json)
    prefix = _PREFIX.pack(MAGIC, FRAME_VERSION, 0, len(header))
    return prefix, header + bytes(_pad(len(prefix) + len(header))), chunks


def decode(payload: bytes, expected: type[M]) -> M:
    """Parse a frame or plain JSON payload into `expected`, or raise a typed BadRequest."""
    try:
        if payload[:4] != MAGIC:  # plain JSON: no array table, so no array references
            return expected.model_validate(_decode_json_body(payload))
        body, arrays = _decode_frame_body(payload, expected)
        return expected.model_validate(body, context={WIRE_ARRAYS: arrays})
    except RecursionError:  # JSON nested thousands deep: no message is
        raise WireFormatError("payload JSON is nested too deeply to be a message") from None
    except ValidationError as error:
        raise BadRequestError(
            f"invalid {expected.__name__}: {describe_validation_error(error)}",
            details={"errors": _error_list(error)},
        ) from None


def _decode_json_body(payload: bytes) -> Any:
    if not payload.strip():
        return {}
    try:
        body = pydantic_core.from_json(payload)
    except ValueError as error:  # also invalid UTF-8, and nesting past the parser's limit
        raise WireFormatError(
            f"payload is neither a LensDFF frame (magic {MAGIC!r}) nor valid UTF-8 JSON: {error}"
        ) from None
    if not isinstance(body, dict):
        raise WireFormatError(f"a JSON message must be an object, got {type(body).__name__}")
    return body


def _decode_frame_body(payload: bytes, expected: type[Message]) -> tuple[Any, list[np.ndarray]]:
    if len(payload) < _PREFIX.size:
        raise WireFormatError(f"frame truncated: {len(payload)} bytes, the prefix alone is 12")
    _, version, _flags, header_len = _PREFIX.unpack_from(payload)
    if version != FRAME_VERSION:
        raise WireFormatError(
            f"frame format version {version} is not supported (this build reads {FRAME_VERSION})"
        )
    if header_len > MAX_HEADER_BYTES or _PREFIX.size + header_len > len(payload):
        raise WireFormatError(
            f"frame header length {header_len} runs past the payload of {len(payload)} bytes"
        )
    try:
        header = pydantic_core.from_json(payload[_PREFIX.size : _PREFIX.size + header_len])
    except ValueError as error:
        raise WireFormatError(f"frame header is not valid UTF-8 JSON: {error}") from None
    if not isinstance(header, dict) or set(header) != {"type", "body", "arrays"}:
        raise WireFormatError('frame header must be an object with "type", "body", "arrays"')
    if header["type"] != expected.__name__:
        raise WireFormatError(
            f"this verb takes a {expected.__name__}, the frame holds a {header['type']!r}"
        )
    data_start = _PREFIX.size + header_len + _pad(_PREFIX.size + header_len)
    data = memoryview(payload)[data_start:]
    return header["body"], _read_array_table(header["arrays"], data)


def _read_array_table(table: Any, data: memoryview) -> list[np.ndarray]:
    if not isinstance(table, list) or len(table) > MAX_ARRAYS:
        raise WireFormatError(f'"arrays" must be a list of at most {MAX_ARRAYS} entries')
    arrays = []
    for index, entry in enumerate(table):
        where = f"array {index}"
        if not isinstance(entry, dict) or set(entry) != {"dtype", "shape", "offset", "nbytes"}:
            raise WireFormatError(f'{where}: needs exactly "dtype", "shape", "offset", "nbytes"')
        found = _NUMPY_BY_WIRE.get(entry["dtype"]) if isinstance(entry["dtype"], str) else None
        if found is None:
            raise WireFormatError(
                f"{where}: dtype {entry['dtype']!r} is not one of {sorted(_NUMPY_BY_WIRE)} "
                "(arrays are little-endian)"
            )
        shape, offset, nbytes = entry["shape"], entry["offset"], entry["nbytes"]
        if (
            not isinstance(shape, list)
            or len(shape) > MAX_NDIM
            or not all(_is_count(d) for d in shape)
        ):
            raise WireFormatError(f"{where}: shape must be at most {MAX_NDIM} non-negative ints")
        if not _is_count(offset) or not _is_count(nbytes):
            raise WireFormatError(f"{where}: offset and nbytes must be non-negative ints")
        dtype, native = found
        count = math.prod(shape)  # exact: Python ints do not overflow
        if count * dtype.itemsize != nbytes:
            raise WireFormatError(
                f"{where}: shape {shape} of {entry['dtype']} needs {count * dtype.itemsize} "
                f"bytes, nbytes says {nbytes}"
            )
        if offset + nbytes > len(data):
            raise WireFormatError(
                f"{where}: bytes {offset}..{offset + nbytes} run past the data section "
                f"of {len(data)} bytes (truncated payload?)"
            )
        array = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        array = array.reshape(shape)
        arrays.append(array if native == dtype else array.astype(native))
    return arrays


def _is_count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _error_list(error: ValidationError) -> list[dict[str, str]]:
    return [
        {"field": ".".join(str(p) for p in item["loc"]) or "(message)", "error": item["msg"]}
        for item in error.errors(include_url=False, include_input=False)
    ]


def describe_validation_error(error: ValidationError, limit: int = 5) -> str:
    items = _error_list(error)
    text = "; ".join(f"{item['field']}: {item['error']}" for item in items[:limit])
    if len(items) > limit:
        text += f"; and {len(items) - limit} more"
    return text
