"""ChunkExecutor on a simulated clock: latency compensation, execution horizon, deadlines, refusals,
the gripper dead band and cross-fades."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from chorus_client import ChunkExecutor, ObservationHistory, execution_chunk


class Delayed:
    """A requester whose replies arrive ``delay`` ticks after the query; ``make(tick)`` builds the chunk."""

    def __init__(self, delay: int, make) -> None:
        self.delay, self.make = delay, make
        self.pending: tuple[int, int] | None = None  # (tick asked, tick due)
        self.asked: list[int] = []

    @property
    def busy(self) -> bool:
        return self.pending is not None

    def submit(self, obs: dict[str, Any], tick: int) -> None:
        self.asked.append(tick)
        self.pending = (tick, tick + self.delay)

    def poll(self, tick: int):
        if self.pending is None or tick < self.pending[1]:
            return None
        q, _ = self.pending
        self.pending = None
        return self.make(q), q


def ramp(q: int, h: int = 20) -> np.ndarray:
    """A chunk whose action i is the tick it is meant for: q + i (1 dim), so the executed value says which
    tick's plan ran."""
    return (q + np.arange(h, dtype=np.float32))[:, None]


def run(ex: ChunkExecutor, ticks: int) -> list[float | None]:
    out = []
    for _ in range(ticks):
        a = ex.tick({})
        out.append(None if a is None else float(a[0]))
    return out


def test_actions_that_elapse_during_inference_are_skipped() -> None:
    req = Delayed(3, ramp)
    ex = ChunkExecutor(req, hz=10, execute=8, low=[-1e6], high=[1e6], expected_latency_s=0.3)
    cmds = run(ex, 40)
    assert cmds[:3] == [None, None, None]  # nothing before the first chunk lands
    ran = [c for c in cmds if c is not None]
    # every command is the plan for the tick it executes on: latency compensated, no jump back in time
    assert [c for i, c in enumerate(cmds) if c is not None] == [float(i) for i, c in enumerate(cmds) if c is not None]
    assert ex.stats.dropped == 3 * ex.stats.chunks and ex.stats.held == 0 and len(ran) == 37
    # the next chunk is asked for `lead` ticks before the execution chunk is spent, so it lands in time
    assert all(b - a <= 8 for a, b in zip(req.asked, req.asked[1:], strict=False))


def test_a_late_chunk_runs_on_until_the_deadline_then_holds() -> None:
    req = Delayed(1, ramp)
    ex = ChunkExecutor(req, hz=10, execute=5, low=[-1e6], high=[1e6], deadline_s=0.5, expected_latency_s=0.1)
    run(ex, 3)
    req.delay = 10_000  # the server goes silent
    cmds = run(ex, 30)
    held = [c for c in cmds if c == cmds[-1]]
    assert ex.stats.held > 0 and len(held) > 10  # holds its last command, never None
    assert all(c is not None for c in cmds)


@pytest.mark.parametrize("bad", [np.full((20, 1), np.nan), np.zeros((20, 2)), np.zeros((0, 1)), np.zeros(20)])
def test_bad_chunks_are_refused_and_counted(bad: np.ndarray) -> None:
    ex = ChunkExecutor(Delayed(1, lambda q: bad), hz=10, execute=5, low=[-1], high=[1], initial=np.zeros(1))
    cmds = run(ex, 10)
    assert ex.stats.refused >= 1 and ex.stats.chunks == 0 and cmds == [0.0] * 10


def test_commands_are_clipped_and_the_gripper_dead_band_opens_small_closes() -> None:
    chunk = np.array([[5.0, 0.2], [-5.0, 0.4], [0.0, 0.6], [0.0, 1.0]] * 5, np.float32)
    ex = ChunkExecutor(Delayed(0, lambda q: chunk), hz=10, execute=20, low=[-1, 0], high=[1, 1],
                       grippers=[1], open_below=0.5)  # fmt: skip
    assert ex.tick({}) is None  # the query is out; no chunk yet, no initial command
    got = np.array([ex.tick({}) for _ in range(4)])  # from index 1: the reply came a tick after the query
    assert got[:, 0].tolist() == [-1.0, 0.0, 0.0, 1.0]
    assert got[:, 1].tolist() == pytest.approx([0.0, 0.6, 1.0, 0.0])  # 0.4 and 0.2 go out fully open
    with pytest.raises(ValueError, match="fraction"):
        ChunkExecutor(Delayed(0, ramp), hz=10, execute=5, low=[0], high=[1], open_below=1.0)
    with pytest.raises(ValueError, match="outside"):
        ChunkExecutor(Delayed(0, ramp), hz=10, execute=5, low=[0], high=[1], grippers=[3])


def test_the_dead_band_is_on_by_default_for_named_grippers_only() -> None:
    from chorus_client.executor import DEFAULT_OPEN_BELOW

    chunk = np.full((20, 2), 0.3, np.float32)
    banded = ChunkExecutor(Delayed(0, lambda q: chunk), hz=10, execute=20, low=[0, 0], high=[1, 1], grippers=[1])
    free = ChunkExecutor(Delayed(0, lambda q: chunk), hz=10, execute=20, low=[0, 0], high=[1, 1])
    banded.tick({}), free.tick({})
    assert DEFAULT_OPEN_BELOW == 0.5
    assert banded.tick({}).tolist() == pytest.approx([0.3, 0.0]) and free.tick({}).tolist() == pytest.approx([0.3, 0.3])


def test_blend_cross_fades_from_the_old_plan_to_the_new() -> None:
    old = lambda q: np.zeros((30, 1), np.float32)  # noqa: E731
    req = Delayed(0, old)
    ex = ChunkExecutor(req, hz=10, execute=10, low=[-10], high=[10], blend=4, expected_latency_s=0.0)
    run(ex, 5)
    req.make = lambda q: np.ones((30, 1), np.float32)
    cmds = run(ex, 15)
    first_new = next(i for i, c in enumerate(cmds) if c > 0)
    assert cmds[first_new : first_new + 5] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])


def test_a_plain_callable_runs_in_a_thread_and_never_blocks_the_loop() -> None:
    import threading

    gate = threading.Event()

    def slow(obs: dict) -> np.ndarray:
        gate.wait(5)
        return np.ones((10, 1), np.float32)

    ex = ChunkExecutor(slow, hz=10, execute=5, low=[-1], high=[1], initial=np.zeros(1))
    assert [float(ex.tick({})[0]) for _ in range(3)] == [0.0, 0.0, 0.0]  # returned while the query waits
    gate.set()
    ex.requester._thread.join(5)  # type: ignore[attr-defined]
    assert float(ex.tick({})[0]) == 1.0


def test_execution_chunk_scales_with_the_rate_and_history_stacks() -> None:
    assert (execution_chunk(30), execution_chunk(15), execution_chunk(10, 3.0)) == (40, 20, 30)
    h = ObservationHistory(3)
    with pytest.raises(ValueError, match="no observation"):
        h.stacked()
    for i in range(4):
        h.push({"images": {"top": np.full((2, 2, 3), i, np.uint8)}, "state": np.full(2, i), "task": f"t{i}"})
    s = h.stacked()
    assert s["state"][:, 0].tolist() == [1, 2, 3] and s["images"]["top"].shape == (3, 2, 2, 3) and s["task"] == "t3"
