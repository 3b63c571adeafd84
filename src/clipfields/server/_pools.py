"""Bounded CPU work: the worker pools (:class:`WorkPool`, one ``light`` and one ``heavy``),
each request's time limit and abandonment (:class:`_Work`, :func:`checkpoint`,
:class:`RequestAbandoned`), the field wrapper that checks between network chunks
(:class:`CheckedField`), giving freed heap back to the OS (:func:`_malloc_trim`) and the
worker and torch thread counts (:func:`default_workers`, :func:`configure_torch_threads`)."""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable

import anyio
from fastapi import HTTPException, Request

log = logging.getLogger("clipfields.server")


def configure_torch_threads(workers: int) -> int:
    """Give each of ``workers`` concurrent worker threads ``cores // workers`` torch threads.

    Returns the per-call intra-op thread count set (at least 1).
    """
    import torch

    cores = os.cpu_count() or 1
    n = max(1, cores // max(1, workers))
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or inter-op work already started: keep it
        pass
    return n


def default_workers() -> int:
    """Worker threads for CPU work: the number of cores, between 1 and 8."""
    return max(1, min(8, os.cpu_count() or 1))


class RequestAbandoned(Exception):
    """Raised inside a worker thread at a :func:`checkpoint` when its request was given up:
    ``reason`` is ``"disconnected"`` (the client went away) or ``"timeout"``."""

    def __init__(self, reason: str, limit: float | None = None):
        super().__init__(reason)
        self.reason, self.limit = reason, limit


class _Work:
    """One request's unit of CPU work: its time limit (counted from when a worker starts it)
    and whether it was abandoned."""

    def __init__(self, timeout: float | None):
        self.timeout = timeout
        self.deadline = math.inf
        self.started = False
        self.reason: str | None = None

    def start(self) -> None:
        self.started = True
        if self.timeout is not None:
            self.deadline = time.monotonic() + self.timeout

    def check(self) -> None:
        if self.reason is None and time.monotonic() > self.deadline:
            self.reason = "timeout"
        if self.reason is not None:
            raise RequestAbandoned(self.reason, self.timeout)


_current = threading.local()


def checkpoint() -> None:
    """In a server worker thread: raise :class:`RequestAbandoned` if the request being worked
    on was abandoned (client gone, time limit passed). A no-op anywhere else."""
    work = getattr(_current, "work", None)
    if work is not None:
        work.check()


class CheckedField:
    """Wraps a memory's field so every forward pass (one chunk of at most ``chunk`` points in
    :meth:`~clipfields.memory.Memory.segment`) first calls :func:`checkpoint`: a view far from
    the scene cloud, whose every pixel needs the network, stops within one chunk of being
    abandoned. Everything else is the field's own."""

    def __init__(self, field):
        self._field = field

    def __call__(self, *args, **kwargs):
        checkpoint()
        return self._field(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._field, name)


def _malloc_trim() -> None:
    """Give freed heap memory back to the OS (glibc ``malloc_trim``; a no-op elsewhere): the
    big transient arrays of an image request otherwise stay in the process's RSS."""
    fn = _LIBC_TRIM[0]
    if fn is None:
        try:
            import ctypes

            fn = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            fn = False
        _LIBC_TRIM[0] = fn
    if fn:
        fn(0)


_LIBC_TRIM: list = [None]


class WorkPool:
    """``threads`` worker threads for one kind of request, with at most ``max_queued``
    requests waiting for one (more get 429 at once, with ``Retry-After``).

    The server has two: ``light`` (text queries, goals, viewer scores: work bounded by the
    scene) and ``heavy`` (image decoding and segmentation: work grows with the upload), so
    uploads can never take the threads small queries need; ``/health`` runs on the event loop
    and needs neither.
    """

    def __init__(self, name: str, threads: int, max_queued: int, trim: str | None = None,
                 queue_timeout: float | None = None):  # fmt: skip
        """``trim``: when freed heap goes back to the OS (:func:`_malloc_trim`): ``"each"``
        after every request (uploads: big transient arrays), ``"idle"`` when the pool's last
        running request ends (small requests: no cost under load, a steady RSS after it),
        None never. ``queue_timeout``: seconds a request may wait for a worker before it is
        refused with 503 (None: no limit)."""
        if trim not in (None, "each", "idle"):
            raise ValueError(f"WorkPool trim must be None, 'each' or 'idle', got {trim!r}")
        self.name = name
        self.threads = int(threads)
        self.max_queued = int(max_queued)
        self.limiter = anyio.CapacityLimiter(self.threads)
        self.trim = trim
        self.queue_timeout = queue_timeout
        self._active = 0
        self._active_lock = threading.Lock()
        self.stats = {"done": 0, "abandoned": 0, "timed_out": 0, "refused_busy": 0,
                      "queue_timed_out": 0}  # fmt: skip

    def snapshot(self) -> dict:
        st = self.limiter.statistics()
        return {
            "threads": self.threads,
            "running": st.borrowed_tokens,
            "queued": st.tasks_waiting,
            "max_queued": self.max_queued,
            **self.stats,
        }

    async def run(self, request: Request | None, fn: Callable, timeout: float | None,
                  poll: float = 0.1):  # fmt: skip
        """``fn()`` in a worker thread (under ``torch.inference_mode``), abandoned when the
        client disconnects (polled every ``poll`` s) or after ``timeout`` s of work.

        Raises:
            HTTPException: 429 when the queue is full; 503 when the time limit passed.
            RequestAbandoned: the client disconnected (nobody is left to answer).
        """
        st = self.limiter.statistics()
        if st.borrowed_tokens >= st.total_tokens and st.tasks_waiting >= self.max_queued:
            self.stats["refused_busy"] += 1
            raise HTTPException(
                429,
                f"server busy: {st.tasks_waiting} {self.name} requests are already waiting "
                f"(the limit); retry later",
                headers={"Retry-After": "1"},
            )
        work = _Work(timeout)

        def call():
            import torch

            work.start()
            _current.work = work
            with self._active_lock:
                self._active += 1
            try:
                work.check()
                with torch.inference_mode():
                    return fn()
            finally:
                _current.work = None
                with self._active_lock:
                    self._active -= 1
                    idle = self._active == 0
                if self.trim == "each" or (self.trim == "idle" and idle):
                    _malloc_trim()

        outcome: dict = {}

        queued_until = math.inf if self.queue_timeout is None else (
            time.monotonic() + self.queue_timeout)  # fmt: skip

        async def watch(scope):
            while request is not None or not math.isinf(queued_until):
                await anyio.sleep(poll if request is not None
                                  else max(0.0, queued_until - time.monotonic()))  # fmt: skip
                if not work.started and time.monotonic() > queued_until:
                    work.reason = work.reason or "queued"  # a thread that starts it now stops
                    scope.cancel()
                    return
                if request is not None and await request.is_disconnected():
                    work.reason = work.reason or "disconnected"
                    if not work.started:  # still queued: stop waiting now
                        scope.cancel()
                    return
                if work.started and request is None:
                    return

        async with anyio.create_task_group() as tg:
            tg.start_soon(watch, tg.cancel_scope)
            try:
                outcome["value"] = await anyio.to_thread.run_sync(call, limiter=self.limiter)
            except Exception as e:  # noqa: BLE001 - re-raised below, outside the task group
                outcome["error"] = e
            tg.cancel_scope.cancel()
        err = outcome.get("error")
        if "value" not in outcome and err is None:  # cancelled while queued
            err = RequestAbandoned(work.reason or "disconnected")
        if isinstance(err, RequestAbandoned) and err.reason == "queued":
            self.stats["queue_timed_out"] += 1
            raise HTTPException(
                503,
                f"server busy: the request waited more than the limit of "
                f"{self.queue_timeout:g} s for a {self.name} worker (the server's "
                "queue_timeout); retry later",
                headers={"Retry-After": "1"},
            ) from err
        if isinstance(err, RequestAbandoned):
            if err.reason == "timeout":
                self.stats["timed_out"] += 1
                raise HTTPException(
                    503,
                    f"the request needed more than the limit of {timeout:g} s of work "
                    "(the server's request_timeout); send a smaller image, or one closer to the "
                    "scene",
                ) from err
            self.stats["abandoned"] += 1
            log.info("%s request abandoned: the client disconnected", self.name)
            raise err
        if err is not None:
            raise err
        self.stats["done"] += 1
        return outcome["value"]
