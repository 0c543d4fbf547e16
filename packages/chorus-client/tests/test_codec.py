"""msgpack-numpy: openpi's wire format both ways, and every malformed frame a FrameError."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest
from chorus_client.msgpack_numpy import FrameError, check_structure, packb, unpackb


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "|u1", "<i8", "|b1", "<u2", ">f4"])
def test_arrays_round_trip_with_dtype_and_shape(dtype: str) -> None:
    a = (np.arange(24) % 2 if dtype == "|b1" else np.arange(24)).astype(dtype).reshape(2, 3, 4)
    b = unpackb(packb({"x": a, "nested": [a[0], {"y": a[1, 0]}]}))
    assert b["x"].dtype == a.dtype and b["x"].shape == (2, 3, 4) and np.array_equal(b["x"], a)
    assert np.array_equal(b["nested"][1]["y"], a[1, 0])
    assert b["x"].flags.writeable  # a copy, not a view of the frame


def test_the_wire_layout_is_openpis() -> None:
    """What openpi-client's msgpack_numpy writes: a map with binary keys __ndarray__, data, dtype, shape."""
    raw = msgpack.unpackb(packb(np.zeros((2, 3), np.float32)), raw=False)
    assert raw == {b"__ndarray__": True, b"data": bytes(24), b"dtype": "<f4", b"shape": [2, 3]}
    scalar = msgpack.unpackb(packb(np.float32(1.5)), raw=False)
    assert scalar[b"__npgeneric__"] is True and scalar[b"dtype"] == "<f4" and scalar[b"data"] == 1.5
    # text keys (another writer's choice) decode the same
    text = msgpack.packb({"__ndarray__": True, "data": bytes(8), "dtype": "<f4", "shape": [2]}, use_bin_type=True)
    assert np.array_equal(unpackb(text), np.zeros(2, np.float32))
    assert unpackb(packb(np.int64(7))) == 7 and isinstance(unpackb(packb(np.int64(7))), np.int64)


@pytest.mark.parametrize("obj", [np.array(["a"], object), np.zeros(2, np.complex64), np.zeros(1, "V4")])
def test_unsafe_dtypes_are_refused_when_packing(obj: np.ndarray) -> None:
    with pytest.raises(TypeError, match="unsupported"):
        packb(obj)


def _frame(dtype: object = "<f4", shape: object = (2,), data: object = bytes(8)) -> bytes:
    return msgpack.packb({"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape}, use_bin_type=True)


@pytest.mark.parametrize(
    ("frame", "says"),
    [
        (_frame(dtype="|O"), "not allowed"),
        (_frame(dtype="c8"), "not allowed"),
        (_frame(dtype=",,"), "unknown dtype"),  # numpy raises SyntaxError for these
        (_frame(dtype="i4,,i4"), "unknown dtype"),
        (_frame(dtype="04"), "unknown dtype"),
        (_frame(dtype="<f4" * 20), "too long"),
        (_frame(dtype=[("a", "<f4")]), "must be a string"),
        (_frame(data=bytes(7)), "do not match"),
        (_frame(shape=[-1]), "bad array shape"),
        (_frame(shape=[1 << 20, 1 << 20]), "too large"),
        (_frame(data="text"), "must be bytes"),
        (msgpack.packb({"__ndarray__": True, "data": b""}), "missing"),
        (b"\xc1", "not a msgpack frame"),
        (b"\x92\x01", "not a msgpack frame"),
    ],
)
def test_malformed_frames_are_frame_errors(frame: bytes, says: str) -> None:
    with pytest.raises(FrameError, match=says):
        unpackb(frame)


def test_limits_refuse_before_decoding() -> None:
    with pytest.raises(FrameError, match="over the limit"):
        unpackb(bytes(101), max_bytes=100)
    with pytest.raises(FrameError, match="must be binary"):
        unpackb("text")  # type: ignore[arg-type]
    # 16 M empty lists in 16 MiB: refused after max_items header reads, without building a list
    n = (16 << 20) - 64
    bomb = b"\xdd" + struct.pack(">I", n) + b"\x90" * n
    with pytest.raises(FrameError, match="more than 1000 items"):
        unpackb(bomb, max_items=1000)
    deep = b"\x91" * 50 + b"\x00"
    with pytest.raises(FrameError, match="deeper than 8"):
        unpackb(deep, max_items=1000, max_depth=8)
    assert unpackb(deep, max_items=1000, max_depth=64) is not None


def test_check_structure_counts_items_and_skips_payloads() -> None:
    frame = packb({"images": {"top": np.zeros((64, 64, 3), np.uint8)}, "state": np.zeros(7, np.float32)})
    # 1 outer map + 2 keys + 2 values(maps) ...: the count is exact and the 12 KB image payload is one item
    assert check_structure(frame, max_items=100, max_depth=8) == len(_items(msgpack.unpackb(frame, raw=False)))
    with pytest.raises(FrameError, match="bytes after"):
        check_structure(frame + b"\x00", max_items=100, max_depth=8)
    with pytest.raises(FrameError, match=r"truncated|declares more"):
        check_structure(frame[:-5], max_items=100, max_depth=8)
    with pytest.raises(FrameError, match="more items than the frame holds"):
        check_structure(b"\xdd\xff\xff\xff\xff", max_items=10, max_depth=8)


def _items(obj: object) -> list[object]:
    """Every item of a decoded msgpack object, containers and map keys included (as check_structure counts)."""
    out: list[object] = [obj]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _items(k) + _items(v)
    elif isinstance(obj, list):
        for v in obj:
            out += _items(v)
    return out
