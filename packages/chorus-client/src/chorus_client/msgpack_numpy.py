"""NumPy arrays in msgpack, in openpi-client's wire format (so either side may be openpi's).

An array travels as ``{"__ndarray__": True, "data": <bytes>, "dtype": "<f4", "shape": [..]}``, a numpy
scalar as ``{"__npgeneric__": True, "data": <item>, "dtype": ".."}``. Only numeric and boolean dtypes
are accepted either way: object, void and complex arrays are refused, and nothing is ever unpickled.
Decoding checks that the bytes match dtype x shape and caps the element count.

A frame from the network can be checked by structure before any object is built
(:func:`check_structure`, or ``unpackb(..., max_items=, max_depth=)``): its msgpack headers are walked
without decoding, counting items and nesting, so a small frame that would expand into millions of
objects (16 MiB of empty lists: seconds of CPU and a gigabyte of memory) is refused after reading at
most ``max_items`` headers; binary payloads are skipped by their declared length.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

ALLOWED_KINDS = frozenset("biuf")  # bool, signed, unsigned, float
MAX_ELEMENTS = 1 << 28  # per array
MAX_DTYPE_CHARS = 16  # "<f4", "|u1", "bool", "float32": short names only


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
        try:
            s = s.decode()
        except UnicodeDecodeError:
            raise FrameError("dtype must be text") from None
    if not isinstance(s, str):
        raise FrameError(f"dtype must be a string, got {type(s).__name__}")
    if len(s) > MAX_DTYPE_CHARS:
        raise FrameError(f"dtype {s[:MAX_DTYPE_CHARS]!r}... is too long")
    try:
        dt = np.dtype(s)
    except Exception:  # numpy raises TypeError, SyntaxError, ValueError... for strings it cannot parse
        raise FrameError(f"unknown dtype {s!r}") from None
    if dt.kind not in ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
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


# msgpack type bytes -> (how many bytes of length or payload follow the type byte, kind):
# kind "fixed": that many payload bytes; "str"/"bin": a length of that many bytes, then the payload;
# "ext": a length, one type byte, the payload; "array"/"map": a count of that many bytes.
_HEADERS: dict[int, tuple[int, str]] = {
    0xC0: (0, "fixed"), 0xC2: (0, "fixed"), 0xC3: (0, "fixed"),
    0xC4: (1, "bin"), 0xC5: (2, "bin"), 0xC6: (4, "bin"),
    0xC7: (1, "ext"), 0xC8: (2, "ext"), 0xC9: (4, "ext"),
    0xCA: (4, "fixed"), 0xCB: (8, "fixed"),
    0xCC: (1, "fixed"), 0xCD: (2, "fixed"), 0xCE: (4, "fixed"), 0xCF: (8, "fixed"),
    0xD0: (1, "fixed"), 0xD1: (2, "fixed"), 0xD2: (4, "fixed"), 0xD3: (8, "fixed"),
    0xD4: (2, "fixed"), 0xD5: (3, "fixed"), 0xD6: (5, "fixed"), 0xD7: (9, "fixed"), 0xD8: (17, "fixed"),
    0xD9: (1, "bin"), 0xDA: (2, "bin"), 0xDB: (4, "bin"),
    0xDC: (2, "array"), 0xDD: (4, "array"), 0xDE: (2, "map"), 0xDF: (4, "map"),
}  # fmt: skip


def check_structure(data: bytes | bytearray | memoryview, *, max_items: int, max_depth: int) -> int:
    """Walk one msgpack object's headers without building anything -> how many items it holds.

    Raises :class:`FrameError` as soon as the frame holds more than ``max_items`` items (every scalar,
    string, binary, array and map counts one) or nests deeper than ``max_depth``, declares more
    bytes or items than the frame has left, uses a reserved type, or has bytes after the object.
    The work is at most ``max_items`` header reads, whatever the frame's size.
    """
    buf = memoryview(data).cast("B") if not isinstance(data, memoryview) else data.cast("B")
    end, pos, items = len(buf), 0, 0
    pending = [1]  # items still to read at each open nesting level
    while pending:
        if pending[-1] == 0:
            pending.pop()
            continue
        pending[-1] -= 1
        if pos >= end:
            raise FrameError("truncated msgpack frame")
        items += 1
        if items > max_items:
            raise FrameError(f"frame holds more than {max_items} items")
        b = buf[pos]
        pos += 1
        if b <= 0x7F or b >= 0xE0:  # fixint
            continue
        if b <= 0x8F or 0x90 <= b <= 0x9F:  # fixmap, fixarray
            count = (b & 0x0F) * (2 if b <= 0x8F else 1)
        elif b <= 0xBF:  # fixstr
            pos += b & 0x1F
            continue
        elif b in _HEADERS:
            width, kind = _HEADERS[b]
            if kind == "fixed":
                pos += width
                continue
            if pos + width > end:
                raise FrameError("truncated msgpack frame")
            n = int.from_bytes(buf[pos : pos + width], "big")
            pos += width
            if kind in ("bin", "ext"):
                pos += n + (1 if kind == "ext" else 0)
                continue
            count = n * (2 if kind == "map" else 1)
        else:  # 0xC1: never used
            raise FrameError(f"reserved msgpack type byte 0x{b:02x}")
        if count > end - pos:  # every item takes at least one byte
            raise FrameError("msgpack container declares more items than the frame holds")
        if count:
            pending.append(count)
            if len(pending) > max_depth + 1:
                raise FrameError(f"frame nests deeper than {max_depth} levels")
    if pos != end:
        raise FrameError("truncated msgpack frame" if pos > end else "bytes after the msgpack object")
    return items


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack, use_bin_type=True)


def unpackb(data: bytes, *, max_bytes: int | None = None, max_items: int | None = None, max_depth: int = 32) -> Any:
    """Decode one frame; any malformation is a :class:`FrameError`. ``max_items``: check the structure
    first (:func:`check_structure`), so a hostile frame is refused before any object is built."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameError("frames must be binary")
    if max_bytes is not None and len(data) > max_bytes:
        raise FrameError(f"frame of {len(data)} bytes is over the limit of {max_bytes}")
    if max_items is not None:
        check_structure(data, max_items=max_items, max_depth=max_depth)
    try:
        return msgpack.unpackb(data, object_hook=_unpack, raw=False, strict_map_key=False)
    except FrameError:
        raise
    except Exception as e:  # msgpack's and numpy's errors alike: every malformation is the client's
        raise FrameError(f"not a msgpack frame ({type(e).__name__}: {str(e)[:120]})") from None
