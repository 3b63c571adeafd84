"""The server's query batches (``clipfields.server._batch``), the memory's ``query_many`` they
call, and the listening socket's TCP_NODELAY."""

from __future__ import annotations

import asyncio
import socket
import threading

import numpy as np
import pytest
from fastapi import HTTPException

from clipfields.errors import ClipFieldsError
from clipfields.server import bind_socket
from clipfields.server._batch import QueryBatcher
from clipfields.server._pools import WorkPool
from test_server import fast_memory, same_answer


def _batcher(answer, max_waiting=8, threads=1, max_batch=64):
    return QueryBatcher(WorkPool("light", threads, 4), answer, max_waiting=max_waiting,
                        timeout=None, max_batch=max_batch)  # fmt: skip


def test_a_bad_query_in_a_batch_gets_its_own_error_and_the_others_their_answers():
    """A user error (422) or a bug (500) in one query of a batch is that query's alone."""
    calls = []

    def answer(key, texts):
        calls.append(list(texts))
        if "bad" in texts:
            raise ClipFieldsError("cannot answer 'bad'")
        if "boom" in texts:
            raise RuntimeError("a bug answering 'boom'")
        return [f"{key[0]}:{t}" for t in texts]

    async def main():
        b = _batcher(answer)
        asked = ("a", "bad", "c", "boom")
        got = await asyncio.gather(*(b.submit(("semantic", 5), t) for t in asked),
                                   return_exceptions=True)  # fmt: skip
        return got, b.snapshot()

    got, snap = asyncio.run(main())
    assert got[0] == "semantic:a" and got[2] == "semantic:c"
    assert isinstance(got[1], ClipFieldsError) and "bad" in str(got[1])
    assert isinstance(got[3], RuntimeError) and "boom" in str(got[3])
    assert calls[0] == ["a", "bad", "c", "boom"]  # one batch, then each on its own
    assert sorted(map(tuple, calls[1:])) == [("a",), ("bad",), ("boom",), ("c",)]
    assert snap["batches"] == 1 and snap["queries"] == 4 and snap["waiting"] == 0


def test_queries_of_different_options_are_answered_apart_in_one_batch():
    calls = []

    def answer(key, texts):
        calls.append((key, list(texts)))
        return [(key, t) for t in texts]

    async def main():
        b = _batcher(answer)
        keys = [("semantic", 5), ("semantic", 3), ("semantic", 5)]
        return await asyncio.gather(*(b.submit(k, t) for k, t in zip(keys, "xyz", strict=True)))

    assert asyncio.run(main()) == [(("semantic", 5), "x"), (("semantic", 3), "y"),
                                   (("semantic", 5), "z")]  # fmt: skip
    assert sorted(calls) == [(("semantic", 3), ["y"]), (("semantic", 5), ["x", "z"])]


def _held_answer():
    """``(answer, started, release)``: an ``answer`` that echoes its texts once ``release`` is
    set, and sets ``started`` when a batch reaches it (so a test can hold the one worker)."""
    release = threading.Event()
    started = threading.Event()

    def answer(key, texts):
        started.set()
        assert release.wait(30)
        return list(texts)

    return answer, started, release


def test_past_max_waiting_a_query_is_refused_with_429_and_the_rest_are_answered():
    answer, started, release = _held_answer()

    async def main():
        b = _batcher(answer, max_waiting=2, max_batch=2)
        first = asyncio.ensure_future(b.submit((), "running"))
        while not started.is_set():  # the first batch holds the one worker
            await asyncio.sleep(0.01)
        waiting = [asyncio.ensure_future(b.submit((), t)) for t in ("w1", "w2")]
        await asyncio.sleep(0)
        with pytest.raises(HTTPException) as e:
            await b.submit((), "one too many")
        release.set()
        return e.value, await first, await asyncio.gather(*waiting), b.snapshot()

    err, first, waiting, snap = asyncio.run(main())
    assert err.status_code == 429 and err.headers["Retry-After"] == "1"
    assert "2 queries are already waiting" in err.detail
    assert first == "running" and waiting == ["w1", "w2"]
    assert snap["refused_busy"] == 1 and snap["batches"] == 2 and snap["largest"] == 2


def test_the_batcher_holds_its_drain_task_while_it_runs_and_lets_go_after():
    """asyncio keeps only weak references to tasks: a drain loop nobody holds could be
    garbage-collected mid-batch, leaving its queries waiting for ever."""
    answer, started, release = _held_answer()

    async def main():
        b = _batcher(answer)
        asked = asyncio.ensure_future(b.submit((), "q"))
        while not started.is_set():
            await asyncio.sleep(0.01)
        held = set(b._tasks)
        release.set()
        got = await asked
        await asyncio.sleep(0)  # the task's done callbacks run
        return held, got, set(b._tasks)

    held, got, after = asyncio.run(main())
    assert len(held) == 1 and got == "q" and after == set()


def test_query_many_answers_each_text_as_query_does():
    mem = fast_memory()
    texts = ["chair", "a table", "lamp", "chair", "something to sit on"]
    many = mem.query_many(texts, top_k=4)
    assert [r.query for r in many] == texts
    for r, t in zip(many, texts, strict=True):
        same_answer(r.to_json(), mem.query(t, top_k=4).to_json())
        assert r.scores.flags.c_contiguous and r.scores.shape == (mem.num_points,)
    # The same text is encoded once; its two columns of the batch's product may still round
    # apart (seen on AVX2: a GEMM's edge columns sum in another order), by an ulp or so.
    np.testing.assert_allclose(many[0].scores, many[3].scores, rtol=0, atol=1e-6)
    with pytest.raises(ClipFieldsError, match="empty"):
        mem.query_many(["chair", "  "])
    assert mem.query_many([]) == []


def test_the_listening_socket_sends_small_writes_at_once():
    """TCP_NODELAY on the listener (accepted connections inherit it): without it, a response
    written as headers then body waits for the client's delayed ACK, ~40 ms a request."""
    sock = bind_socket("127.0.0.1", 0)
    try:
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        client = socket.create_connection(sock.getsockname()[:2])
        conn, _ = sock.accept()
        assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
        conn.close()
        client.close()
    finally:
        sock.close()
