"""The wire format of the policy server: msgpack messages whose numpy arrays travel as raw bytes.

The layout of openpi's ``msgpack_numpy``, so that openpi's clients and ours read each other's
messages: an array is the map ``{b"__ndarray__": True, b"data": bytes, b"dtype": "<f4",
b"shape": [..]}`` and a numpy scalar ``{b"__npgeneric__": True, b"data": item, b"dtype": "<i8"}``
(bytes keys, little-endian dtype strings, C order); everything else is plain msgpack. ``unpack``
also reads the str-keyed array map of protocol 1 (``{"__ndarray__": True, "dtype", "shape",
"data"}``). Only numeric and boolean dtypes decode (no object arrays, nothing is executed), and
a malformed array names its key. Maps and lists nest at most ``MAX_DEPTH`` deep: a message is
read without recursion and a deeper one refused naming the field. numpy and msgpack only: robots
import it without jax.
"""
from __future__ import annotations

import dataclasses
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
# Deepest nesting of maps and lists a message may have: a request (1), its observation (2) and
# an array in it sent as nested lists, (B, C, H, W, 3) images (3-7), fit with room to spare.
MAX_DEPTH = 16
# The first byte of a msgpack map and of an array (fix, 16-bit and 32-bit sizes).
MAP_HEADERS = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])
ARRAY_HEADERS = frozenset([*range(0x90, 0xA0), 0xDC, 0xDD])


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


def _decoded(value: dict, field: str) -> Any:
    """``value`` as numpy when it is an encoded array or scalar, else as it is."""
    encoded = _encoded(value)
    if encoded is None:
        return value
    kind, fields = encoded
    return _decode_array(fields, field) if kind == "array" else _decode_scalar(fields, field)


@dataclasses.dataclass
class _Open:
    """A map or list being read: its entries so far and how many are still to come; ``field``
    where it is (map keys and list indices), ``keys`` its map keys only (the observation field a
    value nested in it belongs to), ``key`` its own key in the map holding it (None in a list)."""
    value: dict | list
    left: int
    field: str
    keys: str
    key: Any


def _where(parent: _Open | None, key: Any) -> tuple[str, str]:
    """(field, keys) of the next entry of ``parent``: its value of ``key`` in a map, its next item
    in a list; ("", "") at the top."""
    if parent is None:
        return "", ""
    if isinstance(parent.value, list):
        return f"{parent.field}[{len(parent.value)}]", parent.keys
    name = _name(key)
    return f"{parent.field}.{name}" if parent.field else name, f"{parent.keys}.{name}" if parent.keys else name


def _read(unpacker: msgpack.Unpacker, data: bytes) -> Any:
    """The message of ``data`` (fed to ``unpacker``), read one value at a time without recursion:
    maps and lists at most ``MAX_DEPTH`` deep, map keys strings, encoded arrays and scalars
    decoded."""
    nesting: list[_Open] = []                # the maps and lists being read, outermost first
    while True:
        parent, key = nesting[-1] if nesting else None, None
        if parent is not None and isinstance(parent.value, dict):
            key = unpacker.unpack()
            if not isinstance(key, (str, bytes)):
                raise WireError(f"{parent.field or 'message'}: map keys must be strings, got a key of type "
                                f"{type(key).__name__}", parent.keys)
        header = data[unpacker.tell()] if unpacker.tell() < len(data) else None
        if header in MAP_HEADERS or header in ARRAY_HEADERS:
            field, keys = _where(parent, key)
            if len(nesting) == MAX_DEPTH:
                raise WireError(f"{keys or 'message'}: maps and lists nested more than {MAX_DEPTH} deep (a "
                                f"message may nest at most {MAX_DEPTH}; an observation's arrays need at most 7)",
                                keys)
            is_map = header in MAP_HEADERS
            size = unpacker.read_map_header() if is_map else unpacker.read_array_header()
            if size:
                nesting.append(_Open({} if is_map else [], size, field, keys, key))
                continue
            value = {} if is_map else []
        else:
            value = unpacker.unpack()
        while nesting:                           # the value ends every map and list it completes
            top = nesting[-1]
            if isinstance(top.value, dict):
                top.value[key] = value
            else:
                top.value.append(value)
            top.left -= 1
            if top.left:
                break
            nesting.pop()
            value, key = _decoded(top.value, top.field) if isinstance(top.value, dict) else top.value, top.key
        if not nesting:
            return value


def unpack(data: bytes) -> Any:
    """The message of msgpack bytes, arrays and scalars as numpy; ``WireError`` for anything malformed."""
    if not isinstance(data, (bytes, bytearray)):
        raise WireError(f"expected a binary msgpack frame, got {type(data).__name__}")
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=max(len(data), 1))
    unpacker.feed(data)
    try:
        message = _read(unpacker, bytes(data))
    except WireError:
        raise
    except Exception as e:  # noqa: BLE001 -- msgpack raises many kinds on garbage
        raise WireError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if unpacker.tell() != len(data):
        raise WireError(f"not a msgpack message ({len(data) - unpacker.tell()} bytes after its end)")
    return message
