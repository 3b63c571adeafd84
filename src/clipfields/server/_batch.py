"""Concurrent text queries answered together: :class:`QueryBatcher`.

Each ``/query`` request joins a list of waiting queries; a batch takes every query waiting
(up to ``max_batch``) into one worker call of the light pool, which scores all its semantic
texts in one pass over the feature store (:meth:`~clipfields.memory.Memory.query_many`) and
turns each result into JSON there, off the event loop. Under load, 50 concurrent clients make
a handful of batches instead of 50 thread hand-offs, and they wait in one list whose bound
(``max_waiting``) answers 429 past it, as a pool's queue does.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from fastapi import HTTPException

from clipfields.server._pools import WorkPool

#: Most queries one batch answers (one worker call).
MAX_BATCH = 64


class QueryBatcher:
    """Answer queries in batches on ``pool``.

    Args:
        pool: the worker pool the batches run on (at most ``pool.threads`` at once).
        answer: ``answer(key, texts) -> list`` (one JSON-ready answer per text, in order): the
            queries of one ``key`` (mode, top k) at once. An error it raises (a
            :class:`~clipfields.errors.ClipFieldsError`, or any other) sends the batch's queries
            of that key one by one, so each gets its own answer or error.
        max_waiting: queries that may wait for a batch; more get 429.
        timeout: seconds of work a batch may take (the pool's time limit), or None.
        max_batch: most queries in one batch.
    """

    def __init__(self, pool: WorkPool, answer: Callable, *, max_waiting: int,
                 timeout: float | None, max_batch: int = MAX_BATCH):  # fmt: skip
        self.pool = pool
        self.answer = answer
        self.max_waiting = int(max_waiting)
        self.timeout = timeout
        self.max_batch = int(max_batch)
        self._waiting: list[tuple[tuple, str, asyncio.Future]] = []
        self._running = 0
        # The drain loops running now: asyncio keeps only a weak reference to a task, so one
        # nobody holds may be garbage-collected while it runs.
        self._tasks: set[asyncio.Task] = set()
        self.stats = {"batches": 0, "queries": 0, "largest": 0, "refused_busy": 0}

    def snapshot(self) -> dict:
        """``/health``'s view: queries waiting, batches running, counts so far."""
        return {"waiting": len(self._waiting), "running": self._running,
                "max_waiting": self.max_waiting, "max_batch": self.max_batch, **self.stats}  # fmt: skip

    async def submit(self, key: tuple, text: str):
        """The answer to ``text`` under ``key`` (awaits its batch).

        Raises:
            HTTPException: 429 when ``max_waiting`` queries already wait; what the batch's
                pool call raised (503 past the time limit).
            ClipFieldsError: the query's own error.
        """
        if len(self._waiting) >= self.max_waiting:
            self.stats["refused_busy"] += 1
            raise HTTPException(
                429,
                f"server busy: {len(self._waiting)} queries are already waiting (the limit); "
                "retry later",
                headers={"Retry-After": "1"},
            )
        fut = asyncio.get_running_loop().create_future()
        self._waiting.append((key, text, fut))
        if self._running < self.pool.threads:
            self._running += 1
            task = asyncio.ensure_future(self._drain())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        return await fut

    async def _drain(self) -> None:
        """Run batches while queries wait (one of at most ``pool.threads`` such loops)."""
        try:
            while self._waiting:
                batch = self._waiting[: self.max_batch]
                del self._waiting[: self.max_batch]
                self.stats["batches"] += 1
                self.stats["queries"] += len(batch)
                self.stats["largest"] = max(self.stats["largest"], len(batch))
                try:
                    got = await self.pool.run(None, lambda b=batch: self._work(b), self.timeout)
                except BaseException as e:  # the pool's 503 / 429, or cancellation
                    for _, _, fut in batch:
                        if not fut.done():
                            fut.set_exception(e)
                    if not isinstance(e, Exception):
                        raise
                    continue
                for (_, _, fut), (ok, value) in zip(batch, got, strict=True):
                    if fut.done():  # (its client may have gone)
                        continue
                    if ok:
                        fut.set_result(value)
                    else:
                        fut.set_exception(value)
        finally:
            self._running -= 1

    def _work(self, batch) -> list[tuple[bool, object]]:
        """In a worker thread: ``(ok, answer or error)`` for each query of ``batch``."""
        groups: dict[tuple, list[int]] = {}
        for i, (key, _, _) in enumerate(batch):
            groups.setdefault(key, []).append(i)
        out: list = [None] * len(batch)
        for key, idx in groups.items():
            texts = [batch[i][1] for i in idx]
            try:
                for i, a in zip(idx, self.answer(key, texts), strict=True):
                    out[i] = (True, a)
            except Exception:  # one bad query (a user error, or a bug): each on its own
                for i, t in zip(idx, texts, strict=True):
                    try:
                        out[i] = (True, self.answer(key, [t])[0])
                    except Exception as e:  # noqa: BLE001 - that query's own answer (422/500)
                        out[i] = (False, e)
        return out
