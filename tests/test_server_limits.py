"""The server's bounds on what one client can make it do (issue 28): validation errors that
stay small whatever the body holds, the time a request may wait for a worker, and the
connection's read deadlines and cap (:mod:`clipfields.server._protocol`), in-process (fast).
The same against a real ``clipfields serve`` process: tests/reliability/test_rel_server.py
and test_rel_slow_clients.py."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from clipfields.errors import ClipFieldsError
from clipfields.server import (
    MAX_ERRORS_REPORTED,
    ConnectionLimits,
    ServerThread,
    bind_socket,
    create_app,
)
from clipfields.server._decode import _validation_detail
from test_server import _health, fast_memory


@pytest.fixture(scope="module")
def client():
    return TestClient(create_app(fast_memory(), run_name="room"))


def unknown_keys_body(n: int, **fields) -> bytes:
    return json.dumps({**fields, **{f"k{i:06d}": i for i in range(n)}}).encode()


@pytest.mark.parametrize("path, fields", [
    ("/query", {"text": "chair"}),
    ("/goto", {"text": "chair"}),
    ("/viewer/scores", {"text": "chair"}),
    ("/segment", {"depth": [[2.0]], "pose": [[1, 0, 0, 0]] * 4, "intrinsics": [[1, 0, 0]] * 3}),
])  # fmt: skip
def test_unknown_keys_are_one_small_error(client, path, fields):
    body = unknown_keys_body(20_000, **fields)
    r = client.post(path, content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text[:300]
    assert len(r.content) < 2000, len(r.content)
    detail = r.json()["detail"]
    assert "unknown fields 'k000000', 'k000001'" in detail and "and 19995 more" in detail
    # a single unknown field is named, and so are the fields the request takes
    r = client.post(path, json={**fields, "colour": "red"})
    assert r.status_code == 422 and "'colour'" in r.json()["detail"], r.text
    assert "it takes" in r.json()["detail"]


def test_a_megabyte_key_is_named_short(client):
    r = client.post("/query", json={"text": "chair", "x" * 1_000_000: 1})
    assert r.status_code == 422 and len(r.content) < 1000 and "xxx..." in r.text


def test_validation_detail_is_capped():
    errors = [{"loc": ("body", f"f{i}"), "msg": "bad " + "y" * 5000} for i in range(100_000)]
    detail, out = _validation_detail(errors)
    assert len(out) == MAX_ERRORS_REPORTED
    assert detail.endswith(f"and {100_000 - MAX_ERRORS_REPORTED} more errors")
    assert len(detail) < 10_000 and all(len(e["msg"]) <= 300 for e in out)
    assert out[0]["loc"] == "f0" and out[0]["msg"].startswith("bad yyy")
    # a few errors are all reported, unchanged
    detail, out = _validation_detail([{"loc": ("body", "text"), "msg": "too short"}])
    assert detail == "invalid request: text: too short" and out == [
        {"loc": "text", "msg": "too short"}
    ]


def test_many_bad_form_fields_are_capped(client):
    """A multipart JSON field with thousands of bad values: one capped message."""
    pose = json.dumps([["a"] * 4] * 4)
    r = client.post("/segment/upload", files={"depth": ("d.png", b"x", "image/png")},
                    data={"pose": pose, "intrinsics": json.dumps([[1, 0, 0]] * 3)})  # fmt: skip
    assert r.status_code == 422 and r.json()["detail"].startswith("pose: "), r.text
    assert len(r.content) < 10_000


# --------------------------------------------------------------------------- waiting, reading


def test_time_waiting_for_a_worker_is_bounded():
    """One worker held by a query; the next waits at most ``queue_timeout``: 503, and the
    server goes on once the worker is free."""
    m = fast_memory()
    m.gate = threading.Event()
    app = create_app(m, workers=1, queue_timeout=0.5)
    with ServerThread(app, bind_socket("127.0.0.1", 0)) as srv:
        first: list = []
        t = threading.Thread(
            target=lambda: first.append(
                httpx.post(srv.url + "query", json={"text": "chair"}, timeout=30).status_code
            )
        )
        t.start()
        for _ in range(200):
            if _health(srv.url)["light"]["running"] == 1:
                break
            time.sleep(0.02)
        r = httpx.post(srv.url + "query", json={"text": "lamp"}, timeout=30)
        assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
        assert "limit of 0.5 s" in r.json()["detail"] and "queue_timeout" in r.json()["detail"]
        m.gate.set()
        t.join(30)
        assert first == [200]
        h = _health(srv.url)["light"]
        assert h["queue_timed_out"] == 1 and h["running"] == 0 and h["queued"] == 0, h
        assert httpx.post(srv.url + "query", json={"text": "lamp"}).status_code == 200


LIMITS = ConnectionLimits(header_timeout=0.5, body_timeout=0.5, keep_alive_timeout=5,
                          max_connections=4)  # fmt: skip


class _Errors(logging.Handler):
    def __init__(self):
        super().__init__(logging.ERROR)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())


@pytest.fixture(scope="module")
def guarded():
    """A server with 0.5 s read deadlines and a cap of 4 connections; no error is logged."""
    app = create_app(fast_memory(), token="t0ken")
    errors = _Errors()
    logging.getLogger("uvicorn.error").addHandler(errors)
    try:
        with ServerThread(app, bind_socket("127.0.0.1", 0), connections=LIMITS) as srv:
            yield srv
    finally:
        logging.getLogger("uvicorn.error").removeHandler(errors)
    assert errors.lines == []  # e.g. "Exception in ASGI application" for a stalled body


def _raw(srv, data: bytes, wait: float = 10.0) -> tuple[bytes, float]:
    """Send ``data`` on a new connection, then read until the server closes it: (what it
    answered, seconds until it closed)."""
    host, port = srv.sock.getsockname()[:2]
    with socket.create_connection((host, port), timeout=wait) as s:
        t0 = time.monotonic()
        if data:
            s.sendall(data)
        got = b""
        while chunk := s.recv(65536):
            got += chunk
        return got, time.monotonic() - t0


@pytest.mark.parametrize("name, data, status", [
    ("nothing sent", b"", b"408"),
    ("headers never finish", b"POST /query HTTP/1.1\r\nhost: x\r\nauthorization: Bea", b"408"),
    ("body stalls after the token", b"POST /query HTTP/1.1\r\nhost: x\r\nauthorization: Bearer "
     b"t0ken\r\ncontent-type: application/json\r\ncontent-length: 100\r\n\r\n{\"te", b"408"),
    ("body stalls without the token", b"POST /query HTTP/1.1\r\nhost: x\r\ncontent-length: "
     b"100\r\n\r\n{", b"401"),
])  # fmt: skip
def test_stalled_requests_are_closed_within_their_timeout(guarded, name, data, status):
    got, seconds = _raw(guarded, data)
    assert got.startswith(b"HTTP/1.1 " + status), (name, got[:200])
    assert 0.4 < seconds < 5, (name, seconds)  # its 0.5 s timeout (+ the loop's slack)
    assert httpx.get(guarded.url + "health", timeout=10).status_code == 200


def test_connections_over_the_cap_get_503_and_the_open_ones_go_on(guarded):
    host, port = guarded.sock.getsockname()[:2]
    with httpx.Client(base_url=guarded.url, timeout=10,
                      headers={"Authorization": "Bearer t0ken"}) as kept:  # fmt: skip
        assert kept.get("health").status_code == 200  # one connection open, kept alive
        idle = [socket.create_connection((host, port)) for _ in range(3)]  # 4 open: the cap
        try:
            time.sleep(0.1)
            r = httpx.get(guarded.url + "health", timeout=10)  # a fifth: refused
            assert r.status_code == 503 and r.headers["retry-after"] == "1", r.text
            assert "max_connections" in r.json()["detail"]
            # the connection opened before goes on being served
            assert kept.post("query", json={"text": "chair"}).status_code == 200
        finally:
            for s in idle:
                s.close()
        time.sleep(0.2)
        assert httpx.get(guarded.url + "health", timeout=10).status_code == 200


def test_connection_limits_check_names_the_field():
    with pytest.raises(ClipFieldsError, match=r"ConnectionLimits.header_timeout"):
        ConnectionLimits(header_timeout=0).check()
    with pytest.raises(ClipFieldsError, match=r"ConnectionLimits.max_connections"):
        ConnectionLimits(max_connections=0).check()
    with pytest.raises(ClipFieldsError, match=r"ConnectionLimits.body_timeout"):
        ConnectionLimits(body_timeout=float("nan")).check()
