"""One thread for a process's torch work.

With PyTorch's OpenMP backend, once two threads of one process have each run a parallel torch
operation, both run every later operation several times slower: measured on a 2-core CPU, a 64 px
``pi05_tiny`` query took 30 ms on the main thread alone and 140-160 ms once a server thread had
joined it, and 256 x 256 matmuls 3x slower in either thread for as long as the process lived.
A server that loads its policy on the main thread and runs batches on a worker thread, or an
evaluation that trains and then serves in one process, pays that on every query.

So everything that loads, trains or runs a model inside the library goes through :func:`run`,
which executes it on one long-lived thread (``chorus-torch``) and returns its result; called from
that thread it just calls. :func:`executor` is the same thread for asyncio's ``run_in_executor``.

>>> run(on_torch_thread), on_torch_thread()
(True, False)
"""

from __future__ import annotations

import concurrent.futures
import functools
import queue
import threading
from collections.abc import Callable
from typing import Any, ParamSpec, TypeVar

P = ParamSpec("P")
T = TypeVar("T")

THREAD_NAME = "chorus-torch"


class TorchThread(concurrent.futures.Executor):
    """One daemon thread running submitted calls in order. A daemon, so that Ctrl-C in the main thread
    ends the process even while a long call (a training) runs here; checkpoints are written atomically."""

    def __init__(self) -> None:
        self._jobs: queue.SimpleQueue[tuple[concurrent.futures.Future, Callable, tuple, dict]] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._work, name=THREAD_NAME, daemon=True)
        self._thread.start()

    @property
    def ident(self) -> int | None:
        return self._thread.ident

    def _work(self) -> None:
        while True:
            fut, fn, args, kwargs = self._jobs.get()
            if not fut.set_running_or_notify_cancel():
                continue
            try:
                fut.set_result(fn(*args, **kwargs))
            except BaseException as e:  # handed to the caller, who raises it
                fut.set_exception(e)

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._jobs.put((fut, fn, args, kwargs))
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """The thread serves the whole process; it is never shut down."""


@functools.cache
def executor() -> TorchThread:
    """The process's torch thread, started on first use; it lives as long as the process."""
    return TorchThread()


def on_torch_thread() -> bool:
    return executor.cache_info().currsize > 0 and threading.get_ident() == executor().ident


def run(fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """``fn(*args, **kwargs)`` on the torch thread; its exception is raised here."""
    if on_torch_thread():
        return fn(*args, **kwargs)
    return executor().submit(fn, *args, **kwargs).result()
