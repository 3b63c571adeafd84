"""Query benchmark: text query latency, segmentation of a view, look_at.

``python -m benchmarks.query [--quick]`` prints a table; :func:`run` returns the numbers
(used by ``python -m benchmarks.runner``).

- **text query** on scenes of 50k, 200k and 1M points: :meth:`Memory.query` end to end
  (Sentence-BERT encoding of a query never seen before, the scores of the feature store, the
  objects' ranking, top-k with non-maximum suppression). The store is what ``load`` gives a
  room: int8 codes of :data:`STORE_DIMS` projected dims with one scale a point (random: the
  latency does not depend on their values; a paper-config field's pass over the points is a
  one-off cost of :func:`clipfields.memory.load`, not of a query). Reported: p50 / p99 over
  distinct queries, and the encoder's share. Target: p50 <= 100 ms at 200k points (issue 19:
  50 ms).
- **text encoding** alone (:func:`bench_text_encoding`): ONNX Runtime against
  sentence-transformers, one prompt and the default template's four, with the machine's floor.
  Target (issue 19): <= 25 ms.
- **segment** a 640x480 depth view (a plane 2 m away, every pixel valid) of a 200k-point scene
  with a randomly initialised paper-config field (18 x 8 hash grid, 600-wide heads, 768-d text):
  ``method="auto"`` (cached features of the nearest scene point) and, outside ``--quick``,
  ``method="field"`` (the network on all 307,200 pixels). Target: <= 1 s.
- **look_at** on a synthetic 6 x 4 m room (about 200k points): first call (up and floor
  estimation included) and later calls (floor cached).

Wall times on a shared machine are noisy; the 1-minute load average is reported beside them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from clipfields.encoders import TextEncoder
from clipfields.field import ClipField, FieldConfig
from clipfields.memory import Memory
from clipfields.store import FeatureStore, HeadStore

#: Targets (issue 5): text query p50 at 200k points, segmentation of a 640x480 view.
TARGET_QUERY_P50_MS = 100.0
TARGET_SEGMENT_S = 1.0
#: Target (issue 19): a query's text encoded in at most this, on the CPU.
TARGET_TEXT_ENCODING_MS = 25.0
#: Targets (issue 19): text query p50, encoding included, by scene size (the keys of
#: ``text_query``), each beside its floor (:func:`text_query_floors`).
TARGET_QUERY_P50_MS_BY_SIZE = {"200k": 50.0, "1000k": 100.0}
#: The store dims of the text query part: the room benchmark's apartment keeps 32 of 768
#: (``StoreConfig.energy``).
STORE_DIMS = 32

QUERIES = [
    "tissue box", "a book with a bunny on the cover", "something to blow my nose",
    "coffee mug", "the red chair", "where I can sit", "a plant", "kitchen sink",
    "television", "a pair of scissors", "something to drink from", "the fridge door",
    "a pillow", "laptop computer", "toothbrush", "a bottle of water", "the trash can",
    "a lamp", "running shoes", "a stack of papers", "the window", "keys", "a backpack",
    "frying pan", "a soft toy", "the microwave", "a remote control", "dish soap",
    "paper towels", "a picture frame", "the stairs", "a power outlet", "glue sticks",
]  # fmt: skip


def _pct(samples: list[float], q: float) -> float:
    s = sorted(samples)
    return 1e3 * s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def _load() -> float:
    return os.getloadavg()[0]


class _Encoder:
    """The real text encoder (all-mpnet-base-v2) with a timer around ``encode``."""

    def __init__(self):

        self.enc = TextEncoder("mpnet")
        self.name, self.dim, self.backend = self.enc.name, self.enc.dim, self.enc.backend
        self.last = 0.0

    def encode(self, texts):
        t0 = time.perf_counter()
        out = self.enc.encode(texts)
        self.last = time.perf_counter() - t0
        return out


def bench_text_query(sizes, n_queries: int, enc, dims: int | None = STORE_DIMS) -> dict:
    """Text queries on scenes of ``sizes`` points whose feature store is as ``load`` gives it
    for a room (int8 codes with a per-point scale, ``dims`` of the text encoder's dims; None:
    float32 ``[M,D]`` features, what an in-memory :class:`Memory` of raw arrays holds)."""
    out = {}
    rng = np.random.default_rng(0)
    enc.encode(["warm-up"])
    for m in sizes:
        xyz = rng.uniform(-3, 3, (m, 3)).astype(np.float32)
        if dims is None:
            store = {"semantic": rng.standard_normal((m, enc.dim), dtype=np.float32)}
        else:
            basis = np.linalg.qr(rng.standard_normal((enc.dim, dims)))[0].T.astype(np.float32)
            codes = rng.integers(-127, 128, (m, dims), dtype=np.int8)
            scale = rng.uniform(0.5, 1.0, m).astype(np.float32) / 127.0
            store = FeatureStore({"semantic": HeadStore(codes, scale, basis)})
        mem = Memory(xyz, None, store, ["x"], np.ones((1, enc.dim)), text_encoder=enc)
        del store
        mem.query("warm-up query")  # first matmul touches the pages
        total, encode = [], []
        qs = (QUERIES * (1 + n_queries // len(QUERIES)))[:n_queries]
        for j, q in enumerate(qs):
            q = q if j < len(QUERIES) else f"{q} {j}"  # never a memoised query
            t0 = time.perf_counter()
            mem.query(q, top_k=10)
            total.append(time.perf_counter() - t0)
            encode.append(enc.last)
        out[f"{m // 1000}k"] = {
            "points": m,
            "p50_ms": _pct(total, 50),
            "p99_ms": _pct(total, 99),
            "encode_p50_ms": _pct(encode, 50),
            "search_p50_ms": statistics.median(
                1e3 * (a - b) for a, b in zip(total, encode, strict=True)
            ),
            "dtype": mem.store.describe()["heads"]["semantic"]["dtype"],
            "dims": mem.store.heads["semantic"].dims,
            "n": len(total),
            "load_avg": _load(),
        }
        del mem
    return out


def bench_text_encoding(enc, queries: list[str]) -> dict:
    """Text encoding alone, per backend (ONNX Runtime, the default on the CPU, and
    sentence-transformers): p50 over ``queries`` of one prompt (template ``plain``) and of the
    default template's prompts in one batch (:data:`clipfields.text.DEFAULT_TEMPLATE`), the
    least cosine between the two backends, and the machine's floor for each: the transformer
    layers' FLOPs (2 x their parameters x the padded tokens) at the best fp32 rate torch
    measures here, that of a 2048^3 product (or of the feed-forward layer's shape at that many
    tokens, were it higher). Target (issue 19): <= 25 ms for a query's text."""
    from benchmarks.limits import matmul_flops
    from clipfields.text import DEFAULT_TEMPLATE, template_texts

    torch_enc = TextEncoder(enc.enc.path, backend="torch")
    bert = torch_enc.model[0].auto_model
    hidden = int(bert.config.hidden_size)
    layer_params = sum(p.numel() for n, p in bert.named_parameters() if "embeddings" not in n)
    tok = torch_enc.model.tokenizer
    # The floor's rate: the best fp32 rate torch reaches here, a large square product's (at a
    # few tokens torch's own rate is far lower, and ONNX Runtime beats it: no floor at all).
    peak = matmul_flops(2048, 2048, 2048)
    out: dict = {"text_encoder": enc.name, "layer_params": int(layer_params),
                 "target_ms": TARGET_TEXT_ENCODING_MS, "fp32_peak_flops": peak}  # fmt: skip
    for template in ("plain", DEFAULT_TEMPLATE):
        prompts = [template_texts([q], template)[0] for q in queries]
        tokens = [int(np.prod(tok(p, padding=True, return_tensors="np")["input_ids"].shape))
                  for p in prompts]  # fmt: skip
        t_med = int(statistics.median(tokens))
        flops = 2 * layer_params * t_med
        at_shape = matmul_flops(t_med, hidden, 4 * hidden)
        rate = max(at_shape, peak)
        floor_ms = 1e3 * flops / rate
        row: dict = {"prompts": len(prompts[0]), "tokens_p50": t_med,
                     "floor_ms": round(floor_ms, 2), "fp32_flops_at_shape": at_shape,
                     "fp32_flops_floor_rate": rate}  # fmt: skip
        embs = {}
        for name, e in (("default", enc.enc), ("torch", torch_enc)):
            e.encode(prompts[0])  # warm-up
            ts = []
            for p in prompts:
                t0 = time.perf_counter()
                e.encode(p)
                ts.append(time.perf_counter() - t0)
            embs[name] = np.concatenate([e.encode(p) for p in prompts[:8]])
            row[name] = {"backend": e.backend, "p50_ms": round(_pct(ts, 50), 2),
                         "over_floor": round(_pct(ts, 50) / floor_ms, 2)}  # fmt: skip
        row["min_cosine"] = float((embs["default"] * embs["torch"]).sum(1).min())
        row["load_avg"] = _load()
        out[template] = row
    return out


def bench_segment(points: int, full_field: bool, enc) -> dict:

    torch.manual_seed(0)
    field = ClipField(FieldConfig(clip_dim=None), bounds=[[-2, -2, 0], [2, 2, 3]]).eval()
    rng = np.random.default_rng(1)
    side = int(np.sqrt(points))
    g = np.linspace(-1.8, 1.8, side)
    x, y = np.meshgrid(g, g * 0.75)
    xyz = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)], 1).astype(np.float32)
    feats = rng.standard_normal((len(xyz), 768), dtype=np.float32)
    vocab = [f"label {i}" for i in range(40)]
    mem = Memory(xyz, None, {"semantic": feats}, vocab, rng.normal(size=(40, 768)),
                 text_encoder=enc, field=field)  # fmt: skip
    depth = np.full((480, 640), 2.0, np.float32)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    _ = mem.tree, mem.point_spacing
    mem.segment(depth[:48, :64], np.eye(4), np.array([[52.5, 0, 31.5], [0, 52.5, 23.5], [0, 0, 1]]))
    out = {"scene_points": len(xyz), "labels": len(vocab), "backend": field.grid.backend}
    ts = []
    for _ in range(3):
        mem._vocab_scene = None  # include labelling the scene with the vocabulary
        t0 = time.perf_counter()
        seg = mem.segment(depth, np.eye(4), K)
        ts.append(time.perf_counter() - t0)
    out["auto_s"] = statistics.median(ts)
    out["auto_method"] = seg.method
    out["auto_field_pixels"] = seg.field_pixels
    t0 = time.perf_counter()
    mem.segment(depth, np.eye(4), K, labels=["a chair", "a table", "a mug"])
    out["auto_open_vocab_s"] = time.perf_counter() - t0
    if full_field:
        t0 = time.perf_counter()
        mem.segment(depth, np.eye(4), K, method="field")
        out["field_s"] = time.perf_counter() - t0
    out["load_avg"] = _load()
    return out


def synthetic_room(spacing: float = 0.02) -> np.ndarray:
    """A 6 x 4 m room: floor, four 2.5 m walls, two tables, tilted 20 degrees (not
    gravity-aligned)."""
    from scipy.spatial.transform import Rotation

    g = lambda a, b: np.arange(a, b, spacing)  # noqa: E731
    fx, fy = np.meshgrid(g(0, 6), g(0, 4))
    parts = [np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], 1)]
    for fixed, (a, b) in (("x0", (0, 4)), ("x6", (0, 4)), ("y0", (0, 6)), ("y4", (0, 6))):
        u, z = np.meshgrid(g(a, b), g(0, 2.5))
        c = float(fixed[1:])
        if fixed[0] == "x":
            parts.append(np.stack([np.full(u.size, c), u.ravel(), z.ravel()], 1))
        else:
            parts.append(np.stack([u.ravel(), np.full(u.size, c), z.ravel()], 1))
    for x0, y0 in ((1.5, 1.5), (4.0, 2.5)):
        tx, ty = np.meshgrid(g(x0, x0 + 1.0), g(y0, y0 + 0.6))
        parts.append(np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, 0.75)], 1))
    xyz = np.concatenate(parts)
    return Rotation.from_euler("x", 20, degrees=True).apply(xyz).astype(np.float32)


def bench_look_at() -> dict:
    from scipy.spatial.transform import Rotation

    xyz = synthetic_room()
    mem = Memory(xyz, None, {"semantic": np.ones((len(xyz), 4), np.float32)}, ["x"],
                 np.ones((1, 4)))  # fmt: skip
    target = Rotation.from_euler("x", 20, degrees=True).apply([2.0, 1.8, 0.75])
    t0 = time.perf_counter()
    goal = mem.look_at(target)
    first = time.perf_counter() - t0
    ts = []
    for _ in range(5):
        t0 = time.perf_counter()
        mem.look_at(target)
        ts.append(time.perf_counter() - t0)
    return {
        "points": len(xyz),
        "first_call_s": first,
        "cached_floor_median_s": statistics.median(ts),
        "distance_m": goal["distance"],
        "candidates_checked": goal["checked"],
        "load_avg": _load(),
    }


def text_query_floors(text_query: dict, text_encoding: dict, limits: dict | None) -> dict:
    """The floor of each scene's text query, ms: the default template's encoding floor
    (:func:`bench_text_encoding`) plus one read of the store's codes (``points x dims`` bytes of
    int8) at the memory bandwidth ``limits`` measured; with the measured p50 over it and the
    issue-19 target where there is one. Empty without a bandwidth."""
    from clipfields.text import DEFAULT_TEMPLATE

    bw = (limits or {}).get("memory_bandwidth_Bps")
    enc = text_encoding.get(DEFAULT_TEMPLATE, {}).get("floor_ms")
    if not bw or enc is None:
        return {}
    out = {}
    for k, v in text_query.items():
        width = 1 if v["dtype"] == "int8" else 4
        search = 1e3 * v["points"] * v["dims"] * width / bw
        floor = enc + search
        out[k] = {"floor_ms": round(floor, 2), "encoding_floor_ms": enc,
                  "search_floor_ms": round(search, 3),
                  "over_floor": round(v["p50_ms"] / floor, 2),
                  "target_p50_ms": TARGET_QUERY_P50_MS_BY_SIZE.get(k)}  # fmt: skip
    return out


def run(quick: bool = False, limits: dict | None = None) -> dict:
    """Run the query benchmark; returns a nested dict of timings. ``limits`` (the machine's,
    :func:`benchmarks.limits.measure`) gives the text queries their floors."""
    enc = _Encoder()
    sizes = [5_000, 20_000] if quick else [50_000, 200_000, 1_000_000]
    res = {
        "torch_threads": torch.get_num_threads(),
        "text_encoder": enc.name,
        "text_query": bench_text_query(sizes, 5 if quick else 20, enc),
        "text_encoding": bench_text_encoding(enc, QUERIES[:8] if quick else QUERIES),
        "segment_640x480": bench_segment(20_000 if quick else 200_000, not quick, enc),
        "look_at": bench_look_at(),
    }
    res["text_query_floors"] = text_query_floors(res["text_query"], res["text_encoding"], limits)
    q200 = res["text_query"].get("200k")
    res["target_text_query_p50_ms"] = TARGET_QUERY_P50_MS
    res["target_segment_s"] = TARGET_SEGMENT_S
    if q200:
        res["target_text_query_p50_le_100ms"] = q200["p50_ms"] <= TARGET_QUERY_P50_MS
    res["target_segment_le_1s"] = res["segment_640x480"]["auto_s"] <= TARGET_SEGMENT_S
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.query", description=__doc__)
    p.add_argument("--quick", action="store_true", help="small sizes (smoke test)")
    args = p.parse_args(argv)
    r = run(args.quick)
    print(f"text encoder {r['text_encoder']}, torch threads {r['torch_threads']}")
    print("| scene | p50 ms | p99 ms | encode p50 ms | search p50 ms | store | load |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for k, v in r["text_query"].items():
        print(f"| {k} | {v['p50_ms']:.1f} | {v['p99_ms']:.1f} | {v['encode_p50_ms']:.1f} | "
              f"{v['search_p50_ms']:.1f} | {v['dtype']}, {v['dims']} dims | {v['load_avg']:.1f} |")  # fmt: skip
    te = r["text_encoding"]
    print(
        "| text encoding | backend | p50 ms | floor ms | x floor | sentence-transformers p50 ms "
        "| min cosine |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for k in (k for k, v in te.items() if isinstance(v, dict)):
        v = te[k]
        print(f"| {k} ({v['prompts']} prompts, {v['tokens_p50']} tokens) | {v['default']['backend']} "
              f"| {v['default']['p50_ms']:.1f} | {v['floor_ms']:.1f} | x{v['default']['over_floor']:.2f} "
              f"| {v['torch']['p50_ms']:.1f} | {v['min_cosine']:.7f} |")  # fmt: skip
    s = r["segment_640x480"]
    line = f"segment 640x480 ({s['scene_points']} points, {s['labels']} labels): auto {s['auto_s']:.3f} s"
    line += f" ({s['auto_method']}), open vocabulary {s['auto_open_vocab_s']:.3f} s"
    if "field_s" in s:
        line += f", field on every pixel {s['field_s']:.2f} s ({s['backend']})"
    print(line + f"; load {s['load_avg']:.1f}")
    la = r["look_at"]
    print(f"look_at ({la['points']} points): first {la['first_call_s']:.2f} s, then "
          f"{la['cached_floor_median_s']:.3f} s; load {la['load_avg']:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
