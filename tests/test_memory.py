"""The memory: queries, top-k, segmentation, localisation, look_at, the feature cache and bad
input, on synthetic scenes with known answers (stand-in encoders and fields; the real-data
APC test trains a real field)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from clipfields.dataset import PointDataset, save_dataset
from clipfields.errors import ClipFieldsError, RunError
from clipfields.field import ClipField, FieldConfig, HashGridConfig
from clipfields.memory import Memory, QueryResult, check_view, load, top_k_distinct

D = 16


def word_vec(text: str, dim: int = D) -> np.ndarray:
    """A fixed random unit vector per string (the stand-in text encoder)."""
    seed = sum((i + 1) * ord(c) for i, c in enumerate(text)) % (2**32)
    v = np.random.default_rng(seed).normal(size=dim).astype(np.float32)
    return v / np.linalg.norm(v)


class FakeText:
    name, dim = "fake-text", D

    def __init__(self):
        self.calls = 0

    def encode(self, texts):
        self.calls += 1
        return np.stack([word_vec(t) for t in texts])


class FakeClip:
    name, dim = "fake-clip", D

    def encode_text(self, texts):
        return np.stack([word_vec("clip:" + t) for t in texts])

    def encode_images(self, images):
        # "Image" embedding: red images look like the red object.
        return np.stack([word_vec("clip:red" if im[..., 0].mean() > 128 else "clip:blue")
                         for im in images])  # fmt: skip


def scene(seed=0):
    """A 1 m plane z=2 split at x=0: left half 'tissue box' (red), right half 'book' (blue),
    2 cm spacing; plus the features a perfect field would give."""
    g = np.arange(-0.5, 0.5, 0.02)
    x, y = np.meshgrid(g, g)
    xyz = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)], 1).astype(np.float32)
    left = xyz[:, 0] < 0
    rng = np.random.default_rng(seed)
    sem = np.where(left[:, None], word_vec("tissue box"), word_vec("book"))
    sem = sem + 0.05 * rng.normal(size=sem.shape)
    # A peak at a known point of the tissue box half, so "best" is well defined.
    peak = int(np.argmin(np.linalg.norm(xyz - [-0.3, 0.1, 2.0], axis=1)))
    sem[peak] = word_vec("tissue box")
    vis = np.where(left[:, None], word_vec("clip:red"), word_vec("clip:blue"))
    vis = vis + 0.05 * rng.normal(size=vis.shape)
    rgb = np.where(left[:, None], [200, 30, 30], [30, 30, 200]).astype(np.uint8)
    return xyz, rgb, sem.astype(np.float32), vis.astype(np.float32), left, peak


def memory(visual=True, field=None, instances=False):
    xyz, rgb, sem, vis, left, _ = scene()
    feats = {"semantic": sem}
    if visual:
        feats["visual"] = vis
    if instances:
        feats["instance"] = np.where(left, 0, 1).astype(np.int32)
    vocab = ["tissue box", "book"]
    return Memory(
        xyz, rgb, feats, vocab, np.stack([word_vec(v) for v in vocab]),
        text_encoder=FakeText(), clip_encoder=FakeClip() if visual else None, field=field,
        clip_reason=None if visual else "disabled by the user (BuildConfig.clip='none')",
        prompt_template="plain",  # the stand-in encoder has no semantics to average
    )  # fmt: skip


K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def view_depth(h=48, w=64, z=2.0):
    d = np.full((h, w), z, np.float32)
    d[:5, :5] = 0.0  # no depth
    return d


# ------------------------------------------------------------------------------- queries


def test_semantic_query_finds_the_object_and_its_peak():
    mem = memory()
    xyz, _, _, _, left, peak = scene()
    res = mem.query("tissue box", top_k=5)
    assert isinstance(res, QueryResult)
    # the peak is the first top-k point; the answer is the object's central best-scoring point
    assert res.top_k[0]["index"] == peak
    obj = res.object
    assert obj.label == "tissue box" and res.best_index in set(obj.indices.tolist())
    core = obj.indices[res.scores[obj.indices] >= np.quantile(res.scores[obj.indices], 0.75)]
    assert res.best_index in set(core.tolist()) and np.allclose(res.best, xyz[res.best_index])
    d = np.linalg.norm(xyz[core] - xyz[core].mean(axis=0), axis=1)
    assert np.linalg.norm(res.best - xyz[core].mean(axis=0)) == pytest.approx(d.min())
    assert res.scores.shape == (len(xyz),)
    assert left[[t["index"] for t in res.top_k]].all()  # every answer on the tissue box half
    res_b = mem.query("book")
    assert not left[res_b.best_index]
    out = json.loads(json.dumps(res.to_json()))
    assert set(out) >= {"query", "mode", "best", "score", "top_k"}
    assert out["best"] == pytest.approx(res.best.tolist())
    assert out["score"] == pytest.approx(res.scores[res.best_index])


def test_top_k_answers_are_spatially_distinct():
    mem = memory()
    for r in (0.05, 0.2):
        res = mem.query("tissue box", top_k=6, nms_radius=r)
        p = np.array([t["xyz"] for t in res.top_k])
        assert len(p) == 6
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 9
        assert d.min() >= r - 1e-6
        s = [t["score"] for t in res.top_k]
        assert s == sorted(s, reverse=True)
    # Without suppression the top-k are the k best scores, neighbours included.
    res0 = mem.query("tissue box", top_k=6, nms_radius=0)
    assert [t["index"] for t in res0.top_k] == list(np.argsort(-res0.scores)[:6])


def _top_k_distinct_reference(xyz, s, k, radius):
    """The plain greedy suppression: best first, kept unless within ``radius`` of a kept one."""
    n = len(s)
    c = min(n, max(2000, 200 * k))
    cand = np.argpartition(-s, c - 1)[:c] if c < n else np.arange(n)
    cand = cand[np.argsort(-s[cand], kind="stable")]
    keep = []
    for i in cand:
        if len(keep) == k:
            break
        if all(((xyz[i].astype(np.float64) - xyz[j]) ** 2).sum() >= radius**2 for j in keep):
            keep.append(int(i))
    return keep


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 3000), k=st.integers(1, 12), radius=st.floats(0.01, 0.5),
       seed=st.integers(0, 2**16))  # fmt: skip
def test_top_k_distinct_is_the_plain_greedy_suppression(n, k, radius, seed):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    s = rng.normal(size=n).astype(np.float32)
    got = top_k_distinct(xyz, s, k, radius).tolist()
    assert got == _top_k_distinct_reference(xyz, s, k, radius)


def test_top_k_distinct_greedy_by_hand():
    xyz = np.array([[0, 0, 0], [0.05, 0, 0], [1, 0, 0], [0.3, 0, 0]], np.float32)
    s = np.array([1.0, 0.9, 0.8, 0.1], np.float32)
    assert top_k_distinct(xyz, s, 3, 0.1).tolist() == [0, 2, 3]
    assert top_k_distinct(xyz, s, 2, 0.0).tolist() == [0, 1]


def test_visual_and_both_modes():
    mem = memory()
    _, _, _, _, left, _ = scene()
    assert left[mem.query("red", mode="visual").best_index]
    assert not left[mem.query("blue", mode="visual").best_index]
    res = mem.query("tissue box", mode="both", weights=(1, 0))
    sem = mem.query("tissue box").scores
    z = (sem - sem.mean()) / sem.std()
    assert np.allclose(res.scores, z, atol=1e-4) and res.weights == (1.0, 0.0)
    lit = mem.query("red", mode="both", weights="literal")
    vis = mem.query("red", mode="both", weights="visual")
    assert lit.weights == (10.0, 1.0) and vis.weights == (1.0, 10.0)
    assert left[vis.best_index]  # the visual head dominates a 1:10 "red" query
    with pytest.raises(ClipFieldsError, match="weights"):
        mem.query("red", mode="both", weights="loud")


def test_text_embeddings_are_memoised():
    mem = memory()
    mem.query("tissue box")
    n = mem._text.calls
    mem.query("tissue box")
    assert mem._text.calls == n


@pytest.mark.parametrize("bad", ["", "   ", None])
def test_empty_query_is_a_user_error(bad):
    with pytest.raises(ClipFieldsError, match="empty"):
        memory().query(bad)


def test_bad_mode_and_top_k():
    mem = memory()
    with pytest.raises(ClipFieldsError, match="mode"):
        mem.query("x", mode="smell")
    with pytest.raises(ClipFieldsError, match="top_k"):
        mem.query("x", top_k=0)


def test_visual_query_without_clip_says_why():
    mem = memory(visual=False)
    for mode in ("visual", "both"):
        with pytest.raises(ClipFieldsError, match="without a visual head.*BuildConfig.clip='none'"):
            mem.query("red", mode=mode)
    with pytest.raises(ClipFieldsError, match="CLIP"):
        mem.localize(np.zeros((8, 8, 3), np.uint8))


def test_localize_with_clip():
    mem = memory()
    _, _, _, _, left, _ = scene()
    red = np.zeros((32, 32, 3), np.uint8)
    red[..., 0] = 220
    res = mem.localize(red, top_k=3)
    assert res.mode == "image" and left[res.best_index]
    assert not left[mem.localize(np.zeros((32, 32, 3), np.uint8)).best_index]
    with pytest.raises(ClipFieldsError, match="not found"):
        mem.localize("/nonexistent/image.png")


# ------------------------------------------------------------------------------- segment


def test_segment_labels_pixels_and_marks_missing_depth():
    mem = memory(instances=True)
    seg = mem.segment(view_depth(), np.eye(4), K)
    assert seg.labels.shape == (48, 64) and seg.labels.dtype == np.int32
    assert (seg.labels[:5, :5] == -1).all() and np.isnan(seg.scores[:5, :5]).all()
    # Camera at the origin looking +z at the plane z=2: columns left of cx see x<0.
    u = np.arange(64)
    x_world = (u - K[0, 2]) / K[0, 0] * 2.0
    rows = slice(10, 40)  # |y| < 0.33 m: on the plane
    on = np.abs(x_world) < 0.48  # the plane spans |x| <= 0.5 m
    assert (seg.labels[rows][:, on & (x_world < -0.02)] == 0).all()
    assert (seg.labels[rows][:, on & (x_world > 0.02)] == 1).all()
    assert (seg.labels[rows][:, np.abs(x_world) > 0.6] == -1).all()  # nothing there
    assert seg.label_names == ["tissue box", "book"]
    assert (seg.instance[rows][:, on & (x_world < -0.02)] == 0).all()
    assert (seg.instance[:5, :5] == -1).all()
    s = seg.to_json()
    assert s["no_depth"] == int((seg.labels < 0).sum())
    assert sum(s["pixels"].values()) + s["no_depth"] == 48 * 64


def test_segment_open_vocabulary():
    mem = memory()
    seg = mem.segment(view_depth(), np.eye(4), K, labels=["book", "tissue box", "chair"])
    assert seg.label_names == ["book", "tissue box", "chair"]
    assert seg.labels[20, 10] == 1 and seg.labels[20, 50] == 0  # x = -0.43 m, +0.37 m
    with pytest.raises(ClipFieldsError, match="empty"):
        mem.segment(view_depth(), np.eye(4), K, labels=[])


class PlaneField(torch.nn.Module):
    """A stand-in field with the real one's call signature: the tissue box for x < 0."""

    head_names = ["semantic"]
    predict = ClipField.predict  # the real chunked inference over this forward

    def forward(self, xyz, heads=None):
        left = (xyz[:, :1] < 0).float()
        a, b = torch.from_numpy(word_vec("tissue box")), torch.from_numpy(word_vec("book"))
        return {"semantic": left * a + (1 - left) * b}


def test_segment_field_path_agrees_and_covers_far_points():
    mem = memory(field=PlaneField())
    near = mem.segment(view_depth(), np.eye(4), K, method="nearest")
    full = mem.segment(view_depth(), np.eye(4), K, method="field")
    assert full.method == "field" and full.field_pixels == 48 * 64 - 25
    agree = (near.labels == full.labels)[10:40, 10:55].mean()  # on the plane
    assert agree > 0.97
    # A view of the plane's extension beyond the cloud (z=2, |x| up to 1.0): "nearest" leaves
    # it unlabelled, "auto" asks the field.
    wide = np.array([[30.0, 0, 31.5], [0, 30.0, 23.5], [0, 0, 1]])
    n = mem.segment(view_depth(), np.eye(4), wide, method="nearest")
    a = mem.segment(view_depth(), np.eye(4), wide)
    assert (n.labels[20, :3] == -1).all() and (a.labels[20, :3] == 0).all()
    assert a.method == "nearest+field" and a.field_pixels > 0


class CountingProxy:
    """A wrapper that is not a torch Module (as the server's abandonment check is)."""

    def __init__(self, field):
        self.inner, self.calls = field, 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.inner(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def test_a_lazily_loaded_field_can_be_wrapped_and_stays_lazy():
    loads = []

    def loader():
        loads.append(1)
        return PlaneField()

    mem = memory(field=loader)
    assert mem.has_field and not loads
    mem.wrap_field(CountingProxy)
    assert not loads  # still not loaded
    wide = np.array([[30.0, 0, 31.5], [0, 30.0, 23.5], [0, 0, 1]])
    a = mem.segment(view_depth(), np.eye(4), wide)
    assert loads == [1] and isinstance(mem.field, CountingProxy) and mem.field.calls >= 1
    assert a.method == "nearest+field" and (a.labels[20, :3] == 0).all()
    # the wrapper is the field now, not a loader: asking again neither reloads nor calls it
    calls = mem.field.calls
    assert isinstance(mem.field, CountingProxy) and mem.field.calls == calls and loads == [1]
    # wrapping a loaded field wraps it at once
    mem2 = memory(field=PlaneField())
    mem2.wrap_field(CountingProxy)
    assert isinstance(mem2.field, CountingProxy)
    mem2.field = None
    assert not mem2.has_field


def test_bad_views_are_user_errors():
    mem = memory()
    bad_pose = np.eye(4)
    bad_pose[:3, :3] *= 1.2
    with pytest.raises(ClipFieldsError, match="not rigid"):
        mem.segment(view_depth(), bad_pose, K)
    # Intrinsics of a 640x480 image with a 64x48 depth map.
    big = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    with pytest.raises(ClipFieldsError, match="64x48"):
        mem.segment(view_depth(), np.eye(4), big)
    # Principal point inside the image but far from its centre (another resolution).
    off = np.array([[100.0, 0, 60.0], [0, 100.0, 45.0], [0, 0, 1]])
    with pytest.raises(ClipFieldsError, match="another resolution"):
        check_view(view_depth(), np.eye(4), off)
    with pytest.raises(ClipFieldsError, match=r"\[H,W\]"):
        mem.segment(np.zeros((4, 4, 3)), np.eye(4), K)


# ------------------------------------------------------------------------------- look_at


def room(with_wall=True):
    """Floor 4x3 m (z=0, up +z), a table with its top at 0.75 m at x in [0.9, 1.3],
    y in [1.3, 1.7]; a full-height wall at x=2 when asked."""
    g = np.arange(0.0, 4.0, 0.03)
    h = np.arange(0.0, 3.0, 0.03)
    fx, fy = np.meshgrid(g, h)
    parts = [np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], 1)]
    tx, ty = np.meshgrid(np.arange(0.9, 1.3, 0.02), np.arange(1.3, 1.7, 0.02))
    parts.append(np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, 0.75)], 1))
    for z in np.arange(0.06, 0.75, 0.04):  # the table's sides
        for x0, x1, y0, y1 in [(0.9, 1.3, 1.3, 1.3), (0.9, 1.3, 1.7, 1.7),
                               (0.9, 0.9, 1.3, 1.7), (1.3, 1.3, 1.3, 1.7)]:  # fmt: skip
            t = np.linspace(0, 1, 20)
            parts.append(np.stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), np.full(20, z)], 1))
    if with_wall:
        wy, wz = np.meshgrid(h, np.arange(0.0, 2.5, 0.03))
        parts.append(np.stack([np.full(wy.size, 2.0), wy.ravel(), wz.ravel()], 1))
    return np.concatenate(parts).astype(np.float32)


def test_memory_look_at_text_target():
    xyz = room()
    sem = np.tile(word_vec("book"), (len(xyz), 1))
    on_table = np.abs(xyz[:, 2] - 0.75) < 0.01
    sem[on_table] = word_vec("tissue box")
    mem = Memory(xyz, None, {"semantic": sem}, ["tissue box"], word_vec("tissue box")[None],
                 text_encoder=FakeText(), prompt_template="plain")  # fmt: skip
    goal = mem.look_at("tissue box", up=[0, 0, 1])
    assert goal["query"] == "tissue box" and goal["line_of_sight"]
    assert abs(goal["target"][2] - 0.75) < 0.01
    assert 0.5 <= goal["distance"] <= 1.5
    assert goal["position"][0] < 2.0  # the wall's side of the table
    json.dumps(goal)
    with pytest.raises(ClipFieldsError, match="empty"):
        mem.look_at("  ")


# ------------------------------------------------------------------------------- run folders

TINY = FieldConfig(
    grid=HashGridConfig(levels=3, features=2, log2_table_size=10, base_resolution=4),
    hidden=16, text_dim=D, clip_dim=None, backend="torch",
)  # fmt: skip


def make_run(tmp_path, steps=3, scene_cloud=True):
    from clipfields.train import TrainConfig, train

    xyz, rgb, *_ = scene()
    n = len(xyz)
    vocab = ["tissue box", "book"]
    label = (xyz[:, 0] >= 0).astype(np.int32)
    pts = {
        "xyz": xyz, "label": label, "confidence": np.ones(n, np.float32),
        "instance": np.full(n, -1, np.int32), "frame": np.zeros(n, np.int32),
        "distance": np.ones(n, np.float32), "view": np.full(n, -1, np.int32), "rgb": rgb,
    }  # fmt: skip
    ds = PointDataset(
        points=pts, vocabulary=vocab, text_embeddings=np.stack([word_vec(v) for v in vocab]),
        bounds=np.array([xyz.min(0), xyz.max(0)], np.float64),
        scene_xyz=xyz if scene_cloud else None, scene_rgb=rgb if scene_cloud else None,
        meta={"text_encoder": {"name": "fake-text", "dim": D}, "clip": None},
    )  # fmt: skip
    save_dataset(ds, tmp_path / "ds")
    cfg = TrainConfig(steps=steps, batch_size=256, checkpoint_every=0, precision="fp32")
    train(tmp_path / "ds", tmp_path / "run", cfg, TINY, progress=False)
    return tmp_path / "run"


def test_load_caches_features_keyed_to_the_weights(tmp_path, monkeypatch):
    import clipfields
    import clipfields.store._write as store_mod
    from clipfields.train import TrainConfig, train

    run = make_run(tmp_path)
    mem = clipfields.load(run, text_encoder=FakeText(), options={"prompt_template": "plain"})
    assert mem.num_points == len(scene()[0]) and not mem.has_visual
    caches = list((run / "cache").glob("points-*.safetensors"))
    assert len(caches) == 1
    # The cache holds the field's own outputs at the scene points.
    with torch.inference_mode():
        ref = mem.field(torch.from_numpy(mem.xyz))["semantic"]
    ref = torch.nn.functional.normalize(ref, dim=-1).numpy()
    # int8 with one scale per row (16 dims: no projection): each value within scale / 2
    scale = np.abs(ref).max(1, keepdims=True) / 127
    assert (np.abs(mem.features("semantic") - ref) <= scale / 2 + 1e-6).all()
    res = mem.query("tissue box")
    q = word_vec("tissue box")  # the scores: the int8 rows against q, each within its bound
    assert (np.abs(res.scores - ref @ q) <= scale[:, 0] / 2 * np.abs(q).sum() + 1e-6).all()
    # the store is memory-mapped from the cache file, never held as float32
    codes = mem.store.heads["semantic"].codes
    assert isinstance(codes, np.memmap) and codes.dtype == np.int8
    assert mem.store.path == caches[0]
    # A second load reuses it: the field is not run again (nor even loaded).
    calls = []
    real = store_mod.write_store  # run_store (clipfields.store._write) writes the cache
    monkeypatch.setattr(store_mod, "write_store", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = load(run, text_encoder=FakeText(), options={"prompt_template": "plain"})
    assert calls == [] and not isinstance(again._field, torch.nn.Module)
    assert again.query("tissue box").best_index == res.best_index
    # New weights (more training) -> a new cache; the stale one is removed.
    train(None, run, TrainConfig(steps=6, checkpoint_every=0), resume=True, progress=False)
    load(run, text_encoder=FakeText())
    assert calls == [1]
    new = list((run / "cache").glob("points-*.safetensors"))
    assert len(new) == 1 and new[0] != caches[0]
    assert not list((run / "cache").glob(".*tmp"))


def test_run_folder_errors(tmp_path):
    with pytest.raises(RunError, match="no such run folder"):
        load(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunError, match="config.json"):
        load(tmp_path / "empty")
    run = make_run(tmp_path)
    cfg = json.loads((run / "config.json").read_text())
    cfg["run_version"] = 99
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(RunError, match="version"):
        load(run)


def test_run_without_scene_cloud(tmp_path):
    run = make_run(tmp_path, scene_cloud=False)
    with pytest.raises(RunError, match="scene"):
        load(run, text_encoder=FakeText())


def test_heatmap_ply_round_trip(tmp_path):
    from clipfields.fusion import read_ply

    mem = memory()
    res = mem.query("tissue box")
    mem.export_ply(tmp_path / "h.ply", res)
    ply = read_ply(tmp_path / "h.ply")
    assert np.allclose(ply["score"], res.scores)
    assert np.allclose(np.stack([ply["x"], ply["y"], ply["z"]], 1), mem.xyz)
    img = mem.render_png(tmp_path / "h.png", res, width=160, height=120)
    assert (tmp_path / "h.png").is_file() and img.shape[1] == 160


def test_concurrent_queries_of_one_text_encode_it_once():
    import threading

    mem = memory()
    enc = mem._encoder("text")
    gate = threading.Event()
    seen = []

    def slow_encode(texts):  # the first caller holds the encode lock while the others queue
        seen.append(list(texts))
        gate.wait(2)
        return np.stack([word_vec(t) for t in texts])

    enc.encode = slow_encode
    out = [None] * 4

    def ask(i):
        out[i] = mem.embed_text(["tissue box"])

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    gate.set()
    for t in threads:
        t.join(5)
    assert seen == [["tissue box"]]  # one encoding for four concurrent askers
    for o in out:
        np.testing.assert_array_equal(o, out[0])
