"""Asynchronous chunk execution at the robot's own control rate (paper §3.3 and App. B).

Every control tick the executor returns one command. It runs the current chunk open-loop for
``execute`` ticks (the execution chunk), asks for the next chunk ``lead`` ticks before those run out
(``lead`` follows the measured latency, so the reply lands just in time), and when a chunk arrives that
was computed from the observation of tick q, starts it at index ``now - q``: the actions that elapsed
during inference are dropped. If no new chunk has come when
the execution chunk is spent, it keeps to the old chunk until ``deadline_s`` has passed since the
request (or the chunk ends), then holds its last command; a chunk with non-finite values or the wrong
shape is refused. Every command is clipped to the embodiment's limits.

``open_below`` > 0 is a gripper dead band: a command on one of the ``grippers`` dims below that fraction of
its [low, high] range is sent as ``low`` (fully open). It is on (0.5, ``DEFAULT_OPEN_BELOW``) by default,
as every CHORUS evaluation runs it; it acts only on the dims named in ``grippers`` (the server's metadata
names them per robot: ``gripper_dims``), and ``open_below=0`` turns it off. A policy's open gripper is
rarely exactly open; a few percent of closing moves the fingers, the robot's state reports it, and a
policy that reads its own gripper state can take that for the start of a grasp and close early
(docs/experiments_log.md, the YAM).

How a new chunk joins the running one is ``stitch``:

- ``"none"``: the new chunk takes over at its index ``now - q``;
- ``"blend"`` (``blend`` > 0 ticks): a cross-fade, like ACT's temporal ensembling over a fixed window: for
  the first ``blend`` ticks of a new chunk the command is ``w·new + (1 - w)·old`` with ``w`` rising
  linearly to 1, where ``old`` is what the previous chunk planned for that tick (while it still has one);
- ``"rtc"``: real-time chunking (Black, Galliker, Levine 2025). Each query also sends ``prev_actions``,
  what the running chunk commands from the query's tick on, and ``delay``, the ticks it expects to
  execute before the answer can start (its measured latency, rounded up); the server samples the new
  chunk by inpainting: its first ``delay`` actions are those, and the rest of the overlap is guided
  towards the running chunk. A CHORUS server takes these keys; an openpi-style client simply omits them.

``stats.switch_ticks`` records the ticks on which a chunk replaced another, for measuring the jumps there.

Time is counted in control ticks, so the same executor runs against a wall clock (a robot) or a
simulated one (rollouts), given a matching requester.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

#: The gripper dead band CHORUS's evaluations run (``chorus.runtime.settings.DEFAULT_GRIPPER_BAND``).
DEFAULT_OPEN_BELOW = 0.5


def execution_chunk(hz: float, seconds: float = 4.0 / 3.0) -> int:
    """Actions executed per chunk, scaled with the control rate: the paper's 40 at 30 Hz and 20 at 15 Hz
    (4/3 s); its basket task runs 30 at 10 Hz (``seconds=3``)."""
    return max(1, round(hz * seconds))


class Requester(Protocol):
    """Gets chunks for the executor. ``submit(obs, tick)``; ``poll(tick)`` -> (chunk, tick of its obs) once."""

    def submit(self, obs: dict[str, Any], tick: int) -> None: ...

    def poll(self, tick: int) -> tuple[np.ndarray, int] | None: ...

    @property
    def busy(self) -> bool: ...


class ThreadRequester:
    """Real time: each request runs in a background thread, so the control loop never blocks."""

    def __init__(self, request: Callable[[dict[str, Any]], np.ndarray]) -> None:
        self._request = request
        self._thread: threading.Thread | None = None
        self._result: tuple[np.ndarray | None, int] | None = None
        self.errors: list[str] = []

    @property
    def busy(self) -> bool:
        return self._thread is not None

    def submit(self, obs: dict[str, Any], tick: int) -> None:
        def work() -> None:
            try:
                self._result = (np.asarray(self._request(obs)), tick)
            except Exception as e:  # a server error must never stop the robot's loop
                self.errors.append(f"{type(e).__name__}: {e}")
                self._result = (None, tick)

        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()

    def poll(self, tick: int) -> tuple[np.ndarray, int] | None:
        if self._thread is None or self._thread.is_alive():
            return None
        self._thread, res, self._result = None, self._result, None
        if res is None or res[0] is None:
            return None
        return res[0], res[1]


@dataclass
class ExecutorStats:
    requests: int = 0
    chunks: int = 0  # chunks started
    refused: int = 0  # chunks with bad values or shapes
    dropped: int = 0  # actions skipped because they elapsed during inference
    held: int = 0  # ticks on which the last command was held (no usable chunk)
    latency_ticks: list[int] = field(default_factory=list)
    switch_ticks: list[int] = field(default_factory=list)  # ticks whose command came first from a new chunk


STITCHES = ("none", "blend", "rtc")


class ChunkExecutor:
    def __init__(
        self,
        requester: Requester | Callable[[dict[str, Any]], np.ndarray],
        *,
        hz: float,
        execute: int,
        low: np.ndarray | list[float],
        high: np.ndarray | list[float],
        expected_latency_s: float = 0.1,
        deadline_s: float = 1.0,
        initial: np.ndarray | None = None,
        blend: int = 0,
        grippers: list[int] | tuple[int, ...] | np.ndarray = (),
        open_below: float = DEFAULT_OPEN_BELOW,
        stitch: str | None = None,
    ) -> None:
        self.requester: Requester = requester if hasattr(requester, "poll") else ThreadRequester(requester)  # type: ignore[arg-type]
        self.hz, self.execute = float(hz), int(execute)
        self.low, self.high = np.asarray(low, np.float32), np.asarray(high, np.float32)
        self.deadline_ticks = max(1, math.ceil(deadline_s * self.hz))
        if blend < 0:
            raise ValueError(f"blend must be >= 0 ticks, got {blend}")
        self.blend = int(blend)
        self.stitch = stitch if stitch is not None else ("blend" if blend else "none")
        if self.stitch not in STITCHES:
            raise ValueError(f"stitch is one of {STITCHES}, got {stitch!r}")
        if (self.stitch == "blend") != (self.blend > 0):
            raise ValueError("stitch='blend' needs blend > 0 ticks, and blend > 0 means stitch='blend'")
        if not 0.0 <= open_below < 1.0:
            raise ValueError(f"open_below is a fraction of the gripper's range in [0, 1), got {open_below}")
        self.grippers = np.asarray(grippers, dtype=np.int64).reshape(-1)
        if len(self.grippers) and (self.grippers.min() < 0 or self.grippers.max() >= len(self.low)):
            raise ValueError(f"gripper dims {self.grippers.tolist()} are outside the {len(self.low)} action dims")
        self.open_below = float(open_below)
        lo, hi = self.low[self.grippers], self.high[self.grippers]
        self._open_at = lo + self.open_below * (hi - lo)  # per gripper dim: below this it is sent as ``low``
        self._prev: tuple[np.ndarray, int] | None = None  # the replaced chunk and its start tick
        self._latency = expected_latency_s * self.hz  # ticks, tracked as a moving average
        self.chunk: np.ndarray | None = None
        self.start = 0  # tick whose observation the current chunk answers
        self.arrived = 0  # tick from which the current chunk is executed
        self.asked_at: int | None = None
        self.last = None if initial is None else self.clip(np.asarray(initial, np.float32))
        self.k = 0
        self._replaces = False  # the current chunk replaced another and has not yet given a command
        self.stats = ExecutorStats()

    @property
    def lead(self) -> int:
        """Ticks before the end of the execution chunk at which the next chunk is asked for."""
        return math.ceil(self._latency) + 1

    def clip(self, a: np.ndarray) -> np.ndarray:
        return np.clip(a, self.low, self.high).astype(np.float32)

    def _dead_band(self, cmd: np.ndarray) -> np.ndarray:
        """Gripper commands below ``open_below`` of their range -> fully open (``low``)."""
        if self.open_below <= 0.0 or not len(self.grippers):
            return cmd
        g = self.grippers
        cmd = cmd.copy()
        cmd[g] = np.where(cmd[g] < self._open_at, self.low[g], cmd[g])
        return cmd

    def _accept(self, chunk: np.ndarray, q: int) -> None:
        d = len(self.low)
        if chunk.ndim != 2 or chunk.shape[1] != d or len(chunk) == 0 or not np.isfinite(chunk).all():
            self.stats.refused += 1
            return
        lat = self.k - q
        self.stats.latency_ticks.append(lat)
        self._latency = 0.7 * self._latency + 0.3 * lat
        if lat >= len(chunk):
            self.stats.refused += 1  # it arrived after all of its actions were due
            return
        self._prev = (self.chunk, self.start) if self.blend and self.chunk is not None else None
        self._replaces = self.chunk is not None
        self.chunk, self.start, self.arrived = self.clip(chunk), q, self.k
        self.stats.chunks += 1
        self.stats.dropped += lat

    def _blended(self, idx: int, ran: int) -> np.ndarray:
        new = self.chunk[idx]
        if self._prev is None or ran >= self.blend:
            return new
        old_chunk, old_start = self._prev
        j = self.k - old_start
        if j >= len(old_chunk):
            return new
        w = (ran + 1) / (self.blend + 1)
        return (w * new + (1.0 - w) * old_chunk[j]).astype(np.float32)

    def _with_plan(self, obs: dict[str, Any], k: int) -> dict[str, Any]:
        """With ``stitch="rtc"``, the query also carries the running chunk from tick ``k`` on and the delay."""
        if self.stitch != "rtc" or self.chunk is None:
            return obs
        prev = self.chunk[k - self.start :]
        if not len(prev):
            return obs
        return {**obs, "prev_actions": prev, "delay": min(len(prev), math.ceil(self._latency))}

    def tick(self, obs: dict[str, Any] | Callable[[], dict[str, Any]]) -> np.ndarray | None:
        """The command for this control tick (None only before any chunk arrived and without ``initial``).
        ``obs`` may be a callable, so the observation is taken only on ticks that ask for a chunk."""
        k = self.k
        got = self.requester.poll(k)
        if got is not None:
            self.asked_at = None
            self._accept(np.asarray(got[0], np.float32), got[1])
        idx = k - self.start if self.chunk is not None else None  # index into the chunk
        ran = k - self.arrived  # actions of this chunk executed so far
        due = idx is None or ran >= self.execute - self.lead or idx >= len(self.chunk) - self.lead
        if not self.requester.busy and due:
            self.requester.submit(self._with_plan(obs() if callable(obs) else obs, k), k)
            self.asked_at = k
            self.stats.requests += 1
        late = self.asked_at is not None and k - self.asked_at > self.deadline_ticks
        usable = self.chunk is not None and idx is not None and idx < len(self.chunk)
        if usable and (ran < self.execute or not late):
            self.last = self._dead_band(self._blended(idx, ran))
            if self._replaces:
                self.stats.switch_ticks.append(k)
                self._replaces = False
        else:
            self.stats.held += 1 if self.chunk is not None or self.last is not None else 0
        self.k += 1
        return None if self.last is None else self.last.copy()
