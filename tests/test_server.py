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

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from clipfields.bench.server_load import (
    DEMO_VOCABULARY,
    ServerProcess,
    ensure_demo_run,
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
    """Counts how many queries run at once; ``barrier`` makes queries wait for each other;
    the query "explode" raises a user error."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.active = self.max_active = 0
        self._lock = threading.Lock()
        self.barrier = None

    def query(self, text, *a, **kw):
        with self._lock:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
        try:
            if self.barrier is not None:
                self.barrier.wait(timeout=10)
            if text == "explode":
                raise ClipFieldsError("cannot answer 'explode': a user error")
            return super().query(text, *a, **kw)
        finally:
            with self._lock:
                self.active -= 1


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
    assert client.get("/health").json() == {"status": "ok"}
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
    c = _client(mem, max_body_bytes=1000)
    r = c.post("/query", json={"text": "x" * 2000})
    assert r.status_code == 413 and "limit of 1000 bytes" in r.json()["detail"]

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
    """Two requests must be inside memory.query at the same time (a barrier of 2 would time
    out if the server ran them one after another)."""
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
    assert [r.status_code for r in results] == [200, 200], [r.text for r in results]
    assert m.max_active == 2


def test_bind_socket_errors():
    sock = bind_socket("127.0.0.1", 0)
    try:
        port = sock.getsockname()[1]
        with pytest.raises(ClipFieldsError, match="cannot listen"):
            bind_socket("127.0.0.1", port)
    finally:
        sock.close()


# --------------------------------------------------------------------------- end to end, real run

#: Steps of the tests' demo run: enough for a field whose answers vary across the room (at 30
#: steps half the points scored within 2% of the best for "tissue box", too flat a heatmap for
#: the viewer test to tell it from a recolouring); the server must reproduce the Python API's
#: answers whatever their quality.
TEST_RUN_STEPS = 100


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """A real run (synthetic room, MiniLM labels, small grid), shared by the session's tests."""
    return ensure_demo_run(
        tmp_path_factory.getbasetemp() / "clipfields-demo-run", steps=TEST_RUN_STEPS
    )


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
    from clipfields.bench.server_load import run

    res = run(quick=True, run_dir=demo_run, time_limit=600)
    assert res["queries"] == 200 and res["clients"] == 10
    assert res["errors"] == 0, res["error_samples"]
    assert res["completed"] == 200 and res["unsent"] == 0
    assert res["server"].startswith("http://127.0.0.1:")
    assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]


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
