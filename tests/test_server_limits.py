"""The server's bounds on what one client can make it do (issue 28): validation errors that
stay small whatever the body holds, the time a request may wait for a worker, and the
connection's read deadlines and cap (:mod:`clipfields.server._protocol`), in-process (fast).
The same against a real ``clipfields serve`` process: tests/reliability/test_rel_server.py
and test_rel_slow_clients.py."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from clipfields.server import MAX_ERRORS_REPORTED, create_app
from clipfields.server._decode import _validation_detail
from test_server import fast_memory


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
