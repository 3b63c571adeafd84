"""Exported memories (``clipfields export``): small, complete, and answering like their run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

import clipfields
from clipfields.cli import main
from clipfields.dataset import PointDataset, save_dataset
from clipfields.errors import ClipFieldsError, RunError
from clipfields.export import export_memory
from clipfields.field import FieldConfig, HashGridConfig
from test_memory import D, FakeText, scene, view_depth, word_vec

FIELD = FieldConfig(
    grid=HashGridConfig(levels=4, features=2, log2_table_size=11, base_resolution=4),
    hidden=32, text_dim=D, clip_dim=None, backend="torch",
)  # fmt: skip
QUERIES = ["tissue box", "book", "a red box", "something to read", "shelf"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A trained run on the two-object plane, with an instance head."""
    from clipfields.train import TrainConfig, train

    tmp = tmp_path_factory.mktemp("export")
    xyz, rgb, *_ = scene()
    n = len(xyz)
    vocab = ["tissue box", "book"]
    label = (xyz[:, 0] >= 0).astype(np.int32)
    pts = {
        "xyz": xyz, "label": label, "confidence": np.ones(n, np.float32),
        "instance": label.copy(), "frame": np.zeros(n, np.int32),
        "distance": np.ones(n, np.float32), "view": np.full(n, -1, np.int32), "rgb": rgb,
    }  # fmt: skip
    ds = PointDataset(
        points=pts, vocabulary=vocab, text_embeddings=np.stack([word_vec(v) for v in vocab]),
        bounds=np.array([xyz.min(0) - 0.2, xyz.max(0) + 0.2], np.float64),
        scene_xyz=xyz, scene_rgb=rgb,
        meta={"text_encoder": {"name": "fake-text", "dim": D}, "clip": None},
    )  # fmt: skip
    save_dataset(ds, tmp / "ds")
    cfg = TrainConfig(steps=30, batch_size=512, checkpoint_every=0, precision="fp32", lr=1e-2)
    train(tmp / "ds", tmp / "run", cfg, FIELD, progress=False)
    return tmp / "run"


def test_export_writes_only_what_queries_need(run, tmp_path):
    res = export_memory(run, tmp_path / "mem", progress=False)
    mem_dir = tmp_path / "mem"
    names = sorted(p.name for p in mem_dir.iterdir())
    assert names == ["config.json", "features.safetensors", "memory.json", "model.safetensors",
                     "scene.safetensors"]  # fmt: skip
    assert res["bytes"] == sum(p.stat().st_size for p in mem_dir.iterdir())
    # weights in float16, except positions, temperatures and label embeddings
    with safe_open(str(mem_dir / "model.safetensors"), "pt") as f:
        dtypes = {k: f.get_slice(k).get_dtype() for k in f.keys()}
    assert dtypes["grid.table"] == "F16" and dtypes["heads.semantic.0.weight"] == "F16"
    assert dtypes["bounds_min"] == dtypes["label_embeddings"] == "F32"
    model_run = (run / "model.safetensors").stat().st_size
    assert (mem_dir / "model.safetensors").stat().st_size < 0.6 * model_run
    # the run keeps what resume needs
    for f in ("optimizer.safetensors", "state.json", "model.safetensors"):
        assert (run / f).is_file()
    manifest = json.loads((mem_dir / "memory.json").read_text())
    assert manifest["step"] == 30 and manifest["weights_dtype"] == "float16"
    assert set(manifest["files"]) == {"config.json", "model.safetensors", "scene.safetensors",
                                      "features.safetensors"}  # fmt: skip


def test_exported_memory_answers_like_its_run(run, tmp_path):
    export_memory(run, tmp_path / "mem", progress=False)
    a = clipfields.load(run, text_encoder=FakeText())
    b = clipfields.load(tmp_path / "mem", text_encoder=FakeText())
    assert b.num_points == a.num_points and b.vocabulary == a.vocabulary
    assert not isinstance(b._field, torch.nn.Module)  # not loaded to answer queries
    for q in QUERIES:
        ra, rb = a.query(q, top_k=5), b.query(q, top_k=5)
        assert rb.best_index == ra.best_index, q
        np.testing.assert_array_equal(rb.scores, ra.scores)
        assert [t["index"] for t in rb.top_k] == [t["index"] for t in ra.top_k]
    np.testing.assert_array_equal(b.instance, a.instance)
    # the float16 field: views beyond the cloud are labelled like the run's float32 field
    wide = np.array([[30.0, 0, 31.5], [0, 30.0, 23.5], [0, 0, 1]])
    sa = a.segment(view_depth(), np.eye(4), wide, method="field")
    sb = b.segment(view_depth(), np.eye(4), wide, method="field")
    assert isinstance(b._field, torch.nn.Module)  # loaded now, on first use
    assert (sa.labels == sb.labels).mean() > 0.99
    assert np.nanmax(np.abs(sa.scores - sb.scores)) < 0.02


def test_export_and_query_from_the_command_line(run, tmp_path, capsys, monkeypatch):
    import clipfields.commands.query as query_cmd

    out = tmp_path / "mem"
    assert main(["export", str(run), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "wrote" in printed and "feature store: semantic" in printed
    # the run's text encoder is a stand-in: give both loads the same one
    real = query_cmd.load  # (where the command looks it up)
    monkeypatch.setattr(query_cmd, "load", lambda p, **k: real(p, text_encoder=FakeText()))
    answers = []
    for target in (run, out):
        assert main(["query", str(target), "book", "--json"]) == 0
        answers.append(json.loads(capsys.readouterr().out))
    assert answers[0]["best"] == answers[1]["best"] and answers[0]["top_k"] == answers[1]["top_k"]
    with pytest.raises(SystemExit) as e:
        main(["export", "--help"])
    helptext = " ".join(capsys.readouterr().out.split())  # unwrapped
    assert e.value.code == 0 and "99.5% of the features' energy" in helptext
    # user errors: one line, exit 2
    assert main(["export", str(run), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "already exists" in err and len(err.splitlines()) == 1
    assert "or pass --overwrite" in err  # the library's overwrite=True, in the CLI's words
    assert main(["export", str(out), "-o", str(tmp_path / "x")]) == 2
    assert "already an exported memory" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "nope"), "-o", str(tmp_path / "y")]) == 2
    assert "no such run folder" in capsys.readouterr().err
    assert main(["export", str(run), "-o", str(out), "--overwrite", "--dtype", "float16"]) == 0
    assert "float16" in capsys.readouterr().out


def test_a_damaged_exported_memory_is_refused(run, tmp_path):
    export_memory(run, tmp_path / "mem", progress=False)
    p = tmp_path / "mem" / "features.safetensors"
    data = bytearray(p.read_bytes())
    data[-1] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(RunError, match="features.safetensors: does not match memory.json"):
        clipfields.load(tmp_path / "mem", text_encoder=FakeText())
    with pytest.raises(ClipFieldsError, match="already exists"):
        export_memory(run, tmp_path / "mem", progress=False)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(ClipFieldsError, match="already exists"):
        export_memory(run, tmp_path / "other", overwrite=True, progress=False)
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"
    assert not list(tmp_path.glob(".*tmp"))


ONE_SHOT = """
import sys
import numpy as np
import clipfields

def word_vec(text, dim={dim}):
    seed = sum((i + 1) * ord(c) for i, c in enumerate(text)) % (2**32)
    v = np.random.default_rng(seed).normal(size=dim).astype(np.float32)
    return v / np.linalg.norm(v)

class Text:
    name, dim = "fake-text", {dim}
    def encode(self, texts):
        return np.stack([word_vec(t) for t in texts])

UNNEEDED = {unneeded!r}
mem = clipfields.load(sys.argv[1], text_encoder=Text())
res = mem.query("book")
print(res.best_index, "torch" in sys.modules,
      ",".join(m for m in UNNEEDED if m in sys.modules) or "-")
"""
#: Modules a query never needs (look_at's occupancy grid): ~170 ms of a cold start on the AMD
#: EPYC (``python -X importtime``).
UNNEEDED = ("scipy.ndimage",)


def test_a_query_on_an_exported_memory_does_not_import_torch(run, tmp_path):
    """Answering from an exported memory's store needs neither the field nor torch (issue 19's
    cold start: torch's import is about a second), and the answer is the one a process with
    torch loaded (this one) gives."""
    import subprocess
    import sys

    export_memory(run, tmp_path / "mem", progress=False)
    code = ONE_SHOT.format(dim=D, unneeded=UNNEEDED)
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path / "mem")], capture_output=True,
                       text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    best, torch_loaded, unneeded = p.stdout.split()
    assert torch_loaded == "False"
    assert unneeded == "-"  # nor scipy's image module
    here = clipfields.load(tmp_path / "mem", text_encoder=FakeText()).query("book")
    assert int(best) == here.best_index


# --- issue 28: every file that decides an answer is verified; no fallback to a run folder -------

MEMORY_FILES = ("memory.json", "config.json", "model.safetensors", "scene.safetensors",
                "features.safetensors")  # fmt: skip


def _flip_middle(p) -> None:
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))


def _resign(mem, name) -> None:
    """Record ``mem/name``'s size and sha256 in ``memory.json``, as a forger would."""
    from clipfields.files import sha256_file

    m = json.loads((mem / "memory.json").read_text())
    m["files"][name] = {"bytes": (mem / name).stat().st_size, "sha256": sha256_file(mem / name)}
    (mem / "memory.json").write_text(json.dumps(m))


def _refused(mem, *fragments) -> str:
    with pytest.raises(RunError) as e:
        clipfields.load(mem, text_encoder=FakeText()).query("book")
    msg = str(e.value)
    assert "\n" not in msg and all(f in msg for f in fragments), msg
    return msg


@pytest.fixture(scope="module")
def memory(run, tmp_path_factory):
    from clipfields.store import StoreConfig

    out = tmp_path_factory.mktemp("mem28") / "mem"
    export_memory(run, out, StoreConfig(dims=8), progress=False)  # a projected store
    return out


def _copy(memory, tmp_path):
    import shutil

    return shutil.copytree(memory, tmp_path / "mem")


@pytest.mark.parametrize("name", MEMORY_FILES)
def test_a_byte_flipped_in_any_file_of_a_memory_is_refused(memory, tmp_path, name):
    mem = _copy(memory, tmp_path)
    _flip_middle(mem / name)
    _refused(mem, str(mem / name))


def test_label_embeddings_changed_inside_the_weights_are_refused(memory, tmp_path):
    """NaNs or swapped rows in ``label_embeddings`` (``memory.json`` untouched) were answered:
    the weights are checked against ``memory.json`` when the memory is opened."""
    from safetensors.numpy import load_file, save_file

    for change in ("nan", "swap"):
        mem = _copy(memory, tmp_path / change)
        p = mem / "model.safetensors"
        with safe_open(str(p), "np") as f:
            meta = f.metadata()
        t = load_file(p)
        le = t["label_embeddings"]
        t["label_embeddings"] = le[::-1].copy() if change == "swap" else le * np.nan
        save_file(t, p, metadata=meta)
        _refused(mem, str(p), "does not match memory.json")
        if change == "nan":  # re-signed: refused for what it holds
            _resign(mem, "model.safetensors")
            _refused(mem, str(p), "label_embeddings has NaN")


def _rewrite_features(mem, fn, meta_fn=None) -> None:
    from safetensors.numpy import load_file, save_file

    p = mem / "features.safetensors"
    with safe_open(str(p), "np") as f:
        meta = dict(f.metadata())
    t = load_file(p)
    fn(t)
    if meta_fn:
        meta_fn(meta)
    save_file(t, p, metadata=meta)
    _resign(mem, "features.safetensors")


def test_a_resigned_but_inconsistent_memory_is_refused(memory, tmp_path):
    """A memory whose files match a forged ``memory.json`` but not each other: one RunError
    naming the file, never an answer, a ValueError or an IndexError."""
    feats = "features.safetensors"

    def codes_7(t):
        t["semantic.codes"] = np.zeros((len(t["semantic.codes"]), 7), np.int8)  # basis [8, D]

    def nan_basis(t):
        t["semantic.basis"] = t["semantic.basis"] * np.nan

    def nan_scale(t):
        t["semantic.scale"][3] = np.nan

    def fewer_points(t):
        for k in [k for k in t if not k.endswith(".basis")]:
            t[k] = t[k][:-1].copy()

    cases = [
        (codes_7, None, "basis for codes of 7 dims"),
        (nan_basis, None, "basis has NaN"),
        (nan_scale, None, "scales have"),
        (fewer_points, None, "points"),
        (lambda t: None, lambda m: m.update(chunk="-5"), "chunk -5"),
    ]
    with safe_open(str(memory / feats), "np") as f:
        assert "semantic.basis" in f.keys()  # (the cases below assume a projected head)
    for i, (fn, meta_fn, what) in enumerate(cases):
        mem = _copy(memory, tmp_path / str(i))
        _rewrite_features(mem, fn, meta_fn)
        _refused(mem, str(mem / feats), what)
    # scene points that are not finite, re-signed
    from safetensors.numpy import load_file, save_file

    mem = _copy(memory, tmp_path / "scene")
    t = load_file(mem / "scene.safetensors")
    t["xyz"][5, 1] = np.nan
    save_file(t, mem / "scene.safetensors")
    _resign(mem, "scene.safetensors")
    _refused(mem, str(mem / "scene.safetensors"), "NaN")


def test_a_memory_without_a_regular_memory_json_is_an_error_not_a_run(memory, tmp_path):
    """Deleted, or replaced by a FIFO (never opened: it would block): one error naming it;
    the folder is never loaded as a run folder, and no ``cache/`` is written into it."""
    import os
    import threading

    mem = _copy(memory, tmp_path)
    (mem / "memory.json").unlink()
    _refused(mem, str(mem / "memory.json"), "missing")
    os.mkfifo(mem / "memory.json")
    done = []
    t = threading.Thread(target=lambda: done.append(_refused(mem, "not a regular file")))
    t.start()
    t.join(60)
    assert done, "blocked on the FIFO"
    assert not (mem / "cache").exists()
    (mem / "memory.json").unlink()
    (mem / "features.safetensors").unlink()  # float16 weights, no training state: a memory
    _refused(mem, str(mem / "memory.json"))
    assert not (mem / "cache").exists()
    with pytest.raises(ClipFieldsError, match="already an exported memory"):
        export_memory(mem, tmp_path / "again", progress=False)


def test_deeply_nested_json_is_one_error_naming_the_file(run, memory, tmp_path):
    import shutil

    deep = "[" * 100_000 + "]" * 100_000
    mem = _copy(memory, tmp_path)
    (mem / "memory.json").write_text(deep)
    _refused(mem, str(mem / "memory.json"), "nested 100000 deep")
    mem = _copy(memory, tmp_path / "c")
    (mem / "config.json").write_text(deep)
    _resign(mem, "config.json")
    _refused(mem, str(mem / "config.json"), "nested")
    for name in ("config.json", "state.json"):
        r = shutil.copytree(run, tmp_path / f"run-{name}")
        (r / name).write_text(deep)
        _refused(r, str(r / name), "nested")
        with pytest.raises(RunError, match=str(r / name)):
            export_memory(r, tmp_path / f"out-{name}", progress=False)
    # the dataset's meta.json only adds advice: a deep one is not read, the run answers
    r = shutil.copytree(run, tmp_path / "run-meta")
    cfg = json.loads((r / "config.json").read_text())
    meta = tmp_path / "ds-deep" / "meta.json"
    meta.parent.mkdir()
    meta.write_text(deep)
    cfg["dataset"] = str(meta.parent)
    cfg.pop("background", None)
    (r / "config.json").write_text(json.dumps(cfg))
    clipfields.load(r, text_encoder=FakeText()).query("book")


def test_overwrite_keeps_the_old_memory_until_the_new_one_is_in_place(run, tmp_path, monkeypatch):
    import clipfields.export as ex

    out = tmp_path / "mem"
    export_memory(run, out, progress=False)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = ex.os.replace
    calls = []

    def replace(a, b):  # the signal lands between setting the old memory aside and the swap
        calls.append((a, b))
        if len(calls) == 2:
            raise KeyboardInterrupt
        real(a, b)

    monkeypatch.setattr(ex.os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        export_memory(run, out, overwrite=True, progress=False)
    monkeypatch.setattr(ex.os, "replace", real)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not list(tmp_path.glob(".*tmp"))


def test_a_forged_manifest_of_another_shape_is_one_error(memory, tmp_path):
    for files in ([], "x", {"config.json": []}):
        mem = _copy(memory, tmp_path / str(len(str(files))))
        m = json.loads((mem / "memory.json").read_text())
        m["files"] = files
        (mem / "memory.json").write_text(json.dumps(m))
        _refused(mem, str(mem / "memory.json"), "does not list config.json")
