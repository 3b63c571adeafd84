"""The soak test's load (``tests/reliability/test_rel_server.py::test_soak``), run as its own
process so its CPU use does not share an interpreter with the /health prober.

``python soak_client.py URL TOKEN OUT.json [--requests 200] [--clients 20] [--time-limit 170]``

Sends a seeded mix of valid and invalid requests (queries, goals, JSON and PNG segmentations
with heavy uploads among them, decompression bombs, absurd geometry, malformed JSON, missing
tokens) from ``clients`` concurrent asyncio tasks over loopback; each request kind has the
statuses it may get, and any other status is recorded in ``wrong``. Writes counts to OUT.json.
Bounded: at most ``requests`` requests and ``time_limit`` seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import io
import json
import random
import struct
import sys
import time
import zlib

import httpx
import numpy as np
from PIL import Image

POSE = [[1.0, 0, 0, 0.2], [0, -1.0, 0, 0.3], [0, 0, -1.0, 2.0], [0, 0, 0, 1.0]]
TEXTS = ["chair", "tissue box", "a green plant", "somewhere to sit", "lamp", "the table"]


def K(w, h, f=None):
    f = f or 0.5 * w
    return [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]


def png16(a) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.asarray(a, np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def _chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_header(w, h, idat=b""):
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    body = _chunk(b"IDAT", idat) if idat else b""
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + body + _chunk(b"IEND", b"")


def zlib_bomb(w, h):
    z = zlib.compressobj(9)
    row = b"\0" * (1 + 2 * w)
    return png_header(w, h, b"".join(z.compress(row) for _ in range(h)) + z.flush())


def noisy_floor(w, h, rng) -> bytes:
    """A 16-bit depth PNG of the room's floor seen from 2 m with sensor noise (so it does not
    compress to nothing: ~1.5 bytes per pixel)."""
    return png16(2000 + rng.normal(0, 6, (h, w)))


def make_plan(n: int, seed: int = 0) -> list[tuple[str, dict, set]]:
    """``n`` requests ``(kind, httpx kwargs, allowed statuses)`` in a seeded random order."""
    rng = np.random.default_rng(seed)
    bomb = zlib_bomb(20000, 20000)
    vga = [noisy_floor(640, 480, rng) for _ in range(3)]
    big = noisy_floor(1024, 1024, rng)
    huge = noisy_floor(1536, 1536, rng)  # the size that took both workers before issue 17
    far512 = png16(np.full((512, 512), 1000))
    small = np.full((48, 64), 2.0).tolist()

    def up(data, w, h, f=None, **form):
        return {"method": "POST", "url": "segment/upload",
                "files": {"depth": ("d.png", data, "image/png")},
                "data": {"pose": json.dumps(POSE), "intrinsics": json.dumps(K(w, h, f)), **form}}  # fmt: skip

    def js(url, body):
        return {"method": "POST", "url": url, "json": body}

    kinds = [  # (kind, weight, factory, allowed statuses)
        ("query", 50, lambda r: js("query", {"text": r.choice(TEXTS), "top_k": r.randint(1, 20)}), {200}),
        ("query-invalid", 10, lambda r: js("query", r.choice([{"text": ""}, {"text": "x", "mode": "smell"}, {"text": "x", "top_k": 0}, {}])), {422}),
        ("malformed-json", 8, lambda r: {"method": "POST", "url": r.choice(["query", "segment", "goto"]), "content": b"{not json", "headers": {"content-type": "application/json"}}, {422}),
        ("no-token", 8, lambda r: {**js("query", {"text": "chair"}), "headers": {"Authorization": ""}}, {401}),
        ("goto", 6, lambda r: js("goto", {"text": r.choice(TEXTS)}), {200, 422}),
        ("info", 4, lambda r: {"method": "GET", "url": r.choice(["info", "viewer/points"])}, {200}),
        ("viewer-scores", 6, lambda r: js("viewer/scores", {"text": r.choice(TEXTS)}), {200}),
        ("segment-json", 20, lambda r: js("segment", {"depth": small, "pose": POSE, "intrinsics": K(64, 48)}), {200}),
        ("segment-zero", 6, lambda r: js("segment", {"depth": np.zeros((48, 64)).tolist(), "pose": POSE, "intrinsics": K(64, 48)}), {200}),
        ("segment-absurd", 8, lambda r: js("segment", {"depth": small, "pose": POSE, "intrinsics": r.choice([[[1e-300, 0, 31.5], [0, 1e-300, 23.5], [0, 0, 1]], [[1, 0, 0], [0, 1, 0], [0, 0, 1]]])}), {422}),
        ("upload-vga", 30, lambda r: up(r.choice(vga), 640, 480), {200}),
        ("upload-1024", 6, lambda r: up(big, 1024, 1024), {200}),
        ("upload-1536", 3, lambda r: up(huge, 1536, 1536), {200}),
        ("upload-far-512", 3, lambda r: up(far512, 512, 512, f=1536.0), {200}),
        ("bomb-header", 8, lambda r: up(png_header(20000, 20000), 64, 48), {413}),
        ("bomb-zlib", 5, lambda r: up(bomb, 64, 48), {413}),
        ("oversize", 5, lambda r: up(png_header(4096, 4096), 64, 48), {413}),
        ("truncated", 5, lambda r: up(vga[0][: len(vga[0]) // 3], 640, 480), {422}),
    ]  # fmt: skip
    r = random.Random(seed)
    total = sum(k[1] for k in kinds)
    plan = []
    for kind, weight, make, ok in kinds:
        plan += [(kind, make(r), ok) for _ in range(round(n * weight / total))]
    r.shuffle(plan)
    while len(plan) < n:
        plan.append(plan[len(plan) % max(1, len(plan))])
    return plan[:n]


def warm_up_plan() -> list[tuple[str, dict, set]]:
    """One request of each valid kind of :func:`make_plan` (the soak test sends them before
    measuring the server's starting memory)."""
    seen, out = set(), []
    for kind, req, ok in make_plan(200):
        if kind not in seen and ok & {200}:
            seen.add(kind)
            out.append((kind, req, ok))
    return out


async def run(url, token, n, clients, time_limit):
    plan = make_plan(n)
    queue = asyncio.Queue()
    for item in plan:
        queue.put_nowait(item)
    statuses, by_kind = collections.Counter(), collections.defaultdict(collections.Counter)
    wrong, errors, samples_5xx = [], [], []
    sent = 0
    deadline = time.monotonic() + time_limit

    async def worker():
        nonlocal sent
        async with httpx.AsyncClient(base_url=url, timeout=120,
                                     headers={"Authorization": f"Bearer {token}"}) as c:  # fmt: skip
            while time.monotonic() < deadline:
                try:
                    kind, req, ok = queue.get_nowait()
                except asyncio.QueueEmpty:
                    return
                req = dict(req)
                method, path = req.pop("method"), req.pop("url")
                sent += 1
                try:
                    resp = await c.request(method, path, **req)
                except httpx.HTTPError as e:
                    errors.append(f"{kind}: {type(e).__name__}: {e}")
                    continue
                statuses[resp.status_code] += 1
                by_kind[kind][resp.status_code] += 1
                if resp.status_code >= 500:
                    samples_5xx.append(f"{kind}: {resp.status_code} {resp.text[:200]}")
                if resp.status_code not in ok:
                    wrong.append(f"{kind}: {resp.status_code} {resp.text[:200]}")

    t0 = time.monotonic()
    await asyncio.gather(*(worker() for _ in range(clients)))
    return {
        "sent": sent,
        "clients": clients,
        "seconds": time.monotonic() - t0,
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "by_kind": {k: {str(s): c for s, c in v.items()} for k, v in sorted(by_kind.items())},
        "wrong": wrong,
        "errors": errors,
        "samples_5xx": samples_5xx[:10],
        "unsent": queue.qsize(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("token")
    ap.add_argument("out")
    ap.add_argument("--requests", type=int, default=200)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--time-limit", type=float, default=170.0)
    a = ap.parse_args(argv)
    res = asyncio.run(run(a.url, a.token, a.requests, a.clients, a.time_limit))
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps({k: v for k, v in res.items() if k != "by_kind"}), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
