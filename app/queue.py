"""A bounded inference queue: a thread pool that refuses work beyond `threads + queue_size`."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")


class QueueFull(Exception):
    """Raised by `submit` when every thread is busy and `queue_size` requests already wait."""


class InferenceQueue:
    """Admission control in front of a ThreadPoolExecutor, so the event loop never computes."""

    def __init__(self, threads: int, queue_size: int) -> None:
        self.threads = threads
        self.capacity = threads + queue_size
        self._executor = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="unitt-infer")
        self._lock = threading.Lock()
        self._admitted = 0
        self._running = 0

    @property
    def running(self) -> int:
        return self._running

    @property
    def waiting(self) -> int:
        return max(self._admitted - self._running, 0)

    def submit(self, fn: Callable[[], T]) -> Future[T]:
        with self._lock:
            if self._admitted >= self.capacity:
                raise QueueFull
            self._admitted += 1

        def job() -> T:
            with self._lock:
                self._running += 1
            try:
                return fn()
            finally:
                with self._lock:
                    self._running -= 1

        try:
            future = self._executor.submit(job)
        except RuntimeError:  # executor shut down
            self._release(None)
            raise QueueFull from None
        # Released on completion AND on cancellation (a client that went away while queued).
        future.add_done_callback(self._release)
        return future

    def _release(self, _: object) -> None:
        with self._lock:
            self._admitted -= 1

    async def run(self, fn: Callable[[], T]) -> T:
        return await asyncio.wrap_future(self.submit(fn))

    def shutdown(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
