"""NumPy arrays in msgpack, in openpi-client's wire format (so either side may be openpi's).

An array travels as ``{"__ndarray__": True, "data": <bytes>, "dtype": "<f4", "shape": [..]}``, a numpy
scalar as ``{"__npgeneric__": True, "data": <item>, "dtype": ".."}``. Only numeric and boolean dtypes
are accepted either way: object, void and complex arrays are refused, and nothing is ever unpickled.
Decoding checks that the bytes match dtype x shape and caps the element count.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

ALLOWED_KINDS = frozenset("biuf")  # bool, signed, unsigned, float
MAX_ELEMENTS = 1 << 28  # per array


class FrameError(ValueError):
    """A frame that is not valid msgpack-numpy."""


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise TypeError(f"unsupported array dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in ALLOWED_KINDS:
            raise TypeError(f"unsupported scalar dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _get(obj: dict, key: str) -> Any:
    return obj[key.encode()] if key.encode() in obj else obj[key]


def _dtype(s: Any) -> np.dtype:
    if isinstance(s, bytes):
        s = s.decode()
    if not isinstance(s, str):
        raise FrameError(f"dtype must be a string, got {type(s).__name__}")
    try:
        dt = np.dtype(s)
    except TypeError as e:
        raise FrameError(f"unknown dtype {s!r}") from e
    if dt.kind not in ALLOWED_KINDS:
        raise FrameError(f"dtype {s!r} is not allowed (numeric and bool only)")
    return dt


def _unpack(obj: dict) -> Any:
    if b"__ndarray__" in obj or "__ndarray__" in obj:
        try:
            data, dt, shape = _get(obj, "data"), _dtype(_get(obj, "dtype")), _get(obj, "shape")
        except KeyError as e:
            raise FrameError(f"array is missing {e}") from None
        if not isinstance(data, bytes) or not isinstance(shape, (list, tuple)):
            raise FrameError("array data must be bytes and its shape a list")
        if not all(isinstance(d, int) and d >= 0 for d in shape):
            raise FrameError(f"bad array shape {shape}")
        n = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if n > MAX_ELEMENTS:
            raise FrameError(f"array of {n} elements is too large")
        if n * dt.itemsize != len(data):
            raise FrameError(f"array bytes ({len(data)}) do not match shape {list(shape)} x {dt}")
        return np.frombuffer(data, dtype=dt).reshape(shape).copy()
    if b"__npgeneric__" in obj or "__npgeneric__" in obj:
        try:
            return _dtype(_get(obj, "dtype")).type(_get(obj, "data"))
        except (KeyError, TypeError, ValueError, OverflowError) as e:
            raise FrameError(f"bad numpy scalar ({e})") from None
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack, use_bin_type=True)


def unpackb(data: bytes, *, max_bytes: int | None = None) -> Any:
    """Decode one frame; any malformation is a :class:`FrameError`."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameError("frames must be binary")
    if max_bytes is not None and len(data) > max_bytes:
        raise FrameError(f"frame of {len(data)} bytes is over the limit of {max_bytes}")
    try:
        return msgpack.unpackb(data, object_hook=_unpack, raw=False, strict_map_key=False)
    except FrameError:
        raise
    except (ValueError, TypeError, KeyError, OverflowError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError, RecursionError) as e:  # fmt: skip
        raise FrameError(f"not a msgpack frame ({type(e).__name__}: {e})") from None
