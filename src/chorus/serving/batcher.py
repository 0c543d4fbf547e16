"""Micro-batching: queries that arrive within a short window go through the model together.

The first query of a batch waits at most ``window_ms`` for company, and a batch holds at most
``max_batch`` queries; the model runs on the process's torch thread (``chorus.compute``), so the event
loop keeps receiving while it works (queries that arrive meanwhile form the next batch). A batch does not
wait for company that cannot come: given ``senders`` (how many clients could have a query in it: the
server's open sessions, each with at most one query in flight), it closes as soon as it holds that many:
a lone robot's query goes straight to the model.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from chorus import compute
from chorus.policy import Query

log = logging.getLogger("chorus.serving")


@dataclass(frozen=True)
class Timing:
    queue_ms: float  # from arrival to the start of its batch's forward pass
    infer_ms: float  # the batch's forward pass
    batch_size: int


class MicroBatcher:
    def __init__(
        self,
        infer_batch: Callable[[Sequence[Query]], list[np.ndarray]],
        *,
        max_batch: int = 8,
        window_ms: float = 5.0,
        senders: Callable[[], int] | None = None,
    ) -> None:
        if max_batch < 1 or window_ms < 0:
            raise ValueError("max_batch must be >= 1 and window_ms >= 0")
        self.infer_batch, self.max_batch, self.window = infer_batch, max_batch, window_ms / 1e3
        self.senders = senders  # None: unknown, every batch waits out its window
        self._queue: asyncio.Queue[tuple[Query, float, asyncio.Future]] = asyncio.Queue()
        self._pool = compute.executor()  # every forward on the process's one torch thread
        self._task: asyncio.Task | None = None
        self.batches: list[int] = []  # sizes of the batches run, for tests and logs

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task

    async def submit(self, query: Query) -> tuple[np.ndarray, Timing]:
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        await self._queue.put((query, time.perf_counter(), fut))
        return await fut

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            deadline = loop.time() + self.window
            while len(batch) < self.max_batch:
                if self.senders is not None and len(batch) >= self.senders():
                    break  # everyone who could send is in this batch
                left = deadline - loop.time()
                try:
                    batch.append(
                        self._queue.get_nowait() if left <= 0 else await asyncio.wait_for(self._queue.get(), left)
                    )
                except (TimeoutError, asyncio.QueueEmpty):
                    break
            batch = [b for b in batch if not b[2].cancelled()]  # clients that left while queued
            if not batch:
                continue
            t0 = time.perf_counter()
            queries = [q for q, _, _ in batch]
            try:
                results = await loop.run_in_executor(self._pool, self.infer_batch, queries)
            except Exception as e:
                log.exception("inference failed for a batch of %d", len(batch))
                for _, _, fut in batch:
                    if not fut.done():
                        fut.set_exception(e)
                continue
            infer_ms = (time.perf_counter() - t0) * 1e3
            self.batches.append(len(batch))
            for (_, arrived, fut), actions in zip(batch, results, strict=True):
                if not fut.done():
                    fut.set_result((actions, Timing((t0 - arrived) * 1e3, infer_ms, len(batch))))
