"""Hostile frames: what a policy server must refuse cheaply, one line each, while its robots keep going.

The server's adversarial tests (``tests/test_server_adversarial.py``) and its benchmark under attack
(``benchmarks/adversarial.py``) send these. Every kind is a function of a random generator and a valid
query (so damage can be done to something that would otherwise pass); it returns the frame to send,
binary or text. ``expect(kind)`` says how the server must answer: a ``bad request`` text frame and a
close (almost all), or a close alone (frames over the size limit, which websockets refuses before
they reach the server's code).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
from chorus_client import packb

MiB = 1 << 20
Frame = bytes | str
Maker = Callable[[np.random.Generator, dict[str, Any]], Frame]


def _array(data: bytes, dtype: Any, shape: Any) -> dict:
    return {"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape}


def _with_state(query: dict[str, Any], state: Any) -> bytes:
    """The valid query with its state replaced by ``state`` (arrays packed as msgpack-numpy, as is)."""
    return msgpack.packb({**query, "state": state}, default=_ndarray, use_bin_type=True)


def _ndarray(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _array(obj.tobytes(), obj.dtype.str, list(obj.shape))
    raise TypeError(type(obj).__name__)


def _empty_lists(n: int) -> bytes:
    return b"\xdd" + struct.pack(">I", n) + b"\x90" * n


KINDS: dict[str, Maker] = {
    "random bytes": lambda rng, q: rng.bytes(int(rng.integers(1, 64 << 10))),
    "16 MiB of empty lists": lambda rng, q: _empty_lists(16 * MiB - 64),
    "nesting depth 100,000": lambda rng, q: b"\x91" * 100_000 + b"\xc0",
    "map of a million maps": lambda rng, q: b"\xdf" + struct.pack(">I", 1 << 20) + b"\x00\x80" * (1 << 20),
    "reserved type byte": lambda rng, q: b"\x82\xa1a\xc1\xa1b\x00",
    "truncated frame": lambda rng, q: packb(q)[: len(packb(q)) // 2],
    "bytes after the frame": lambda rng, q: packb(q) + b"\x00\x01",
    "invalid utf-8 string": lambda rng, q: b"\x81\xa5robot\xa3\xff\xfe\xfd",
    "ext type": lambda rng, q: msgpack.packb({"robot": msgpack.ExtType(5, b"x" * 100)}),
    "not a map": lambda rng, q: packb([1, 2, 3]),
    "a bare integer": lambda rng, q: packb(7),
    "text frame": lambda rng, q: "not msgpack " * int(rng.integers(1, 100)),
    "1 MiB text frame": lambda rng, q: "x" * MiB,
    "dtype ',,'": lambda rng, q: _with_state(q, _array(b"\x00" * 4, ",,", [1])),
    "dtype '04'": lambda rng, q: _with_state(q, _array(b"\x00" * 4, "04", [1])),
    "dtype 'i4,,i4'": lambda rng, q: _with_state(q, _array(b"\x00" * 8, "i4,,i4", [1])),
    "dtype '(2)i4'": lambda rng, q: _with_state(q, _array(b"\x00" * 8, "(2)i4", [1])),
    "structured dtype": lambda rng, q: _with_state(q, _array(b"\x00" * 8, "i4,i4", [1])),
    "object dtype": lambda rng, q: _with_state(q, _array(b"\x00" * 8, "|O", [1])),
    "void dtype": lambda rng, q: _with_state(q, _array(b"\x00" * 8, "V8", [1])),
    "datetime dtype": lambda rng, q: _with_state(q, _array(b"\x00" * 8, "<M8[s]", [1])),
    "a 10 kB dtype": lambda rng, q: _with_state(q, _array(b"", "f" * 10_000, [0])),
    "dtype not a string": lambda rng, q: _with_state(q, _array(b"\x00" * 4, 4, [1])),
    "negative shape": lambda rng, q: _with_state(q, _array(b"", "<f4", [-1])),
    "shape of 2^80 elements": lambda rng, q: _with_state(q, _array(b"", "<f4", [1 << 40, 1 << 40])),
    "shape of 2^64 - 1": lambda rng, q: _with_state(q, _array(b"", "<f4", [(1 << 64) - 1])),
    "shape of strings": lambda rng, q: _with_state(q, _array(b"\x00" * 4, "<f4", ["a"])),
    "shape of 40 dims": lambda rng, q: _with_state(q, _array(b"\x00" * 4, "<f4", [1] * 40)),
    "bytes not matching the shape": lambda rng, q: _with_state(q, _array(b"\x00" * 7, "<f4", [2])),
    "array data not bytes": lambda rng, q: _with_state(q, _array("abcd", "<f4", [1])),
    "state a string": lambda rng, q: _with_state(q, "1 2 3"),
    "state NaN": lambda rng, q: _with_state(q, np.full(np.asarray(q["state"]).shape, np.nan, np.float32)),
    "state wrong length": lambda rng, q: _with_state(q, np.zeros(3, np.float32)),
    "images a list": lambda rng, q: packb({**q, "images": [1, 2]}),
    "images float": lambda rng, q: packb({**q, "images": {k: v.astype(np.float32) for k, v in q["images"].items()}}),
    "images wrong size": lambda rng, q: packb({**q, "images": {k: v[:-2] for k, v in q["images"].items()}}),
    "a 1 MB robot name": lambda rng, q: packb({**q, "robot": "r" * MiB}),
    "robot a number": lambda rng, q: packb({**q, "robot": 3}),
    "unknown robot": lambda rng, q: packb({**q, "robot": "ur5"}),
    "a 1 MB key": lambda rng, q: packb({**q, "k" * MiB: 1}),
    "keys of mixed types": lambda rng, q: msgpack.packb({1: 2, "robot": q["robot"], b"x": 1}),
    "a 1 MB prompt": lambda rng, q: packb({**q, "prompt": "p" * MiB}),
    "prompt not a string": lambda rng, q: packb({**q, "prompt": [1, 2]}),
    "prompt over the token budget": lambda rng, q: packb({**q, "prompt": "stack the cups " * 33}),
    "15 MiB of noise in an array": lambda rng, q: _with_state(q, _array(rng.bytes(15 * MiB), "|u1", [15 * MiB])),
    "17 MiB frame (over the limit)": lambda rng, q: b"\x00" * (17 * MiB),
}

#: Kinds websockets itself refuses (close 1009, message too big) before any server code runs.
CLOSED_BY_WEBSOCKETS = frozenset({"17 MiB frame (over the limit)"})


def expect(kind: str) -> str:
    """'bad request': a text frame starting 'bad request', then a close; 'close': only a close."""
    return "close" if kind in CLOSED_BY_WEBSOCKETS else "bad request"


def make(kind: str, rng: np.random.Generator, query: dict[str, Any]) -> Frame:
    return KINDS[kind](rng, query)
