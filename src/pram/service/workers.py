"""A fixed set of worker threads behind a bounded queue: the service's only place that localizes.

The event loop never runs a localization; it hands a job to the pool and awaits its future. When
every worker is busy and `queue_size` jobs are waiting, `submit` refuses at once (the caller answers
503), so memory is bounded by workers + queue_size requests, never by the offered load.
"""
from __future__ import annotations

import asyncio
import logging
import os
import queue
import threading
import time
from typing import Any, Callable

logger = logging.getLogger("pram")


class Overloaded(Exception):
    """Every worker is busy and the queue is full."""


class ShuttingDown(Exception):
    """The pool takes no new work."""


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def default_workers() -> int:
    return max(1, min(2, available_cores()))


def torch_threads_per_worker(setting: int, workers: int) -> int:
    """ServeConfig.torch_threads: a positive value as is; 0: the cores shared out between the workers,
    max(1, cores // workers), so that workers localizing at once do not fight over the cores."""
    if setting < 0:
        raise ValueError("torch_threads must be >= 0")
    return int(setting) if setting > 0 else max(1, available_cores() // max(1, int(workers)))


class WorkerPool:
    def __init__(self, num_workers: int, queue_size: int, name: str = "pram-worker",
                 initializer: Callable[[], Any] | None = None):
        """initializer: run once on each worker thread before its first job (e.g. its torch threads)."""
        if num_workers < 1:
            raise ValueError("at least one worker")
        if queue_size < 0:
            raise ValueError("queue_size must be >= 0")
        self.num_workers = num_workers
        self.queue_size = queue_size
        # queue.Queue(0) would be unbounded: with no waiting room the check is done by `capacity`
        self._queue: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._pending = 0  # queued + running
        self._running = 0
        self._closed = False
        self._mean_s = 0.0  # moving average of a job's run time, for Retry-After
        self._initializer = initializer
        self._threads = [threading.Thread(target=self._work, name=f"{name}-{i}", daemon=True)
                         for i in range(num_workers)]
        for t in self._threads:
            t.start()

    @property
    def capacity(self) -> int:
        return self.num_workers + self.queue_size

    @property
    def depth(self) -> int:
        """Jobs waiting for a worker."""
        with self._lock:
            return self._pending - self._running

    @property
    def running(self) -> int:
        with self._lock:
            return self._running

    def retry_after_s(self) -> int:
        """Seconds until the queue has likely drained by one slot's worth: at least 1."""
        with self._lock:
            waiting = self._pending
        est = self._mean_s * max(waiting, 1) / self.num_workers
        return int(min(30, max(1, round(est + 0.5))))

    def submit(self, fn: Callable[..., Any], *args: Any) -> asyncio.Future:
        """Run fn(*args) on a worker; the returned future (of the running loop) gets its result or
        exception. Raises Overloaded or ShuttingDown at once instead of waiting."""
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        with self._lock:
            if self._closed:
                raise ShuttingDown()
            if self._pending >= self.capacity:
                raise Overloaded()
            self._pending += 1
        self._queue.put((fn, args, fut, loop, time.perf_counter()))
        return fut

    def _work(self) -> None:
        if self._initializer is not None:
            try:
                self._initializer()
            except Exception:  # noqa: BLE001 - a worker without its setup still serves
                logger.exception("worker initializer failed")
        while True:
            item = self._queue.get()
            if item is None:
                return
            fn, args, fut, loop, t_queued = item
            with self._lock:
                self._running += 1
            t0 = time.perf_counter()
            try:
                result, error = fn(*args), None
            except BaseException as e:  # noqa: BLE001 - handed to the awaiting request
                result, error = None, e
            dt = time.perf_counter() - t0
            with self._lock:
                self._running -= 1
                self._pending -= 1
                self._mean_s = dt if self._mean_s == 0 else 0.8 * self._mean_s + 0.2 * dt
            try:
                loop.call_soon_threadsafe(_settle, fut, result, error, (t0 - t_queued) * 1000)
            except RuntimeError:  # the loop is closed: nobody waits for this answer any more
                pass

    def close(self, timeout: float | None = None) -> None:
        """Refuse new jobs, let the queued and running ones finish, stop the threads."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for _ in self._threads:
            self._queue.put(None)
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
        alive = sum(t.is_alive() for t in self._threads)
        if alive:
            logger.warning("%d worker(s) still busy after %.0f s at shutdown", alive, timeout or 0)


def _settle(fut: asyncio.Future, result: Any, error: BaseException | None, queue_ms: float) -> None:
    if fut.done():  # the request was cancelled (client gone)
        return
    if error is not None:
        fut.set_exception(error)
    else:
        fut.set_result((result, queue_ms))
