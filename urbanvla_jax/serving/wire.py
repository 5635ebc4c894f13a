"""The wire format of the policy server: msgpack messages whose numpy arrays travel as raw bytes.

An array is the map ``{"__ndarray__": True, "dtype": "<u1", "shape": [..], "data": bytes}``
(little-endian dtype strings, C order), the convention openpi's clients use; everything else is
plain msgpack. Only numeric and boolean dtypes decode (no object arrays, nothing is executed),
and a malformed array names its key. numpy and msgpack only: robots import it without jax.
"""
from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

ARRAY_KEY = "__ndarray__"
KINDS = "biuf"                       # bool, int, unsigned, float dtypes only


class WireError(ValueError):
    """A message that does not decode; ``field`` names where."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


def _encode_default(value: Any):
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in KINDS:
            raise TypeError(f"arrays of dtype {value.dtype} do not travel (numeric and bool only)")
        array = np.ascontiguousarray(value)
        return {ARRAY_KEY: True, "dtype": array.dtype.newbyteorder("<").str if array.dtype.itemsize > 1
                else array.dtype.str, "shape": list(array.shape),
                "data": array.astype(array.dtype.newbyteorder("<")).tobytes()}
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot encode {type(value).__name__}")


def pack(message: Any) -> bytes:
    """msgpack bytes of a message (dicts, lists, numbers, strings, numpy arrays)."""
    return msgpack.packb(message, default=_encode_default, use_bin_type=True)


def _decode_array(obj: dict, field: str) -> np.ndarray:
    try:
        dtype = np.dtype(obj["dtype"])
        shape = tuple(int(s) for s in obj["shape"])
        data = obj["data"]
    except (KeyError, TypeError, ValueError) as e:
        raise WireError(f"{field}: malformed array ({e})", field) from None
    if dtype.kind not in KINDS or not isinstance(data, bytes) or any(s < 0 for s in shape):
        raise WireError(f"{field}: malformed array (dtype {dtype}, shape {shape})", field)
    if len(data) != dtype.itemsize * int(np.prod(shape, dtype=np.int64)):
        raise WireError(f"{field}: {len(data)} bytes do not fill shape {shape} of {dtype}", field)
    return np.frombuffer(data, dtype).reshape(shape).astype(dtype.newbyteorder("="), copy=False)


def _arrays(value: Any, field: str) -> Any:
    if isinstance(value, dict):
        if value.get(ARRAY_KEY) is True:
            return _decode_array(value, field)
        return {k: _arrays(v, f"{field}.{k}" if field else str(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_arrays(v, f"{field}[{i}]") for i, v in enumerate(value)]
    return value


def unpack(data: bytes) -> Any:
    """The message of msgpack bytes, arrays as numpy; ``WireError`` for anything malformed."""
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"expected a binary msgpack frame, got {type(data).__name__}")
    try:
        message = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as e:  # noqa: BLE001 -- msgpack raises many kinds on garbage
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    return _arrays(message, "")
