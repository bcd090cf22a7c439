"""The wire format of the policy server: one JSON header and raw numpy array bytes per message.

A frame (one websocket binary message) is::

    b"CGYM"                 4 bytes, magic
    version                 1 byte, :data:`WIRE_VERSION`
    header length N         4 bytes, unsigned, little-endian
    header                  N bytes, a UTF-8 JSON object
    array bytes             each array's C-order bytes at its ``offset`` (8-byte aligned)

The header holds the message's fields and, under ``"arrays"``, one entry per array:
``{"name": str, "dtype": "<f4", "shape": [2, 96, 96, 3], "offset": int}``. Dtypes are
numpy's little-endian type strings of :data:`DTYPES` (bool, integers, floats): no objects and
no pickle, so a frame can only ever decode to plain arrays and JSON values.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["DTYPES", "WIRE_VERSION", "FrameError", "decode", "encode"]

MAGIC = b"CGYM"
WIRE_VERSION = 1
_PREFIX = struct.Struct("<4sBI")  # magic, version, header length
_ALIGN = 8
#: The array dtypes a frame may carry, as numpy type strings (little-endian).
_NAMES = "bool uint8 int8 uint16 int16 uint32 int32 uint64 int64 float16 float32 float64"
DTYPES = frozenset(np.dtype(name).newbyteorder("<").str for name in _NAMES.split())


class FrameError(ValueError):
    """A frame that is not a valid message of this format (truncated, corrupt, foreign)."""


def encode(header: Mapping[str, Any], arrays: Mapping[str, np.ndarray] | None = None) -> bytes:
    """One frame of ``header`` (JSON-serialisable, without an ``"arrays"`` key) and ``arrays``.

    Raises:
        TypeError: For an array whose dtype is not one of :data:`DTYPES` (e.g. object or
            string arrays), naming it.
    """
    entries, buffers, offset = [], [], 0
    for name, value in (arrays or {}).items():
        array = np.asarray(value)
        dtype = array.dtype.newbyteorder("<")
        if dtype.str not in DTYPES:
            raise TypeError(
                f"array {name!r} has dtype {array.dtype}; the policy server carries only "
                f"bool, integer and float arrays"
            )
        data = np.ascontiguousarray(array, dtype=dtype).tobytes()
        entries.append({"name": name, "dtype": dtype.str, "shape": list(array.shape),
                        "offset": offset})  # fmt: skip
        buffers.append(data)
        offset += len(data)
        pad = -offset % _ALIGN
        buffers.append(b"\0" * pad)
        offset += pad
    text = json.dumps({**header, "arrays": entries}, separators=(",", ":")).encode()
    # The array block starts 8-byte aligned too, so every array is aligned in the frame.
    text += b" " * (-(_PREFIX.size + len(text)) % _ALIGN)
    return b"".join([_PREFIX.pack(MAGIC, WIRE_VERSION, len(text)), text, *buffers])


def decode(frame: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The header and the arrays (writable copies, by name) of one frame.

    Raises:
        FrameError: Naming what is wrong: not a frame of this format or version, a header
            that is not a JSON object, an array entry with an unknown dtype or bad shape,
            or array bytes outside the frame.
    """
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise FrameError(f"expected a binary frame, got {type(frame).__name__}")
    view = memoryview(frame)
    if len(view) < _PREFIX.size:
        raise FrameError(f"a frame starts with {_PREFIX.size} bytes, got {len(view)}")
    magic, version, length = _PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise FrameError(f"not a cot-gym policy server frame (starts with {bytes(magic)!r})")
    if version != WIRE_VERSION:
        raise FrameError(f"frame format version {version}; this side reads {WIRE_VERSION}")
    start = _PREFIX.size + length
    if start > len(view):
        raise FrameError(f"the header's {length} bytes run past the frame's {len(view)}")
    try:
        header = json.loads(bytes(view[_PREFIX.size : start]))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FrameError(f"the header is not valid JSON: {err}") from None
    if not isinstance(header, dict) or not isinstance(header.get("arrays", []), list):
        raise FrameError("the header must be a JSON object whose 'arrays' is a list")
    arrays = {}
    for entry in header.pop("arrays", []):
        name, array = _array(entry, view, start)
        if name in arrays:
            raise FrameError(f"array {name!r} appears twice")
        arrays[name] = array
    return header, arrays


def _array(entry: Any, view: memoryview, start: int) -> tuple[str, np.ndarray]:
    if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
        raise FrameError(f"an array entry must be an object with a 'name', got {entry!r}")
    name, dtype, shape, offset = (entry.get(k) for k in ("name", "dtype", "shape", "offset"))
    if dtype not in DTYPES:
        raise FrameError(f"array {name!r}: dtype {dtype!r} is not one of {sorted(DTYPES)}")
    if not (isinstance(shape, list) and all(_count(n) for n in shape)) or not _count(offset):
        raise FrameError(
            f"array {name!r}: shape must be a list of ints >= 0 and offset an int >= 0, got "
            f"shape {shape!r}, offset {offset!r}"
        )
    nbytes = math.prod(shape) * np.dtype(dtype).itemsize
    if start + offset + nbytes > len(view):
        raise FrameError(
            f"array {name!r} ({dtype} {tuple(shape)}, {nbytes} bytes at {offset}) runs past "
            f"the frame's {len(view) - start} array bytes"
        )
    flat = np.frombuffer(view, dtype, math.prod(shape), start + offset)
    return name, flat.reshape(shape).copy()


def _count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0
