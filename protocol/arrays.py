"""Arrays on the wire: ``{"dtype": "<f4", "shape": [T, D], "data": <raw little-endian bytes>}``.

No pickle, no object dtypes: only the numeric dtypes below travel, always little-endian.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from protocol.errors import DecodeError, ValidationError
from protocol.limits import MAX_ARRAY_DIMS, MAX_ARRAY_ELEMENTS

WIRE_DTYPES: dict[str, np.dtype[Any]] = {
    "<f4": np.dtype("<f4"),
    "<f8": np.dtype("<f8"),
    "<i4": np.dtype("<i4"),
    "<i8": np.dtype("<i8"),
}
"""The dtype strings allowed on the wire."""
_TRAVELLING = frozenset(WIRE_DTYPES.values())
"""Those dtypes as objects (a set lookup is the fast check; other byte orders are checked apart)."""
_LITTLE_ENDIAN_HOST = sys.byteorder == "little"


def check_array(name: str, value: Any, *, ndim: int | None = None, kind: str = "fi") -> np.ndarray:
    """Validate an array field of a message and return it as a read-only numpy array.

    Args:
        name: field name, used in error messages.
        value: the array.
        ndim: required number of dimensions, or None for any (up to ``MAX_ARRAY_DIMS``).
        kind: allowed numpy dtype kinds ("f" float, "i" signed integer).

    Raises:
        ValidationError: wrong type, dtype, dimensions, size, or a NaN / infinite value.
    """
    # Every decoded message passes here once per array, so the common case (a wire dtype in native
    # order, read-only, as ``decode_array`` makes them) takes the fewest steps.
    if not isinstance(value, np.ndarray):
        raise ValidationError(f"{name}: expected a numpy array, got {type(value).__name__}")
    dtype = value.dtype
    if dtype.kind not in kind:
        raise ValidationError(f"{name}: dtype {dtype} not allowed (kinds {kind!r})")
    if dtype not in _TRAVELLING and dtype.newbyteorder("<").str not in WIRE_DTYPES:
        raise ValidationError(f"{name}: dtype {dtype} cannot travel; use one of {sorted(WIRE_DTYPES)}")
    if ndim is not None and value.ndim != ndim:
        raise ValidationError(f"{name}: expected {ndim} dimensions, got shape {value.shape}")
    if value.ndim > MAX_ARRAY_DIMS:
        raise ValidationError(f"{name}: {value.ndim} dimensions exceed the limit of {MAX_ARRAY_DIMS}")
    if value.size > MAX_ARRAY_ELEMENTS:
        raise ValidationError(f"{name}: {value.size} elements exceed the limit of {MAX_ARRAY_ELEMENTS}")
    if dtype.kind == "f" and not np.isfinite(value).all():
        raise ValidationError(f"{name}: contains NaN or infinite values")
    if value.flags.writeable:
        value = value.copy()
        value.flags.writeable = False
    return value


def encode_array(array: np.ndarray) -> dict[str, Any]:
    """Turn an array into its wire map (little-endian, C order)."""
    wire_dtype = array.dtype.newbyteorder("<")
    if wire_dtype.str not in WIRE_DTYPES:
        raise ValidationError(f"dtype {array.dtype} cannot travel; use one of {sorted(WIRE_DTYPES)}")
    data = np.ascontiguousarray(array, dtype=wire_dtype)
    return {"dtype": wire_dtype.str, "shape": list(array.shape), "data": data.tobytes()}


def decode_array(name: str, wire: Any) -> np.ndarray:
    """Turn a wire map back into a read-only array, checking dtype, shape and byte count.

    Raises:
        DecodeError: the map is malformed, the dtype is not allowed, or the byte count does not
            match the shape.
    """
    if type(wire) is not dict or len(wire) != 3 or "dtype" not in wire or "shape" not in wire or "data" not in wire:
        raise DecodeError(f"{name}: an array must be a map with exactly dtype, shape and data")
    dtype_str, shape, data = wire["dtype"], wire["shape"], wire["data"]
    dtype = WIRE_DTYPES.get(dtype_str) if type(dtype_str) is str else None
    if dtype is None:
        raise DecodeError(f"{name}: dtype {dtype_str!r} not allowed; use one of {sorted(WIRE_DTYPES)}")
    if type(shape) is not list or len(shape) > MAX_ARRAY_DIMS:
        raise DecodeError(f"{name}: shape must be a list of at most {MAX_ARRAY_DIMS} non-negative ints")
    n_elements = 1  # Python ints: no overflow on absurd shapes
    for n in shape:
        if type(n) is not int or n < 0:  # bool is not int here
            raise DecodeError(f"{name}: shape must be a list of at most {MAX_ARRAY_DIMS} non-negative ints")
        n_elements *= n
    if type(data) is not bytes:
        raise DecodeError(f"{name}: data must be raw bytes (msgpack bin)")
    if n_elements > MAX_ARRAY_ELEMENTS:
        raise DecodeError(f"{name}: {n_elements} elements exceed the limit of {MAX_ARRAY_ELEMENTS}")
    if len(data) != n_elements * dtype.itemsize:
        raise DecodeError(
            f"{name}: {len(data)} bytes do not fit shape {shape} of {dtype_str} "
            f"({n_elements * dtype.itemsize} expected)"
        )
    # Read-only, as frombuffer is. Little-endian hosts read the bytes in place; others convert to
    # native order so downstream numerics need no conversion.
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    return array if _LITTLE_ENDIAN_HOST else array.astype(dtype.newbyteorder("="))
