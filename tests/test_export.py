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
