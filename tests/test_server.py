"""The HTTP query server (:mod:`clipfields.server`).

Two layers:

- contract tests against a small in-process fake memory (same methods as
  :class:`clipfields.memory.Memory`): auth, limits, validation, error mapping, the viewer's
  binary endpoints, path traversal;
- the end-to-end test: a real run (tiny synthetic scene, real MiniLM text embeddings, a few
  training steps on a small grid), served by uvicorn on a free loopback port and queried with
  httpx; every answer must equal the Python API's on the same run.
"""

from __future__ import annotations

import hashlib
import io
import json
import threading
import time

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from benchmarks.server_load import (
    DEMO_VOCABULARY,
    ServerProcess,
    synthetic_scene,
)
from clipfields.errors import ClipFieldsError
from clipfields.memory import Memory
from clipfields.server import (
    MAX_TOP_K,
    ServerThread,
    bind_socket,
    create_app,
)
from clipfields.viewer import DEFAULT_MAX_POINTS, decode_points, decode_scores, subsample_indices

# --------------------------------------------------------------------------- a fast memory
# The real Memory class over the synthetic room, with a hashing text encoder instead of a model,
# so the contract tests run in milliseconds and still go through Memory's own code.


class HashTextEncoder:
    """Deterministic bag-of-words embedding (no model): each word hashes to a random unit
    vector; a text is the normalised sum of its words'."""

    dim = 32

    def _word(self, w: str) -> np.ndarray:
        seed = int.from_bytes(hashlib.sha256(w.encode("utf-8", "surrogatepass")).digest()[:8])
        return np.random.default_rng(seed).normal(size=self.dim)

    def encode(self, texts):
        out = np.stack([sum(self._word(w) for w in (t.lower().split() or [""])) for t in texts])
        return (out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)

    encode_text = encode

    def encode_images(self, images):
        return self.encode([f"image {np.asarray(i).mean():.0f}" for i in images])

    def info(self):
        return {"name": "hash-words", "dim": self.dim}


class InstrumentedMemory(Memory):
    """Counts how many calls answer queries at once (``query`` and ``query_many``, which the
    server's batches call); ``barrier`` makes those calls wait for each other; ``gate`` (an
    Event) holds them until set; the query "explode" raises a user error."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.active = self.max_active = 0
        self._lock = threading.Lock()
        self.barrier = None
        self.gate = None
        self.batches: list[list[str]] = []

    def _answering(self, texts, answer):
        with self._lock:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        try:
            if self.gate is not None:
                assert self.gate.wait(timeout=30)
            if self.barrier is not None:
                self.barrier.wait(timeout=10)
            if "explode" in texts:
                raise ClipFieldsError("cannot answer 'explode': a user error")
            return answer()
        finally:
            with self._lock:
                self.active -= 1

    def query(self, text, *a, **kw):
        return self._answering(
            [text], lambda: super(InstrumentedMemory, self).query(text, *a, **kw)
        )

    def query_many(self, texts, *a, **kw):
        self.batches.append(list(texts))
        return self._answering(
            list(texts), lambda: super(InstrumentedMemory, self).query_many(texts, *a, **kw)
        )


def fast_memory(visual=False, seed=0) -> InstrumentedMemory:
    """A Memory over the synthetic room whose point features are their label's embedding."""
    xyz, rgb, lab = synthetic_scene(seed, step=0.08)
    enc = HashTextEncoder()
    E = enc.encode(DEMO_VOCABULARY)
    noise = np.random.default_rng(seed).normal(0, 0.05, (len(xyz), enc.dim))
    feats = {"semantic": E[lab] + noise}
    if visual:
        feats["visual"] = E[lab] + noise
    return InstrumentedMemory(
        xyz,
        rgb,
        feats,
        DEMO_VOCABULARY,
        E,
        text_encoder=enc,
        clip_encoder=enc if visual else None,
        clip_reason=None if visual else "no CLIP weights",
        config={"encoders": {"text": enc.info(), "clip": enc.info() if visual else None}},
    )


@pytest.fixture(scope="module")
def mem():
    return fast_memory()


@pytest.fixture(scope="module")
def client(mem):
    return TestClient(create_app(mem, run_name="room"))


def _client(memory=None, **kw):
    return TestClient(create_app(memory if memory is not None else fast_memory(), **kw))


# Camera 2 m above the floor looking straight down (OpenCV axes: x right, y down, z forward).
POSE = [[1.0, 0, 0, 0.2], [0, -1.0, 0, 0.3], [0, 0, -1.0, 2.0], [0, 0, 0, 1.0]]
K = [[100.0, 0, 15.5], [0, 100.0, 11.5], [0, 0, 1]]


def _png16(depth_mm: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(depth_mm.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


# --------------------------------------------------------------------------- contract tests


def test_health_info_and_query(mem, client):
    health = client.get("/health").json()
    assert health["status"] == "ok" and set(health["pools"]) == {"light", "heavy"}
    info = client.get("/info").json()
    assert info["vocabulary"] == DEMO_VOCABULARY
    assert info["point_count"] == mem.num_points and info["run"] == "room"
    assert info["modes"] == ["semantic"] and info["visual"] is False
    assert info["visual_disabled_reason"] == "no CLIP weights"
    assert "run_dir" not in info  # no file system paths leave the server
    np.testing.assert_allclose(info["bounds"], [mem.xyz.min(0), mem.xyz.max(0)], atol=1e-6)
    np.testing.assert_allclose(info["up"], [0, 0, 1], atol=0.05)  # the room is z-up
    r = client.post("/query", json={"text": "chair", "mode": "semantic", "top_k": 3})
    assert r.status_code == 200, r.text
    assert r.json() == mem.query("chair", top_k=3).to_json()
    assert len(r.json()["top_k"]) == 3
    # the answer is on the chair (its features are the chair's embedding)
    _, _, lab = synthetic_scene(0, step=0.08)
    assert lab[r.json()["top_k"][0]["index"]] == DEMO_VOCABULARY.index("chair")
    # leading/trailing whitespace is not part of the query
    assert client.post("/query", json={"text": "  chair "}).json()["query"] == "chair"


@pytest.mark.parametrize(
    "body, fragment",
    [
        ({"text": ""}, "text"),
        ({"text": "   "}, "empty"),
        ({"text": "a\x00b"}, "NUL"),
        ({"text": "x" * 501}, "text"),
        ({"text": "chair", "mode": "smell"}, "mode"),
        ({"text": "chair", "top_k": 0}, "top_k"),
        ({"text": "chair", "top_k": MAX_TOP_K + 1}, "top_k"),
        ({"text": "chair", "top_k": "many"}, "top_k"),
        ({"text": "chair", "colour": "red"}, "colour"),
        ({"text": 5}, "text"),
        ({}, "text"),
        ([1, 2], "invalid request"),
    ],
)
def test_query_validation_is_422_with_a_message(client, body, fragment):
    r = client.post("/query", json=body)
    assert r.status_code == 422
    assert fragment in r.json()["detail"]


@pytest.mark.parametrize(
    "raw, ctype",
    [
        (b"{not json", "application/json"),
        (b"", "application/json"),
        (b'{"text": NaN}', "application/json"),
        (b"\xff\xfe\x00", "application/json"),
        (b"text=chair", "application/x-www-form-urlencoded"),
        (b"[" * 5000 + b"]" * 5000, "application/json"),
    ],
)
def test_malformed_bodies_are_4xx(client, raw, ctype):
    r = client.post("/query", content=raw, headers={"content-type": ctype})
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    assert r.json()["detail"]


def test_user_errors_from_the_memory_are_422(client):
    r = client.post("/query", json={"text": "explode"})
    assert r.status_code == 422
    assert r.json()["detail"] == "cannot answer 'explode': a user error"


def test_visual_modes_need_clip_409(client):
    for mode in ("visual", "both"):
        r = client.post("/query", json={"text": "chair", "mode": mode})
        assert r.status_code == 409 and "CLIP" in r.json()["detail"]
        assert "no CLIP weights" in r.json()["detail"]
        r = client.post("/viewer/scores", json={"text": "chair", "mode": mode})
        assert r.status_code == 409
    png = io.BytesIO()
    Image.new("RGB", (8, 8), (10, 20, 30)).save(png, format="PNG")
    r = client.post("/localize", files={"image": ("a.png", png.getvalue(), "image/png")})
    assert r.status_code == 409 and "CLIP" in r.json()["detail"]


def test_visual_modes_with_clip():
    m = fast_memory(visual=True)
    c = _client(m)
    assert c.get("/info").json()["modes"] == ["semantic", "visual", "both"]
    for mode in ("visual", "both"):
        r = c.post("/query", json={"text": "plant", "mode": mode, "top_k": 2})
        assert r.status_code == 200, r.text
        assert r.json() == m.query("plant", mode=mode, top_k=2).to_json()
    img = np.full((8, 16, 3), 7, np.uint8)
    png = io.BytesIO()
    Image.fromarray(img).convert("RGBA").save(png, format="PNG")  # decoded back to RGB
    r = c.post(
        "/localize", files={"image": ("a.png", png.getvalue(), "image/png")}, data={"top_k": 3}
    )
    assert r.status_code == 200, r.text
    assert r.json() == m.localize(img, top_k=3).to_json()
    r = c.post("/localize", files={"image": ("a.png", b"\x89PNG\r\n\x1a\nrubbish", "image/png")})
    assert r.status_code == 422 and "image" in r.json()["detail"]


def test_token_is_required_by_all_but_health(mem):
    c = _client(mem, token="s3cret")
    assert c.get("/health").status_code == 200
    protected = [
        ("get", "/info", {}),
        ("post", "/query", {"json": {"text": "chair"}}),
        ("post", "/goto", {"json": {"text": "chair"}}),
        ("post", "/segment", {"json": {"depth": [[1.0]], "pose": POSE, "intrinsics": K}}),
        ("post", "/localize", {"files": {"image": ("a.png", b"x", "image/png")}}),
        ("get", "/viewer/points", {}),
        ("post", "/viewer/scores", {"json": {"text": "chair"}}),
    ]
    for method, path, kw in protected:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic s3cret"}):
            r = getattr(c, method)(path, headers=headers, **kw)
            assert r.status_code == 401, (path, headers, r.status_code)
            assert r.headers["www-authenticate"] == "Bearer"
    ok = {"Authorization": "Bearer s3cret"}
    assert c.get("/info", headers=ok).status_code == 200
    assert c.post("/query", json={"text": "chair"}, headers=ok).status_code == 200
    # the viewer page itself holds no run data and loads without the token
    assert c.get("/viewer/").status_code == 200
    with pytest.raises(ClipFieldsError, match="empty"):
        create_app(mem, token="  ")


def test_body_size_limit_413(mem):
    c = _client(mem, max_json_bytes=1000, max_body_bytes=5000)
    r = c.post("/query", json={"text": "x" * 2000})
    assert r.status_code == 413 and "limit of 1000 bytes" in r.json()["detail"]
    # uploads have their own (larger) limit
    form = {"pose": json.dumps(POSE), "intrinsics": json.dumps(K)}
    png = _png16(np.full((24, 32), 2000))
    r = c.post("/segment/upload", files={"depth": ("d.png", png, "image/png")}, data=form)
    assert r.status_code == 200, r.text
    big = png + b"\0" * 6000
    r = c.post("/segment/upload", files={"depth": ("d.png", big, "image/png")}, data=form)
    assert r.status_code == 413 and "limit of 5000 bytes" in r.json()["detail"]

    def chunks():  # no Content-Length: counted while streaming
        for _ in range(10):
            yield b" " * 200

    r = c.post("/query", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert c.post("/query", json={"text": "chair"}).status_code == 200
    r = c.post("/query", content=b"{}", headers={"content-length": "abc"})
    assert r.status_code == 400


def test_goto(mem, client):
    r = client.post("/goto", json={"text": "table"})
    assert r.status_code == 200, r.text
    goal = r.json()
    want = mem.look_at("table")
    np.testing.assert_allclose(goal["position"], want["position"], atol=1e-9)
    np.testing.assert_allclose(goal["target"], want["target"], atol=1e-9)
    r = client.post("/goto", json={"xyz": [1.0, 0.8, 0.8], "up": [0, 0, 1]})
    assert r.status_code == 200, r.text
    assert r.json()["target"] == [1.0, 0.8, 0.8]
    for bad in ({}, {"text": "a", "xyz": [0, 0, 0]}, {"xyz": [0, 0]}, {"xyz": [0, 0, "x"]}):
        r = client.post("/goto", json=bad)
        assert r.status_code == 422, bad
    # a point with no free floor around it: the planner's user error is a 422 with its message
    r = client.post("/goto", json={"xyz": [50.0, 50.0, 0.5]})
    assert r.status_code == 422 and r.json()["detail"]
    assert client.post("/goto", json={"text": "chair", "mode": "visual"}).status_code == 409


def _segment_body(h=24, w=32, **change):
    return {"depth": np.full((h, w), 2.0).tolist(), "pose": POSE, "intrinsics": K, **change}


def test_segment_json_and_png_agree_with_the_python_api(mem, client):
    depth_mm = np.full((24, 32), 2000, np.uint16)  # the floor, 2 m below the camera
    depth_mm[0, :5] = 0
    r = client.post("/segment", json=_segment_body(depth=(depth_mm / 1000.0).tolist()))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["height"] == 24 and out["width"] == 32 and out["labels"] == DEMO_VOCABULARY
    ids = np.array(out["ids"])
    want = mem.segment(depth_mm / 1000.0, np.array(POSE), np.array(K))
    np.testing.assert_array_equal(ids, want.labels)
    assert (ids[0, :5] == -1).all()
    assert (ids[ids >= 0] == DEMO_VOCABULARY.index("floor")).mean() > 0.9
    r2 = client.post(
        "/segment/upload",
        files={"depth": ("d.png", _png16(depth_mm), "image/png")},
        data={"pose": json.dumps(POSE), "intrinsics": json.dumps(K)},
    )
    assert r2.status_code == 200, r2.text
    assert r2.json() == out
    r3 = client.post("/segment", json=_segment_body(labels=["chair", "floor"]))
    assert r3.status_code == 200 and r3.json()["labels"] == ["chair", "floor"]


@pytest.mark.parametrize(
    "change, fragment",
    [
        ({"depth": [[1.0, 2.0], [1.0]]}, "rectangular"),
        ({"depth": [[-1.0]]}, "depth"),
        ({"depth": []}, "depth"),
        ({"pose": np.diag([2.0, 1, 1, 1]).tolist()}, "not rigid"),
        ({"pose": [[1, 0, 0, 0]] * 3}, "pose"),
        ({"intrinsics": [[0, 0, 15.5], [0, 100, 11.5], [0, 0, 1]]}, "focal"),
        ({"intrinsics": [[100, 0, 99], [0, 100, 11.5], [0, 0, 1]]}, "principal point"),
        ({"labels": []}, "labels"),
        ({"labels": ["  "]}, "empty"),
    ],
)
def test_segment_validation(client, change, fragment):
    r = client.post("/segment", json=_segment_body(**change))
    assert r.status_code == 422, r.text
    assert fragment in r.json()["detail"]


def test_segment_nan_in_json_is_422(client):
    raw = json.dumps({"depth": [[1.0, float("nan")]], "pose": POSE, "intrinsics": K})
    r = client.post("/segment", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and "depth" in r.json()["detail"]


def test_segment_upload_bad_files(mem):
    c = _client(mem, max_pixels=10_000)
    form = {"pose": json.dumps(POSE), "intrinsics": json.dumps(K)}
    good = _png16(np.full((24, 32), 1000))
    rgb = io.BytesIO()
    Image.new("RGB", (32, 24)).save(rgb, format="PNG")
    jpeg = io.BytesIO()
    Image.new("L", (32, 24)).save(jpeg, format="JPEG")
    cases = [
        (b"", "empty", 422),
        (b"not an image at all", "not a PNG/JPEG", 422),
        (good[: len(good) // 2], "truncated", 422),
        (rgb.getvalue(), "16-bit", 422),
        (jpeg.getvalue(), "16-bit PNG", 422),
        (_png16(np.zeros((200, 200))), "pixels", 413),
    ]
    for data, fragment, status in cases:
        r = c.post("/segment/upload", files={"depth": ("d.png", data, "image/png")}, data=form)
        assert r.status_code == status, (fragment, r.text)
        assert fragment in r.json()["detail"], r.text
    for field, value, fragment in [
        ("pose", "[[1,2]", "not valid JSON"),
        ("pose", "[[1,0,0,0]]", "pose"),
        ("intrinsics", '"K"', "intrinsics"),
        ("labels", "[]", "labels"),
        ("labels", '[" "]', "empty"),
    ]:
        r = c.post(
            "/segment/upload",
            files={"depth": ("d.png", good, "image/png")},
            data={**form, field: value},
        )
        assert r.status_code == 422, (field, value, r.text)
        assert fragment in r.json()["detail"]
    r = c.post("/segment/upload", data=form)  # no file at all
    assert r.status_code == 422 and "depth" in r.json()["detail"]


def test_viewer_points_and_scores_are_binary_and_aligned(mem):
    c = _client(mem, max_viewer_points=200)
    xyz, rgb = decode_points(c.get("/viewer/points").content)
    idx = subsample_indices(mem.num_points, 200)
    assert xyz.shape == (200, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(xyz, mem.xyz[idx])
    np.testing.assert_array_equal(rgb, mem.rgb[idx])
    r = c.post("/viewer/scores", json={"text": "table"})
    assert r.headers["content-type"] == "application/octet-stream"
    s = decode_scores(r.content)
    np.testing.assert_allclose(s, mem.query("table").scores[idx], rtol=1e-6)
    assert c.get("/info").json()["viewer_point_count"] == 200


def test_viewer_static_files_and_no_path_escape(client):
    page = client.get("/viewer/")
    assert page.status_code == 200 and "viewer.js" in page.text
    assert client.get("/viewer/static/viewer.js").status_code == 200
    js = client.get("/viewer/static/three.bundle.min.js")
    assert js.status_code == 200 and "MIT" in js.text[:200]
    for path in [
        "/viewer/static/../__init__.py",
        "/viewer/static/%2e%2e/__init__.py",
        "/viewer/static/..%2f..%2fserver.py",
        "/viewer/static/%2e%2e%2f%2e%2e%2f%2e%2e%2fpyproject.toml",
        "/viewer/static//etc/passwd",
        "/viewer/static/....//....//etc/passwd",
        "/viewer/static/%00",
    ]:
        r = client.get(path)
        assert r.status_code == 404, (path, r.status_code)
        assert "import" not in r.text and "root:" not in r.text


def test_openapi_schema_lists_the_endpoints(client):
    schema = client.get("/openapi.json").json()
    paths = schema["paths"]
    for p in ["/health", "/info", "/query", "/goto", "/segment", "/segment/upload", "/localize"]:
        assert p in paths, p
    assert "HTTPBearer" in schema["components"]["securitySchemes"]


def test_queries_run_concurrently_in_worker_threads():
    """A query that arrives while a batch is being answered starts a second batch on the other
    worker thread: two calls must be inside the memory at the same time (a barrier of 2 would
    time out if the server answered them one after another)."""
    m = fast_memory()
    m.barrier = threading.Barrier(2)
    with ServerThread(
        create_app(m, workers=2, batch_queries=True), bind_socket("127.0.0.1", 0)
    ) as srv:
        results = []

        def ask(text):
            results.append(httpx.post(srv.url + "query", json={"text": text}, timeout=30))

        first = threading.Thread(target=ask, args=("chair",))
        first.start()
        for _ in range(200):  # the first batch is inside the memory, at the barrier
            if m.active == 1:
                break
            time.sleep(0.02)
        second = threading.Thread(target=ask, args=("table",))
        second.start()
        for t in (first, second):
            t.join()
    assert [r.status_code for r in results] == [200, 200], [r.text for r in results]
    assert m.max_active == 2 and sorted(map(tuple, m.batches)) == [("chair",), ("table",)]


def test_queries_run_one_by_one_in_worker_threads_by_default():
    """Without ``batch_queries`` (the default), each query is its own worker call: two must be
    inside ``memory.query`` at the same time, and no batch is made."""
    m = fast_memory()
    m.barrier = threading.Barrier(2)
    with ServerThread(create_app(m, workers=2), bind_socket("127.0.0.1", 0)) as srv:
        results = []

        def ask(text):
            results.append(httpx.post(srv.url + "query", json={"text": text}, timeout=30))

        threads = [threading.Thread(target=ask, args=(t,)) for t in ("chair", "table")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert "query_batches" not in httpx.get(srv.url + "health", timeout=10).json()
    assert [r.status_code for r in results] == [200, 200], [r.text for r in results]
    assert m.max_active == 2 and m.batches == []


def test_concurrent_queries_are_answered_in_one_batch_as_one_by_one():
    """Queries that wait while a batch runs are answered together (one call, one pass over the
    store), each with the answer it gets alone."""
    m = fast_memory()
    m.gate = threading.Event()
    texts = ["chair", "table", "lamp", "sofa", "plant", "chair", "a table", "the lamp"]
    app = create_app(m, workers=1, batch_queries=True)
    with ServerThread(app, bind_socket("127.0.0.1", 0)) as srv:
        got = {}

        def ask(i, text):
            got[i] = httpx.post(srv.url + "query", json={"text": text, "top_k": 3}, timeout=60)

        threads = [threading.Thread(target=ask, args=(0, "bed"))]
        threads[0].start()
        for _ in range(200):  # the first batch holds the one worker
            if m.active == 1:
                break
            time.sleep(0.02)
        threads += [threading.Thread(target=ask, args=(i + 1, t)) for i, t in enumerate(texts)]
        for t in threads[1:]:
            t.start()
        for _ in range(200):
            if _health(srv.url, "query_batches")["waiting"] == len(texts):
                break
            time.sleep(0.02)
        m.gate.set()
        for t in threads:
            t.join()
        stats = _health(srv.url, "query_batches")
    m.gate = None
    assert m.batches[0] == ["bed"] and sorted(m.batches[1]) == sorted(texts)  # (arrival order)
    assert len(m.batches) == 2
    assert stats["batches"] == 2 and stats["largest"] == len(texts) and stats["queries"] == 9
    for i, text in enumerate(["bed", *texts]):
        assert got[i].status_code == 200, got[i].text
        same_answer(got[i].json(), m.query(text, top_k=3).to_json())


def same_answer(a: dict, b: dict) -> None:
    """The same answer to a query, up to float rounding of the scores (a batch's product has
    more columns than one query's, so its sums may round in another order)."""
    assert a["query"] == b["query"] and a["found"] == b["found"], (a["query"], b["query"])
    assert [t["index"] for t in a["top_k"]] == [t["index"] for t in b["top_k"]], a["query"]
    assert [o["id"] for o in a["objects"]] == [o["id"] for o in b["objects"]], a["query"]
    np.testing.assert_allclose(a["best"], b["best"], atol=1e-9)
    sa = [a["score"], *(t["score"] for t in a["top_k"]), *(o["query_score"] for o in a["objects"])]
    sb = [b["score"], *(t["score"] for t in b["top_k"]), *(o["query_score"] for o in b["objects"])]
    np.testing.assert_allclose(sa, sb, rtol=1e-5, atol=1e-6)


def test_bind_socket_errors():
    sock = bind_socket("127.0.0.1", 0)
    try:
        port = sock.getsockname()[1]
        with pytest.raises(ClipFieldsError, match="cannot listen"):
            bind_socket("127.0.0.1", port)
    finally:
        sock.close()


# --------------------------------------------------------------------------- end to end, real run

# The tests' demo run (``demo_run_dir``, tests/conftest.py) trains 100 steps: enough for a field
# whose answers vary across the room (at 30 steps half the points scored within 2% of the best
# for "tissue box", too flat a heatmap for the viewer test to tell it from a recolouring); the
# server must reproduce the Python API's answers whatever their quality.


@pytest.fixture(scope="module")
def demo_run(demo_run_dir):
    """A real run (synthetic room, MiniLM labels, small grid), shared by the session's tests."""
    return demo_run_dir


@pytest.mark.slow
def test_end_to_end_served_answers_equal_the_python_api(demo_run):
    """`clipfields serve RUN --port 0` in a subprocess (token from $CLIPFIELDS_TOKEN), queried
    over loopback with httpx; each answer is compared with clipfields.load(RUN)'s."""
    import clipfields

    mem = clipfields.load(demo_run, progress=False)
    token = "e2e-token"
    with ServerProcess(demo_run, env={"CLIPFIELDS_TOKEN": token}) as srv:
        assert srv.url.startswith("http://127.0.0.1:")
        h = {"Authorization": f"Bearer {token}"}
        with httpx.Client(base_url=srv.url, headers=h, timeout=60) as c:
            assert httpx.get(srv.url + "info", timeout=10).status_code == 401
            info = c.get("info").json()
            assert info["vocabulary"] == mem.vocabulary == DEMO_VOCABULARY
            assert info["point_count"] == mem.num_points
            assert info["encoders"]["text"]["name"] == "all-MiniLM-L6-v2"
            assert info["visual"] is False and info["run"] == demo_run.name
            for text in ["tissue box", "chair", "a green plant", "somewhere to sit"]:
                got = c.post("query", json={"text": text, "top_k": 5}).json()
                want = mem.query(text, top_k=5).to_json()
                assert got["query"] == want["query"] and got["mode"] == "semantic"
                np.testing.assert_allclose(got["best"], want["best"], atol=1e-6)
                assert [t["index"] for t in got["top_k"]] == [t["index"] for t in want["top_k"]]
                np.testing.assert_allclose(
                    [t["score"] for t in got["top_k"]], [t["score"] for t in want["top_k"]],
                    atol=1e-5,
                )  # fmt: skip
                np.testing.assert_allclose(got["score"], want["score"], atol=1e-5)
            goal = c.post("goto", json={"text": "tissue box"})
            try:
                want_goal = mem.look_at("tissue box")
            except ClipFieldsError as e:  # no reachable standing place: same error both ways
                assert goal.status_code == 422 and goal.json()["detail"] == str(e)
            else:
                assert goal.status_code == 200, goal.text
                for key in ("position", "target", "camera_position"):
                    np.testing.assert_allclose(goal.json()[key], want_goal[key], atol=1e-6)
            depth = np.full((24, 32), 2.0)
            seg = c.post("segment", json={"depth": depth.tolist(), "pose": POSE, "intrinsics": K})
            assert seg.status_code == 200, seg.text
            want_seg = mem.segment(depth, np.array(POSE), np.array(K))
            np.testing.assert_array_equal(np.array(seg.json()["ids"]), want_seg.labels)
            assert seg.json()["labels"] == want_seg.label_names
            xyz, rgb = decode_points(c.get("viewer/points").content)
            idx = subsample_indices(mem.num_points, DEFAULT_MAX_POINTS)
            np.testing.assert_array_equal(xyz, mem.xyz[idx])
            np.testing.assert_array_equal(rgb, mem.rgb[idx])
            s = decode_scores(c.post("viewer/scores", json={"text": "chair"}).content)
            np.testing.assert_allclose(s, mem.query("chair").scores[idx], atol=1e-5)
            r = c.post("query", json={"text": "chair", "mode": "visual"})
            assert r.status_code == 409 and "CLIP" in r.json()["detail"]
            assert c.post("query", json={"text": ""}).status_code == 422


def test_serve_cli_errors(tmp_path, capsys):
    from clipfields.cli import main

    assert main(["serve", str(tmp_path / "nope"), "--port", "0"]) == 2
    assert "run folder not found" in capsys.readouterr().err
    assert main(["serve", str(tmp_path), "--port", "70000"]) == 2
    assert "--port" in capsys.readouterr().err
    assert main(["view", str(tmp_path), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    for flag, value in [("--max-pixels", "0"), ("--request-timeout", "-1"),
                        ("--max-json-mb", "nan"), ("--heavy-workers", "0"),
                        ("--max-queued", "-1")]:  # fmt: skip
        assert main(["serve", str(tmp_path), "--port", "0", flag, value]) == 2
        assert flag in capsys.readouterr().err
    assert main(["serve", str(tmp_path), "--port", "0"]) == 2  # an empty folder is no run
    assert str(tmp_path) in capsys.readouterr().err
    busy = bind_socket("127.0.0.1", 0)
    try:
        port = str(busy.getsockname()[1])
        assert main(["serve", str(tmp_path), "--port", port]) == 2
        assert "cannot listen on 127.0.0.1:" + port in capsys.readouterr().err
    finally:
        busy.close()


@pytest.mark.slow
def test_server_load_quick(demo_run):
    """The load benchmark's quick variant (10 clients, 200 queries, loopback): no errors."""
    from benchmarks.server_load import run

    res = run(quick=True, run_dir=demo_run, time_limit=600)
    assert res["queries"] == 200 and res["clients"] == 10
    assert res["errors"] == 0, res["error_samples"]
    assert res["completed"] == 200 and res["unsent"] == 0
    assert res["server"].startswith("http://127.0.0.1:")
    assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
    # the second pass (every text cached) and the HTTP floor (GET /health) ran too
    assert res["again"]["errors"] == 0 and res["http_floor_qps"] > 0
    assert res["one_client"]["errors"] == 0 and res["one_client"]["p50_ms"] > 0
    assert res["ratio_to_http_floor"] == pytest.approx(
        res["throughput_qps"] / res["http_floor_qps"], rel=0.01
    )


def test_view_prints_the_viewer_url(monkeypatch, capsys, tmp_path):
    import clipfields.server
    from clipfields.cli import main

    seen = {}

    def fake_serve(run_dir, **kw):
        seen.update(kw, run_dir=run_dir)
        kw["announce"]("http://127.0.0.1:4321/")

    monkeypatch.setattr(clipfields.server, "serve", fake_serve)
    monkeypatch.setenv("CLIPFIELDS_TOKEN", "a b/c")
    assert main(["view", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "viewer at http://127.0.0.1:4321/viewer/#token=a%20b%2Fc" in out
    assert seen["port"] == 8080 and seen["host"] == "127.0.0.1"
    monkeypatch.delenv("CLIPFIELDS_TOKEN")
    assert main(["serve", str(tmp_path), "--port", "0"]) == 0
    assert "serving on http://127.0.0.1:4321/" in capsys.readouterr().out


# --------------------------------------------------------------------------- hostile inputs, bounded
# work (issue 17); the same cases against a real `clipfields serve` process are in
# tests/reliability/test_rel_server.py (slow).


def _png_header(w: int, h: int) -> bytes:
    import struct
    import zlib

    def chunk(kind, data):
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


@pytest.mark.parametrize(
    "w, h, status, fragment",
    [
        (20000, 20000, 413, "could be decompression bomb"),  # Pillow's own bomb limit
        (10000, 10000, 413, "more than the limit of 4194304 pixels (the server's max_pixels)"),
        (2049, 2048, 413, "more than the limit of 4194304 pixels"),
        (640, 480, 422, "truncated"),  # within the limit: decoding finds no pixel data
    ],
)
def test_image_bombs_are_refused_on_the_header(w, h, status, fragment):
    m = fast_memory(visual=True)
    c = _client(m)
    form = {"pose": json.dumps(POSE), "intrinsics": json.dumps(K)}
    data = _png_header(w, h)
    assert len(data) < 120
    r = c.post("/segment/upload", files={"depth": ("d.png", data, "image/png")}, data=form)
    assert r.status_code == status and fragment in r.json()["detail"], r.text
    r = c.post("/localize", files={"image": ("a.png", data, "image/png")})
    assert r.status_code == status and fragment in r.json()["detail"], r.text
    assert c.post("/query", json={"text": "chair"}).status_code == 200


def test_max_pixels_is_a_limit_for_json_depth_too(mem):
    c = _client(mem, max_pixels=100)
    k10 = [[10.0, 0, 4.5], [0, 10.0, 4.5], [0, 0, 1]]
    r = c.post("/segment", json=_segment_body(h=11, w=10, intrinsics=k10))
    assert r.status_code == 413 and "limit of 100 pixels" in r.json()["detail"]
    assert c.post("/segment", json=_segment_body(h=10, w=10, intrinsics=k10)).status_code == 200


def test_all_zero_depth_is_all_unknown(mem, client):
    z = np.zeros((24, 32))
    r = client.post("/segment", json=_segment_body(depth=z.tolist()))
    assert r.status_code == 200, r.text
    assert (np.array(r.json()["ids"]) == -1).all()
    form = {"pose": json.dumps(POSE), "intrinsics": json.dumps(K)}
    r2 = client.post("/segment/upload", files={"depth": ("d.png", _png16(z), "image/png")},
                     data=form)  # fmt: skip
    assert r2.status_code == 200 and r2.json() == r.json()


@pytest.mark.parametrize(
    "change, fragment",
    [
        ({"intrinsics": [[1e-300, 0, 15.5], [0, 1e-300, 11.5], [0, 0, 1]]}, "implausibly small"),
        ({"pose": [[1, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "implausibly far"),
        ({"depth": [[999.0] * 32] * 24,
          "intrinsics": [[1e-2, 0, 15.5], [0, 1e-2, 11.5], [0, 0, 1]]}, "back-project to points"),
        ({"depth": [[1e30] * 32] * 24}, "depth"),
        ({"depth": [[[1.0]] * 32] * 24}, "depth"),
        ({"depth": [["x"] * 32] * 24}, "numbers"),
        ({"depth": 5}, "depth"),
    ],
)  # fmt: skip
def test_absurd_geometry_is_422_not_500(client, change, fragment):
    r = client.post("/segment", json=_segment_body(**change))
    assert r.status_code == 422, r.text
    assert fragment in r.json()["detail"], r.text


def test_json_int_matrix_is_json():
    from clipfields.server import json_int_matrix

    rng = np.random.default_rng(0)
    for shape, lo, hi in [((1, 1), -1, 0), ((1, 5), -1, 3), ((5, 1), 0, 1000), ((3, 4), -5, 9),
                          ((7, 9), -1, 7), ((2, 3), 10**6, 10**6 + 1), ((4, 4), 0, 0),
                          ((3, 3), -(10**9), 10**9)]:  # fmt: skip
        a = rng.integers(lo, hi + 1, shape)
        assert json.loads(json_int_matrix(a)) == a.tolist(), shape


def test_the_token_is_checked_before_the_body_is_read():
    """:class:`Guard` answers 401 without calling ``receive`` once: the body is never read."""
    import asyncio

    from clipfields.server import Guard

    inner_called = []

    async def inner(scope, receive, send):  # the app behind the guard
        inner_called.append(scope["path"])

    def call(path, headers):
        sent, received = [], []

        async def receive():
            received.append(1)
            return {"type": "http.request", "body": b"{not json", "more_body": False}

        async def send(msg):
            sent.append(msg)

        scope = {"type": "http", "path": path, "method": "POST", "headers": headers}
        asyncio.run(Guard(inner, 1000, token="s3cret")(scope, receive, send))
        return sent, received

    for headers in ([], [(b"authorization", b"Bearer nope")], [(b"authorization", b"s3cret")],
                    [(b"content-length", b"99999999")]):  # fmt: skip
        sent, received = call("/query", headers)
        assert sent[0]["status"] == 401 and not received and not inner_called
        assert (b"www-authenticate", b"Bearer") in sent[0]["headers"]
    sent, received = call("/health", [])
    assert inner_called == ["/health"]
    sent, received = call("/query", [(b"authorization", b"Bearer s3cret")])
    assert inner_called == ["/health", "/query"]
    # with the token, a body over the limit is still refused before it is read
    sent, received = call("/query", [(b"authorization", b"bearer s3cret"),
                                     (b"content-length", b"1001")])  # fmt: skip
    assert sent[0]["status"] == 413 and not received


def test_malformed_json_without_the_token_is_401(mem):
    c = _client(mem, token="s3cret")
    for path in ("/query", "/segment", "/goto", "/nope"):
        r = c.post(path, content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 401, (path, r.status_code)


class SlowMemory(InstrumentedMemory):
    """``segment`` runs ``steps`` x 10 ms of work with a :func:`checkpoint` between steps (as
    the real one does between chunks of network evaluation) and counts the steps it did."""

    def __init__(self, *a, steps=1000, **kw):
        super().__init__(*a, **kw)
        self.steps, self.done_steps = steps, 0
        self.started = threading.Event()

    def segment(self, depth, pose, K, labels=None):
        from clipfields.server import checkpoint

        self.started.set()
        for _ in range(self.steps):
            time.sleep(0.01)
            self.done_steps += 1
            checkpoint()
        return super().segment(depth, pose, K, labels=labels)


def slow_memory(steps=1000) -> SlowMemory:
    base = fast_memory()
    return SlowMemory(base.xyz, base.rgb, {"semantic": base.features("semantic")},
                      base.vocabulary, base.label_embeddings, text_encoder=base._text,
                      steps=steps)  # fmt: skip


def _health(url, part="pools"):
    return httpx.get(url + "health", timeout=10).json()[part]


def test_time_limit_is_503_and_the_server_goes_on():
    m = slow_memory(steps=1000)  # 10 s of work
    app = create_app(m, request_timeout=0.2, heavy_workers=1)
    with ServerThread(app, bind_socket("127.0.0.1", 0)) as srv:
        r = httpx.post(srv.url + "segment", json=_segment_body(), timeout=30)
        assert r.status_code == 503 and "limit of 0.2 s" in r.json()["detail"], r.text
        assert m.done_steps < 1000  # stopped at a checkpoint, not run to the end
        h = _health(srv.url)["heavy"]
        assert h["timed_out"] == 1 and h["running"] == 0
        assert httpx.post(srv.url + "query", json={"text": "chair"}).status_code == 200


def test_a_disconnected_client_has_its_work_abandoned():
    m = slow_memory(steps=3000)  # 30 s of work
    with ServerThread(create_app(m, heavy_workers=1), bind_socket("127.0.0.1", 0)) as srv:
        with pytest.raises(httpx.ReadTimeout):
            httpx.post(srv.url + "segment", json=_segment_body(), timeout=0.5)
        for _ in range(300):  # polls for up to 30 s: the work itself would take 30 s more
            h = _health(srv.url)["heavy"]
            if h["running"] == 0:
                break
            time.sleep(0.1)
        assert h["abandoned"] == 1 and h["running"] == 0 and h["done"] == 0, h
        assert m.done_steps < 3000


def test_slow_uploads_do_not_take_the_query_threads_and_the_queue_is_bounded():
    m = slow_memory(steps=3000)
    app = create_app(m, workers=1, heavy_workers=1, max_queued=1, request_timeout=None)
    with ServerThread(app, bind_socket("127.0.0.1", 0)) as srv:
        codes = []

        def heavy():
            try:
                codes.append(httpx.post(srv.url + "segment", json=_segment_body(),
                                        timeout=2).status_code)  # fmt: skip
            except httpx.ReadTimeout:
                codes.append("left")

        threads = [threading.Thread(target=heavy) for _ in range(2)]
        for t in threads:
            t.start()
        assert m.started.wait(10)
        for _ in range(100):
            if _health(srv.url)["heavy"]["queued"] == 1:
                break
            time.sleep(0.05)
        # one upload running, one queued: a third is refused at once, queries still answer
        r = httpx.post(srv.url + "segment", json=_segment_body(), timeout=10)
        assert r.status_code == 429 and r.headers["retry-after"] == "1", r.text
        assert "already waiting" in r.json()["detail"]
        for text in ("chair", "table", "lamp"):
            assert httpx.post(srv.url + "query", json={"text": text}, timeout=10).status_code == 200
        h = _health(srv.url)["heavy"]
        assert h["running"] == 1 and h["queued"] == 1 and h["refused_busy"] == 1
        for t in threads:
            t.join()
        assert codes == ["left", "left"]
