"""The wire format of the policy server: msgpack messages whose numpy arrays travel as raw bytes.

The layout of openpi's ``msgpack_numpy``, so that openpi's clients and ours read each other's
messages: an array is the map ``{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4",
b"shape": [..]}`` and a numpy scalar ``{b"__npgeneric__": True, b"data": item, b"dtype": "<i8"}``
(bytes keys, little-endian dtype strings, C order); everything else is plain msgpack. ``unpack``
also reads the str-keyed array map of protocol 1 (``{"__ndarray__": True, "dtype", "shape",
"data"}``). Only numeric and boolean dtypes decode (no object arrays, nothing is executed), and
a malformed array names its key. numpy and msgpack only: robots import it without jax.
"""
from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL = 2                         # the message protocol's version, in the server's metadata
ARRAY_KEY = b"__ndarray__"
SCALAR_KEY = b"__npgeneric__"
KINDS = "biuf"                       # bool, int, unsigned, float dtypes only
# The Python type a scalar's ``data`` has, per dtype kind (bool is an int: checked first).
SCALAR_TYPES = {"b": (bool,), "i": (int,), "u": (int,), "f": (int, float)}


class WireError(ValueError):
    """A message that does not decode; ``field`` names where."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


def _encode_default(value: Any):
    if isinstance(value, (np.ndarray, np.generic)):
        if value.dtype.kind not in KINDS:
            raise TypeError(f"arrays of dtype {value.dtype} do not travel (numeric and bool only)")
        dtype = value.dtype.newbyteorder("<")
        if isinstance(value, np.generic):
            return {SCALAR_KEY: True, b"data": value.item(), b"dtype": dtype.str}
        return {ARRAY_KEY: True, b"data": value.astype(dtype, copy=False).tobytes(), b"dtype": dtype.str,
                b"shape": value.shape}
    raise TypeError(f"cannot encode {type(value).__name__}")


def pack(message: Any) -> bytes:
    """msgpack bytes of a message (dicts, lists, numbers, strings, numpy arrays and scalars)."""
    return msgpack.packb(message, default=_encode_default, use_bin_type=True)


def _name(key: Any) -> str:
    return key.decode("utf-8", "replace") if isinstance(key, bytes) else str(key)


def _encoded(value: dict) -> tuple[str, dict[str, Any]] | None:
    """("array" | "scalar", its fields by str name) when ``value`` is an encoded numpy value
    (bytes keys, or the str keys of protocol 1), else None."""
    for kind, marker in (("array", ARRAY_KEY), ("scalar", SCALAR_KEY)):
        for key in (marker, marker.decode()):
            if value.get(key) is True:
                return kind, {_name(k): v for k, v in value.items() if type(k) is type(key)}
    return None


def _dtype(value: Any, field: str) -> np.dtype:
    if not isinstance(value, str):
        raise WireError(f"{field}: malformed array (dtype {value!r}, expected a dtype string such as '<f4')", field)
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError) as e:
        raise WireError(f"{field}: malformed array (dtype {value!r}: {e})", field) from None
    if dtype.kind not in KINDS:
        raise WireError(f"{field}: malformed array (dtype {dtype}; numeric and bool only)", field)
    return dtype


def _decode_array(fields: dict[str, Any], field: str) -> np.ndarray:
    dtype = _dtype(fields.get("dtype"), field)
    shape, data = fields.get("shape"), fields.get("data")
    if (not isinstance(shape, list)
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise WireError(f"{field}: malformed array (shape {shape!r}, expected a list of sizes >= 0)", field)
    if not isinstance(data, bytes):
        raise WireError(f"{field}: malformed array (data of type {type(data).__name__}, expected bytes)", field)
    if len(data) != dtype.itemsize * math.prod(shape):
        raise WireError(f"{field}: {len(data)} bytes do not fill shape {tuple(shape)} of {dtype}", field)
    return np.frombuffer(data, dtype).reshape(shape).astype(dtype.newbyteorder("="), copy=False)


def _decode_scalar(fields: dict[str, Any], field: str) -> np.generic:
    dtype = _dtype(fields.get("dtype"), field)
    data = fields.get("data")
    if not isinstance(data, SCALAR_TYPES[dtype.kind]) or (dtype.kind != "b" and isinstance(data, bool)):
        raise WireError(f"{field}: malformed scalar (data {data!r} for dtype {dtype})", field)
    try:
        return dtype.type(data)
    except OverflowError as e:
        raise WireError(f"{field}: malformed scalar ({data!r} does not fit {dtype}: {e})", field) from None


def _arrays(value: Any, field: str) -> Any:
    if isinstance(value, dict):
        encoded = _encoded(value)
        if encoded is not None:
            kind, fields = encoded
            return _decode_array(fields, field) if kind == "array" else _decode_scalar(fields, field)
        return {k: _arrays(v, f"{field}.{_name(k)}" if field else _name(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_arrays(v, f"{field}[{i}]") for i, v in enumerate(value)]
    return value


def unpack(data: bytes) -> Any:
    """The message of msgpack bytes, arrays and scalars as numpy; ``WireError`` for anything malformed."""
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"expected a binary msgpack frame, got {type(data).__name__}")
    try:
        message = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # noqa: BLE001 -- msgpack raises many kinds on garbage
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    return _arrays(message, "")
