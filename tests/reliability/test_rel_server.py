"""Hostile and unlucky clients against a real ``clipfields serve`` process (issue 17).

One server process (a real run: the synthetic room, MiniLM labels, a small grid; started with a
token) takes every case; after each, the process must still be alive and answer ``/health`` and
an authorised ``/query``. Cases: decompression bombs, all-zero depth, non-finite or absurd
geometry, bodies sent without the token, the time limit, a client that leaves, and heavy
uploads in flight beside small queries. ``test_soak`` (slow) mixes 200 valid and invalid
requests from 20 clients.

Slow (the run and the server's start take about a minute here); the same cases run in-process,
fast, in ``tests/test_server.py``.
"""

from __future__ import annotations

import functools
import io
import json
import os
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from benchmarks.server_load import DEMO_VOCABULARY, ServerProcess
from conftest import count

pytestmark = pytest.mark.slow

TOKEN = "rel-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: The server's time limit in these tests: far above what the valid requests here need (small
#: frames: well under a second), far below the 2048x2048 far-from-the-scene view (~35 s of
#: network evaluation on this project's 2-core machine).
TIMEOUT_S = 5
SERVER_ARGS = ["--token", TOKEN, "--workers", "2", "--heavy-workers", "1",
               "--request-timeout", str(TIMEOUT_S)]  # fmt: skip
# Camera 2 m above the floor of the synthetic room, looking straight down (OpenCV axes).
POSE = [[1.0, 0, 0, 0.2], [0, -1.0, 0, 0.3], [0, 0, -1.0, 2.0], [0, 0, 0, 1.0]]


def intrinsics(w: int, h: int, f: float | None = None) -> list:
    f = f or 0.5 * w
    return [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]


def png16(depth_mm: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(depth_mm, np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_header_only(w: int, h: int) -> bytes:
    """A PNG that is only a header claiming ``w x h`` 16-bit grey pixels (118 bytes at most)."""
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IEND", b"")


@functools.cache
def png_bomb(w: int, h: int) -> bytes:
    """A complete, valid 16-bit PNG of ``w x h`` zeros: tiny compressed (~0.1% of the pixel
    bytes), huge decoded (20000x20000: 777 KB that decode to 800 MB)."""
    z = zlib.compressobj(9)
    row = b"\0" * (1 + 2 * w)  # filter byte + pixels
    parts = [z.compress(row) for _ in range(h)]
    parts.append(z.flush())
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", b"".join(parts))
            + _chunk(b"IEND", b""))  # fmt: skip


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


@pytest.fixture(scope="module")
def demo_run(demo_run_dir):
    return demo_run_dir


@pytest.fixture(scope="module")
def server(demo_run):
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with ServerProcess(demo_run, extra_args=SERVER_ARGS, env=env) as srv:
        yield srv
        assert srv.proc.poll() is None, "".join(srv.stderr_lines[-30:])
        tracebacks = [ln for ln in srv.stderr_lines if "Traceback" in ln]
        assert not tracebacks, "".join(srv.stderr_lines[-60:])


@pytest.fixture
def client(server):
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=120) as c:
        yield c
    assert_healthy(server)


def assert_healthy(server) -> dict:
    """The process is alive, ``/health`` answers and an authorised query works."""
    assert server.proc.poll() is None, "".join(server.stderr_lines[-30:])
    h = httpx.get(server.url + "health", timeout=30)
    assert h.status_code == 200 and h.json()["status"] == "ok"
    q = httpx.post(server.url + "query", json={"text": "chair"}, headers=AUTH, timeout=60)
    assert q.status_code == 200 and len(q.json()["best"]) == 3, q.text
    return h.json()


def upload(c, data: bytes, pose=POSE, K=None, path="segment/upload", **kw):
    K = K if K is not None else intrinsics(64, 48)
    form = {"pose": json.dumps(pose), "intrinsics": json.dumps(K)}
    return c.post(path, files={"depth": ("d.png", data, "image/png")}, data=form, **kw)


# --------------------------------------------------------------------------- 1. no 500s


@pytest.mark.parametrize(
    "name, make, status, fragment",
    [
        ("header-only 20000x20000 (118 bytes)", lambda: png_header_only(20000, 20000), 413,
         "limit of 4194304"),
        ("zlib bomb 20000x20000", lambda: png_bomb(20000, 20000), 413, "limit of 4194304"),
        ("header-only 4096x4096", lambda: png_header_only(4096, 4096), 413, "the server's max_pixels"),
        ("just over the limit 2049x2048", lambda: png_header_only(2049, 2048), 413,
         "more than the limit of 4194304 pixels"),
        ("header-only within the limit", lambda: png_header_only(640, 480), 422, "truncated"),
    ],
)  # fmt: skip
def test_decompression_bombs_are_refused_before_decoding(server, client, name, make, status,
                                                         fragment):  # fmt: skip
    data = make()
    before = rss_mb(server.proc.pid)
    r = upload(client, data)
    assert r.status_code == status, (name, r.status_code, r.text)
    assert fragment in r.json()["detail"], r.text
    # nothing was decoded: a 20000x20000 16-bit image would be 800 MB
    assert rss_mb(server.proc.pid) - before < 100, name
    count("server: hostile uploads (bombs)")


def test_localize_shares_the_decode_and_needs_clip_first(client):
    """The real run has no CLIP: /localize answers 409 without decoding anything (the same
    decoder's limits, with a visual head, are in tests/test_server.py)."""
    r = client.post("localize", files={"image": ("a.png", png_bomb(20000, 20000), "image/png")})
    assert r.status_code == 409 and "CLIP" in r.json()["detail"]
    count("server: hostile uploads (bombs)")


def test_all_zero_depth_is_an_empty_answer(client):
    z = np.zeros((48, 64))
    r = client.post("segment", json={"depth": z.tolist(), "pose": POSE,
                                     "intrinsics": intrinsics(64, 48)})  # fmt: skip
    assert r.status_code == 200, r.text
    out = r.json()
    assert (np.array(out["ids"]) == -1).all() and out["labels"] == DEMO_VOCABULARY
    assert out["height"] == 48 and out["width"] == 64
    r2 = upload(client, png16(z))
    assert r2.status_code == 200, r2.text
    assert r2.json() == out
    count("server: empty views", 2)


def _json_body(**change) -> bytes:
    body = {"depth": np.full((48, 64), 2.0).tolist(), "pose": POSE,
            "intrinsics": intrinsics(64, 48)}  # fmt: skip
    body.update(change)
    return json.dumps(body).encode()  # json.dumps writes NaN / Infinity when asked to


TINY_F = [[1e-300, 0, 31.5], [0, 1e-300, 23.5], [0, 0, 1]]
FAR = [[1, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
NAN_POSE = [[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
INF_K = [[float("inf"), 0, 31.5], [0, 100, 23.5], [0, 0, 1]]


@pytest.mark.parametrize(
    "name, change, fragment",
    [
        ("fx = fy = 1e-300", {"intrinsics": TINY_F}, "implausibly small"),
        ("translation 1e308", {"pose": FAR}, "implausibly far"),
        ("NaN in the pose", {"pose": NAN_POSE}, "pose"),
        ("infinite focal length", {"intrinsics": INF_K}, "intrinsics"),
        ("depth 1e30", {"depth": [[1e30] * 64] * 48}, "depth"),
        ("NaN depth", {"depth": [[float("nan")] * 64] * 48}, "NaN"),
        ("depth not numbers", {"depth": [["a"] * 64] * 48}, "numbers"),
        ("depth ragged", {"depth": [[1.0] * 64, [1.0] * 3]}, "rectangular"),
        ("depth 3-deep", {"depth": [[[1.0]] * 64] * 48}, "depth"),
    ],
)
def test_absurd_geometry_is_422(client, name, change, fragment):
    r = client.post("segment", content=_json_body(**change),
                    headers={"content-type": "application/json"})  # fmt: skip
    assert r.status_code == 422, (name, r.status_code, r.text)
    assert fragment in r.json()["detail"], (name, r.text)
    if "depth" not in change:  # the same view as an upload
        pose, K = change.get("pose", POSE), change.get("intrinsics", intrinsics(64, 48))
        r = upload(client, png16(np.full((48, 64), 2000)), pose=pose, K=K)
        assert r.status_code == 422, (name, r.status_code, r.text)
        assert fragment in r.json()["detail"], (name, r.text)
    count("server: absurd geometry")


# --------------------------------------------------------------------------- 2. bounded work


def test_unauthenticated_bodies_are_refused_unread(server):
    """401 before the body is read: four 31 MB JSON bodies in parallel (separate processes)
    leave the server's memory where it was (parsing one would take ~1 GB), and malformed JSON
    without the token is a 401, not a 422."""
    sender = (
        "import httpx, sys\n"
        "body = b'[' + b'1.0,' * (31 * 2**18 - 1) + b'1.0]'\n"
        "r = httpx.post(sys.argv[1] + 'segment', content=body, timeout=120,\n"
        "               headers={'content-type': 'application/json'})\n"
        "print(r.status_code, r.json()['detail'])\n"
    )
    before = rss_mb(server.proc.pid)
    procs = [subprocess.Popen([sys.executable, "-c", sender, server.url], stdout=subprocess.PIPE,
                              text=True) for _ in range(4)]  # fmt: skip
    peak = before
    while any(p.poll() is None for p in procs):
        peak = max(peak, rss_mb(server.proc.pid))
        time.sleep(0.02)
    outs = [p.communicate()[0].strip() for p in procs]
    assert outs == ["401 this server needs a bearer token"] * 4, outs
    assert peak - before < 100, (before, peak)
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic " + TOKEN}):
        r = httpx.post(server.url + "query", content=b"{not json", timeout=30,
                       headers={"content-type": "application/json", **headers})  # fmt: skip
        assert r.status_code == 401, (headers, r.status_code, r.text)
        assert r.headers["www-authenticate"] == "Bearer"
    r = httpx.post(server.url + "query", content=b"{not json", timeout=30,
                   headers={"content-type": "application/json", **AUTH})  # fmt: skip
    assert r.status_code == 422  # with the token, the same body is parsed and refused
    assert_healthy(server)
    count("server: unauthenticated bodies", 7)


def far_view(n: int) -> tuple[bytes, list]:
    """An ``n x n`` depth PNG of a plane 1 m below the camera, in mid-air: no scene point is
    near, so every pixel needs the network (the expensive case of ``Memory.segment``)."""
    return png16(np.full((n, n), 1000)), intrinsics(n, n, f=3.0 * n)


def test_time_limit_abandons_an_expensive_request(server, client):
    data, K = far_view(2048)
    r = upload(client, data, K=K)
    assert r.status_code == 503, r.text[:300]
    assert f"limit of {TIMEOUT_S} s" in r.json()["detail"]
    h = assert_healthy(server)
    assert h["pools"]["heavy"]["timed_out"] >= 1
    count("server: time limits")


def _wait_idle(server, pool="heavy", limit_s=120) -> dict:
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        h = httpx.get(server.url + "health", timeout=30).json()["pools"][pool]
        if h["running"] == 0 and h["queued"] == 0:
            return h
        time.sleep(0.1)
    raise AssertionError(f"the {pool} pool did not become idle: {h}")


def test_a_client_that_leaves_has_its_work_abandoned(server):
    before = _wait_idle(server)
    data, K = far_view(1024)  # ~10 s of network evaluation if it ran to the end
    with pytest.raises(httpx.ReadTimeout):
        with httpx.Client(base_url=server.url, headers=AUTH, timeout=1.0) as c:
            upload(c, data, K=K)  # gives up after 1 s and closes the connection
    after = _wait_idle(server)
    assert after["abandoned"] == before["abandoned"] + 1, (before, after)
    assert after["timed_out"] == before["timed_out"] and after["done"] == before["done"]
    assert_healthy(server)
    count("server: abandoned requests")


def test_heavy_uploads_do_not_starve_queries(server):
    """Two expensive uploads in flight (one running, one queued in the heavy pool): /health
    and small queries are answered while they are still there."""
    _wait_idle(server)
    data, K = far_view(1024)
    results = []

    def heavy():
        with httpx.Client(base_url=server.url, headers=AUTH, timeout=120) as c:
            results.append(upload(c, data, K=K).status_code)

    threads = [threading.Thread(target=heavy) for _ in range(2)]
    for t in threads:
        t.start()
    t_end = time.monotonic() + 60
    while httpx.get(server.url + "health").json()["pools"]["heavy"]["running"] == 0:
        assert time.monotonic() < t_end, "the heavy uploads never started"
        time.sleep(0.05)
    answered = 0
    with httpx.Client(base_url=server.url, headers=AUTH, timeout=60) as c:
        for text in ["chair", "tissue box", "lamp", "a green plant"]:
            r = c.post("query", json={"text": text, "top_k": 3})
            assert r.status_code == 200, r.text
            answered += 1
        heavy_now = c.get("health").json()["pools"]["heavy"]
    # the queries did not wait for the uploads: those are still running or queued
    assert heavy_now["running"] + heavy_now["queued"] >= 1, heavy_now
    for t in threads:
        t.join()
    # each upload either finished or hit the time limit; neither is a 500
    assert all(s in (200, 503) for s in results), results
    assert answered == 4
    assert_healthy(server)
    count("server: queries beside heavy uploads", 4)


def test_unknown_keys_are_a_small_answer_and_health_goes_on(server):
    """Four 2.4 MB /query bodies of 200k unknown keys each, at once (issue 28: each was a
    19 MB 422 after 9.6 s, /health stalled for seconds): each is one small 422 naming the
    first keys, and /health, probed meanwhile, answers every time within 2 s."""
    body = json.dumps({"text": "chair", **{str(i): 0 for i in range(200_000)}}).encode()
    assert 2_000_000 < len(body) < 4 * 2**20  # under the server's JSON limit
    out: list = []

    def send():
        with httpx.Client(base_url=server.url, headers=AUTH, timeout=120) as c:
            r = c.post("query", content=body, headers={"content-type": "application/json"})
            out.append((r.status_code, len(r.content), r.json()["detail"]))

    senders = [threading.Thread(target=send) for _ in range(4)]
    with Prober(server.url, server.proc.pid, timeout=2) as probe:
        for t in senders:
            t.start()
        for t in senders:
            t.join(120)
        time.sleep(0.2)
    assert len(out) == 4, out
    for status, size, detail in out:
        assert status == 422 and size < 10_000, (status, size, detail[:300])
        assert "unknown fields '0', '1'" in detail and "and 199995 more" in detail, detail
    assert probe.latencies and not probe.failures, probe.failures[:5]
    print(
        f"\n/health beside four 200k-key bodies: {len(probe.latencies)} probes, max "
        f"{max(probe.latencies) * 1000:.0f} ms"
    )
    assert_healthy(server)
    count("server: unknown-key bombs", 4)


# --------------------------------------------------------------------------- the soak


SOAK_CLIENT = Path(__file__).with_name("soak_client.py")
import soak_client  # noqa: E402  (beside this file)


class Prober:
    """A thread timing ``GET /health`` every ``every`` s and sampling the server's RSS."""

    def __init__(self, url: str, pid: int, every: float = 0.05, timeout: float = 30):
        self.url, self.pid, self.every, self.timeout = url, pid, every, timeout
        self.latencies: list[float] = []
        self.failures: list[str] = []
        self.peak_rss = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        with httpx.Client(timeout=self.timeout) as c:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    r = c.get(self.url + "health")
                    if r.status_code != 200:
                        self.failures.append(f"{r.status_code} {r.text[:100]}")
                except httpx.HTTPError as e:
                    self.failures.append(repr(e))
                self.latencies.append(time.perf_counter() - t0)
                self.peak_rss = max(self.peak_rss, rss_mb(self.pid))
                self._stop.wait(self.every)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(60)


def soak_round(srv, out: Path, requests: int, env: dict) -> dict:
    """``requests`` mixed requests from 20 clients (``soak_client.py``, at most 170 s), then
    the heavy pool idle again; returns the client's report (written to ``out``)."""
    p = subprocess.run(
        [sys.executable, str(SOAK_CLIENT), srv.url, TOKEN, str(out), "--requests", str(requests),
         "--clients", "20", "--time-limit", "170"],
        capture_output=True, text=True, timeout=240, env={**os.environ, **env},
    )  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    _wait_idle(srv, "heavy")
    return json.loads(out.read_text())


@pytest.mark.serial  # p99 latency and RSS while nothing else runs
def test_soak(demo_run, tmp_path):
    """200 mixed valid/invalid requests from 20 clients (heavy uploads among them) against a
    fresh server, bounded to 3 minutes: no 5xx, /health p99 under 100 ms throughout (probed
    every 50 ms), server RSS back within 10% of its start (or, when above it, not growing
    again in one more round)."""
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    with ServerProcess(demo_run, extra_args=["--token", TOKEN], env=env) as srv:
        pid = srv.proc.pid
        # warm-up: one valid request of each kind, so what is built once on first use (the
        # scene's labels over the vocabulary, torch's thread pools, oneDNN's buffers for a
        # full chunk of network evaluation: ~30 MB here) is part of the start, and the end
        # measures what 200 requests leave behind
        with httpx.Client(base_url=srv.url, headers=AUTH, timeout=120) as c:
            for kind, req, ok in soak_client.warm_up_plan():
                req = dict(req)
                r = c.request(req.pop("method"), req.pop("url"), **req)
                assert r.status_code in ok, (kind, r.status_code, r.text[:300])
            seq_rss = rss_mb(pid)
            # ... and one round at the soak's own concurrency (100 requests, 20 clients): what
            # 20 clients at once build once (the worker threads' heap arenas, the allocator's
            # high-water pages at that concurrency) is part of the start too; the 200 requests
            # after it must not add to it, or, when they do, one more round must not again.
            # (With batched queries, --batch-queries, a 60-request round left the start 7-11%
            # below what the next 200 reached, while a 600-request soak ended below its start.)
            soak_round(srv, tmp_path / "warm.json", 100, env)
        start_rss = rss_mb(pid)
        with Prober(srv.url, pid) as probe:
            res = soak_round(srv, tmp_path / "soak.json", 200, env)
        end_rss = rss_mb(pid)
        # A leak grows with every round; what the allocator and oneDNN's primitive cache
        # (keyed by the shapes the uploads bring) fill once stops growing. When the soak ends
        # more than 10% above its start, one more round of 200 must then stay within 10% of
        # that end (a CI run: 459 MB start, 547 MB end, peak 1087 MB).
        again_rss = None
        if end_rss > 1.1 * start_rss:
            soak_round(srv, tmp_path / "again.json", 200, env)
            again_rss = rss_mb(pid)
        alive = srv.proc.poll() is None
    lat = np.array(probe.latencies) * 1000
    p50, p99, worst = np.percentile(lat, 50), np.percentile(lat, 99), lat.max()
    print(
        f"\nsoak: {res['sent']} requests from {res['clients']} clients in {res['seconds']:.1f} s;"
        f" statuses {res['statuses']}; /health: {len(lat)} probes, p50 {p50:.1f} ms, p99 "
        f"{p99:.1f} ms, max {worst:.1f} ms; server RSS {seq_rss:.0f} MB after one request of "
        f"each kind, {start_rss:.0f} MB after the 100-request round (the start), peak "
        f"{probe.peak_rss:.0f} MB, {end_rss:.0f} MB at the end"
        + (f", {again_rss:.0f} MB after one more round" if again_rss is not None else "")
        + f"\nby kind: {res['by_kind']}"
    )
    assert alive
    assert res["sent"] == 200 and res["unsent"] == 0 and not res["errors"], res["errors"][:5]
    fives = {s: n for s, n in res["statuses"].items() if int(s) >= 500}
    assert not fives, (fives, res["samples_5xx"])
    assert res["wrong"] == [], res["wrong"][:5]
    assert not probe.failures, probe.failures[:5]
    assert p99 < 100, (p50, p99, worst)
    if again_rss is None:
        assert end_rss <= 1.1 * start_rss, (start_rss, end_rss)
    else:  # grew in the soak: one more round must not grow it again
        assert again_rss <= 1.1 * end_rss, (start_rss, end_rss, again_rss)
    count("server: soak requests", res["sent"])
