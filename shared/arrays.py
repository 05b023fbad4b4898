"""Typed NumPy array fields for pydantic messages.

An array field is written `Annotated[np.ndarray, ArraySpec("float32", ("N", 3))]`: the
dtype is checked exactly (no silent casts, so a float64 cloud sent where float32 is
expected is a clear error, not a quiet copy), the shape dimension by dimension (an int is
fixed, a name such as "N" is free, and the same name inside one array must agree), and
`finite=True` rejects NaN and inf. Arrays never travel as JSON lists: the wire codec
(`codec.py`) lifts them out of the message and ships their raw bytes.

The codec does that through pydantic's serialisation and validation context: under
`WIRE_ARRAYS` it holds a list; serialising an array field appends the array there and
writes `{"$array": i}` in its place, and validating `{"$array": i}` takes array i from it.
Without that context an array field serialises to the array itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import PydanticCustomError, core_schema

Dim = int | str

# Dtypes allowed on the wire, by NumPy name; each travels little-endian.
WIRE_DTYPES: dict[str, str] = {
    "bool": "|b1",
    "uint8": "|u1",
    "int8": "|i1",
    "uint16": "<u2",
    "int16": "<i2",
    "uint32": "<u4",
    "int32": "<i4",
    "int64": "<i8",
    "float16": "<f2",
    "float32": "<f4",
    "float64": "<f8",
}
MAX_NDIM = 8
# The context key under which the codec passes a frame's array table (see the docstring).
WIRE_ARRAYS = "lensdff_wire_arrays"


def format_shape(shape: tuple[Dim, ...]) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


@dataclass(frozen=True)
class ArraySpec:
    """What an array field must be: exact dtype, shape pattern, optionally all finite."""

    dtype: str
    shape: tuple[Dim, ...]
    finite: bool = False

    def describe(self) -> str:
        finite = ", finite" if self.finite else ""
        return f"{self.dtype} array of shape {format_shape(self.shape)}{finite}"

    def _validate(self, value: Any, info: core_schema.ValidationInfo) -> np.ndarray:
        if isinstance(value, dict) and info.context and WIRE_ARRAYS in info.context:
            value = _array_reference(value, info.context[WIRE_ARRAYS])
        return self.check(value)

    @staticmethod
    def _serialize(array: np.ndarray, info: core_schema.SerializationInfo) -> Any:
        arrays = info.context.get(WIRE_ARRAYS) if info.context else None
        if arrays is None:
            return array
        arrays.append(array)
        return {"$array": len(arrays) - 1}

    def check(self, value: Any) -> np.ndarray:
        if not isinstance(value, np.ndarray):
            raise PydanticCustomError(
                "array_type",
                "expected {expected}, got {got} (arrays travel as raw bytes in a binary "
                "frame, never as JSON lists; see docs/wire-format.md)",
                {"expected": self.describe(), "got": type(value).__name__},
            )
        if value.dtype != np.dtype(self.dtype):
            raise PydanticCustomError(
                "array_dtype",
                "expected {expected}, got dtype {got}",
                {"expected": self.describe(), "got": str(value.dtype)},
            )
        if value.ndim != len(self.shape) or not self._shape_matches(value.shape):
            raise PydanticCustomError(
                "array_shape",
                "expected {expected}, got shape {got}",
                {"expected": self.describe(), "got": str(tuple(value.shape))},
            )
        if self.finite and value.dtype.kind == "f" and not np.isfinite(value).all():
            raise PydanticCustomError(
                "array_finite",
                "expected {expected}, found NaN or inf",
                {"expected": self.describe()},
            )
        return value

    def _shape_matches(self, shape: tuple[int, ...]) -> bool:
        named: dict[str, int] = {}
        for want, got in zip(self.shape, shape, strict=True):
            if isinstance(want, int):
                if want != got:
                    return False
            elif named.setdefault(want, got) != got:
                return False
        return True

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.with_info_plain_validator_function(
            self._validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                self._serialize, info_arg=True, when_used="always"
            ),
        )

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        # In a frame's JSON header an array is a reference into the frame's array table.
        return {
            "type": "object",
            "description": f"{self.describe()}; carried out of band in the binary frame",
            "properties": {"$array": {"type": "integer", "minimum": 0}},
            "required": ["$array"],
            "additionalProperties": False,
            "x-lensdff-array": {
                "dtype": WIRE_DTYPES[self.dtype],
                "shape": list(self.shape),
                "finite": self.finite,
            },
        }


def _array_reference(value: dict[str, Any], arrays: list[np.ndarray]) -> Any:
    """Array i of a frame's table for `{"$array": i}`; anything else is returned as is."""
    if set(value) != {"$array"}:
        return value
    index = value["$array"]
    if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(arrays):
        raise PydanticCustomError(
            "array_reference",
            "refers to array {index}, the frame's table has {count}",
            {"index": repr(index), "count": len(arrays)},
        )
    return arrays[index]
