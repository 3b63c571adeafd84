"""Training loop, run folders, resume determinism and the train CLI, on small synthetic data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from clipfields import cpu
from clipfields.dataset import PointDataset, load_dataset, save_dataset
from clipfields.errors import ClipFieldsError, RunError
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.train import (
    BatchSampler,
    TrainConfig,
    Trainer,
    deterministic_mode,
    fit,
    fit_loop,
    load_field,
    train,
)

SMALL_GRID = HashGridConfig(levels=4, features=2, log2_table_size=10, base_resolution=4)
SMALL_FIELD = FieldConfig(grid=SMALL_GRID, hidden=32, backend="torch")


def synthetic_dataset(n=3000, labels=4, views=6, text_dim=16, clip_dim=8, seed=0, instances=True):
    """Points in a 2 m box whose label is the octant-ish region they fall in."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    label = ((xyz[:, 0] > 0).astype(np.int32) + 2 * (xyz[:, 1] > 0)) % labels
    view = rng.integers(-1, views, n).astype(np.int32)
    text = rng.normal(size=(labels, text_dim)).astype(np.float32)
    clip = rng.normal(size=(views, clip_dim)).astype(np.float32)
    points = {
        "xyz": xyz,
        "label": label.astype(np.int32),
        "confidence": rng.uniform(0.5, 1, n).astype(np.float32),
        "instance": (label - 1).astype(np.int32) if instances else np.full(n, -1, np.int32),
        "frame": rng.integers(0, 3, n).astype(np.int32),
        "distance": rng.uniform(0.5, 3, n).astype(np.float32),
        "view": view,
        "rgb": rng.integers(0, 255, (n, 3)).astype(np.uint8),
    }
    return PointDataset(
        points=points,
        vocabulary=[f"label {i}" for i in range(labels)],
        text_embeddings=text / np.linalg.norm(text, axis=1, keepdims=True),
        bounds=np.array([[-1, -1, -1], [1, 1, 1]], np.float64),
        view_embeddings=clip / np.linalg.norm(clip, axis=1, keepdims=True),
        view_frame=np.arange(views, dtype=np.int32) % 3,
        scene_xyz=xyz[:100].copy(),
        scene_rgb=points["rgb"][:100].copy(),
        meta={"text_encoder": {"name": "fake-text", "dim": text_dim},
              "clip": {"name": "fake-clip", "dim": clip_dim}},
    )  # fmt: skip


@pytest.fixture(autouse=True)
def one_thread(request):
    """These tiny models run fastest on one thread, and far faster when other processes load the
    machine (OpenMP barriers); results are the same with 2. Slow (paper-size) tests keep all."""
    n = torch.get_num_threads()
    if request.node.get_closest_marker("slow") is None:
        torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture()
def dataset_dir(tmp_path):
    d = tmp_path / "ds"
    save_dataset(synthetic_dataset(), d)
    return d


def _cfg(**kw):
    base = dict(steps=20, batch_size=256, lr=1e-2, seed=3, checkpoint_every=5, precision="fp32")
    base.update(kw)
    return TrainConfig(**base)


def test_presets():
    assert TrainConfig.preset("auto") == TrainConfig()
    paper = TrainConfig.preset("paper")
    assert (paper.lr, paper.steps, paper.stop) == (1e-4, 3000, "steps")
    assert (paper.instance_alpha, paper.instance_normalize) == (100.0, False)
    assert TrainConfig.preset("fast") == TrainConfig.preset("paper", lr=1e-3)
    assert TrainConfig.preset("fast", lr=5e-4, steps=7).steps == 7
    with pytest.raises(ClipFieldsError, match="unknown preset"):
        TrainConfig.preset("turbo")


def test_sampler_is_a_function_of_seed_and_step():
    a, b = BatchSampler(10, 4, seed=1), BatchSampler(10, 4, seed=1)
    stream = torch.cat([a.indices(k) for k in range(5)])  # 20 positions = 2 epochs
    assert sorted(stream[:10].tolist()) == list(range(10))
    assert sorted(stream[10:].tolist()) == list(range(10))
    assert torch.equal(b.indices(3), a.indices(3))
    assert not torch.equal(BatchSampler(10, 4, seed=2).indices(0), a.indices(0))


def test_label_balance_draws_rare_labels_as_often_and_stays_a_function_of_the_step():
    """``label_balance`` 1: every label drawn about equally often however rare (a 9:1 split);
    0.5 in between; 0 the plain permutation. Batches stay a pure function of (seed, step), so a
    resumed run draws what an uninterrupted one does."""
    from clipfields.train._trainer import label_weights

    labels = np.array([0] * 900 + [1] * 100)
    assert label_weights(labels, 0.0) is None
    share = {}
    for bal in (1.0, 0.5):
        w = label_weights(labels, bal)
        a, b = BatchSampler(1000, 500, 3, w), BatchSampler(1000, 500, 3, w)
        stream = torch.cat([a.indices(k) for k in range(40)]).numpy()  # 20 epochs of draws
        assert torch.equal(b.indices(17), a.indices(17))
        share[bal] = float(np.mean(labels[stream] == 1))
        assert a.state(4)["kind"] == "epoch-weighted-draws"
    assert abs(share[1.0] - 0.5) < 0.02  # 10% of the points, half the draws
    assert abs(share[0.5] - 0.25) < 0.02  # sqrt(100) / (sqrt(900) + sqrt(100))
    assert BatchSampler(1000, 500, 3).state(4)["kind"] == "epoch-permutation"
    with pytest.raises(ClipFieldsError, match="TrainConfig.label_balance"):
        TrainConfig(label_balance=2).check()


def test_weighted_draws_beyond_torch_multinomial_categories(monkeypatch):
    """Over more points than ``torch.multinomial`` takes (2**24; here the limit lowered to 64),
    the weighted draw goes by inverse CDF: still in proportion to the weights, never a
    zero-weight point, a pure function of (seed, step)."""
    import clipfields.train._trainer as trainer

    monkeypatch.setattr(trainer, "_MULTINOMIAL_MAX", 64)
    w = np.tile([1.0, 3.0, 0.0, 6.0], 250)  # 1,000 points > 64
    a, b = BatchSampler(1000, 500, 3, w), BatchSampler(1000, 500, 3, w)
    stream = torch.cat([a.indices(k) for k in range(40)]).numpy()
    assert torch.equal(b.indices(29), a.indices(29)) and stream.max() < 1000
    share = np.bincount(stream % 4, minlength=4) / len(stream)
    assert share[2] == 0 and np.allclose(share, [0.1, 0.3, 0.0, 0.6], atol=0.01), share


def test_run_folder_layout_and_load_field(dataset_dir, tmp_path):
    run = tmp_path / "run"
    res = train(dataset_dir, run, _cfg(), SMALL_FIELD, progress=False)
    assert res.step == 20 and res.finished
    names = {p.name for p in run.iterdir()}
    assert {"config.json", "model.safetensors", "optimizer.safetensors", "state.json",
            "scene.safetensors"} <= names  # fmt: skip
    assert not [n for n in names if n.endswith(".tmp")]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["run_version"] == 1 and cfg["step"] == 20 and cfg["finished"]
    assert cfg["vocabulary"] == [f"label {i}" for i in range(4)]
    assert cfg["encoders"]["text"]["name"] == "fake-text"
    assert cfg["field"]["clip_dim"] == 8 and cfg["field"]["num_instances"] == 3
    state = json.loads((run / "state.json").read_text())
    assert state["step"] == 20 and state["rng"]["sampler"]["seed"] == 3

    field, conf = load_field(run, backend="torch")
    assert conf["label_embeddings"].shape == (4, 16)
    torch.testing.assert_close(field.bounds_min, torch.full((3,), -1.0))
    xyz = torch.tensor([[0.5, 0.5, 0.0], [-0.5, -0.5, 0.2]])
    with torch.no_grad():
        out = field(xyz)
    assert out["semantic"].shape == (2, 16) and out["visual"].shape == (2, 8)
    assert out["instance"].shape == (2, 4)
    # the saved weights are exactly what load_field returns
    w = load_file(str(run / "model.safetensors"))
    torch.testing.assert_close(field.grid.table, w["grid.table"], rtol=0, atol=0)


def test_training_reduces_loss_and_learns_labels(dataset_dir, tmp_path):
    res = train(dataset_dir, tmp_path / "run", _cfg(steps=80, checkpoint_every=0), SMALL_FIELD,
                progress=False)  # fmt: skip
    first, last = np.mean(res.history[:5]), np.mean(res.history[-5:])
    assert last < first - 1.0, (first, last)
    assert res.train_accuracy > 0.8  # 4 labels: chance is 0.25


def test_resume_gives_the_same_weights(dataset_dir, tmp_path):
    train(dataset_dir, tmp_path / "straight", _cfg(steps=20), SMALL_FIELD, progress=False)
    train(dataset_dir, tmp_path / "split", _cfg(steps=10), SMALL_FIELD, progress=False)
    res = train(dataset_dir, tmp_path / "split", _cfg(steps=20), resume=True, progress=False)
    assert res.start_step == 10 and res.step == 20
    a = load_file(str(tmp_path / "straight" / "model.safetensors"))
    b = load_file(str(tmp_path / "split" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    oa = load_file(str(tmp_path / "straight" / "optimizer.safetensors"))
    ob = load_file(str(tmp_path / "split" / "optimizer.safetensors"))
    for k in oa:
        assert torch.equal(oa[k], ob[k]), k


def test_different_seeds_differ(dataset_dir, tmp_path):
    train(dataset_dir, tmp_path / "a", _cfg(steps=3), SMALL_FIELD, progress=False)
    train(dataset_dir, tmp_path / "b", _cfg(steps=3, seed=4), SMALL_FIELD, progress=False)
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "model.safetensors"))
    assert not torch.equal(a["heads.semantic.0.weight"], b["heads.semantic.0.weight"])


def test_load_field_errors(dataset_dir, tmp_path):
    run = tmp_path / "run"
    train(dataset_dir, run, _cfg(steps=2), SMALL_FIELD, progress=False)
    with pytest.raises(RunError, match="config.json: missing"):
        load_field(tmp_path / "nothing")
    data = (run / "model.safetensors").read_bytes()
    (run / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(RunError, match="truncated"):
        load_field(run)
    (run / "model.safetensors").unlink()
    with pytest.raises(RunError, match="missing"):
        load_field(run)
    cfg = json.loads((run / "config.json").read_text())
    cfg["run_version"] = 99
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(RunError, match="version 99"):
        load_field(run)


@pytest.mark.parametrize(
    "train_kw, field_kw, grid_kw, names",
    [
        ({"batch_size": 0}, {}, {}, "TrainConfig.batch_size"),
        ({"lr": float("nan")}, {}, {}, "TrainConfig.lr"),
        ({"steps": -1}, {}, {}, "TrainConfig.steps"),
        ({"minutes": float("inf"), "steps": None}, {}, {}, "TrainConfig.minutes"),
        ({"weight_decay": -1.0}, {}, {}, "TrainConfig.weight_decay"),
        ({"betas": (0.9, 1.5)}, {}, {}, "TrainConfig.betas"),
        ({"precision": "fp16"}, {}, {}, "TrainConfig.precision"),
        ({"checkpoint_every": -3}, {}, {}, "TrainConfig.checkpoint_every"),
        ({}, {"hidden": 0}, {}, "FieldConfig.hidden"),
        ({}, {"backend": "cuda"}, {}, "FieldConfig.backend"),
        ({}, {}, {"log2_table_size": 60}, "HashGridConfig.log2_table_size"),
        ({}, {}, {"levels": 0}, "HashGridConfig.levels"),
        ({}, {}, {"per_level_scale": float("nan")}, "HashGridConfig.per_level_scale"),
    ],
)
def test_the_python_api_refuses_bad_options_before_writing(
    dataset_dir, tmp_path, train_kw, field_kw, grid_kw, names
):
    """``train()`` checks its configs as the CLI does: one error naming the option (its config
    field; the CLI rewrites it into the flag), and no run folder written."""
    import dataclasses

    grid = dataclasses.replace(SMALL_GRID, **grid_kw)
    fc = dataclasses.replace(SMALL_FIELD, grid=grid, **field_kw)
    with pytest.raises(ClipFieldsError) as e:
        train(dataset_dir, tmp_path / "run", _cfg(**train_kw), fc, progress=False)
    msg = str(e.value)
    assert msg.startswith(names + " must be") and "\n" not in msg
    assert not (tmp_path / "run").exists()


def test_refuses_to_overwrite_a_run_and_resume_checks_files(dataset_dir, tmp_path):
    run = tmp_path / "run"
    train(dataset_dir, run, _cfg(steps=2), SMALL_FIELD, progress=False)
    with pytest.raises(RunError, match="already holds a run"):
        train(dataset_dir, run, _cfg(steps=2), SMALL_FIELD, progress=False)
    data = bytearray((run / "optimizer.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (run / "optimizer.safetensors").write_bytes(bytes(data))
    with pytest.raises(RunError, match="does not match state.json"):
        train(dataset_dir, run, _cfg(steps=4), resume=True, progress=False)


def test_heldout_frames_are_not_trained_on(tmp_path):
    ds = synthetic_dataset()
    ds.meta["heldout_frames"] = [2]
    save_dataset(ds, tmp_path / "ds")
    res = train(tmp_path / "ds", tmp_path / "run", _cfg(steps=60, checkpoint_every=0),
                SMALL_FIELD, progress=False)  # fmt: skip
    assert res.heldout_accuracy is not None and res.heldout_accuracy > 0.6


def test_no_visual_no_instances(tmp_path):
    ds = synthetic_dataset(instances=False)
    ds.view_embeddings, ds.view_frame = None, None
    ds.points["view"][:] = -1
    save_dataset(ds, tmp_path / "ds")
    train(tmp_path / "ds", tmp_path / "run", _cfg(steps=3), SMALL_FIELD, progress=False)
    field, conf = load_field(tmp_path / "run", backend="torch")
    assert field.head_names == ["semantic"]
    assert conf["field"]["clip_dim"] is None


def test_bf16_heads_train(dataset_dir, tmp_path):
    """bf16 heads train where the CPU has bf16 units; elsewhere the request is refused before
    anything is written, naming the config field."""
    run = tmp_path / "run"
    if not cpu.has_bf16():
        with pytest.raises(ClipFieldsError, match=r"TrainConfig.precision='bf16' cannot run"):
            train(dataset_dir, run, _cfg(steps=5, precision="bf16"), SMALL_FIELD, progress=False)
        assert not (run / "model.safetensors").exists()
        return
    res = train(dataset_dir, run, _cfg(steps=5, precision="bf16"), SMALL_FIELD, progress=False)
    assert res.precision == "bf16" and np.isfinite(res.final_loss)


def _step_grads(tr, b) -> tuple[dict, dict, torch.Tensor]:
    """One step's losses, the gradient of every parameter and of the grid features (no
    optimiser step), through the trainer's own forward/loss code."""
    m = tr.model
    m.zero_grad(set_to_none=True)
    feats = m.encode(b["xyz"])
    f = feats.detach().requires_grad_()
    ls = tr.fused_losses(f, b) if tr.fused_heads else tr.losses(m.decode_train(f), b)
    sum(ls.values()).backward()
    feats.backward(f.grad)
    grads = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
    return {k: float(v.detach()) for k, v in ls.items()}, grads, f.grad.clone()


def test_fused_fp32_step_equals_the_plain_step():
    """fp32 training runs the fused heads (semantic and visual fused with their losses, the
    instance head plain); its losses and the gradients of every parameter (hash table
    included) and of the grid features equal plain autograd's, and training steps agree."""
    from clipfields.train import Trainer, deterministic_mode

    ds = synthetic_dataset()  # semantic + visual (views -1 for some points) + instance heads
    with deterministic_mode():
        trs = [Trainer(ds, _cfg(batch_size=512), SMALL_FIELD) for _ in range(2)]
        assert trs[0].fused_heads and trs[0].precision == "fp32"
        trs[1].fused_heads = False
        b = trs[0].batch(0)
        (l0, g0, f0), (l1, g1, f1) = (_step_grads(tr, b) for tr in trs)
        assert set(l0) == set(l1) == {"semantic", "visual", "instance"}
        for k in l0:
            assert l0[k] == pytest.approx(l1[k], rel=1e-5)
        assert set(g0) == set(g1) and "grid.table" in g0 and "log_logit_scales.visual" in g0
        for n in g1:
            assert float(g1[n].abs().max()) > 0, n
            torch.testing.assert_close(
                g0[n], g1[n], rtol=1e-4, atol=1e-5 * float(g1[n].abs().max())
            )
        torch.testing.assert_close(f0, f1, rtol=1e-4, atol=1e-5 * float(f1.abs().max()))
        for step in range(3):  # whole steps: losses and weights stay together
            r0, r1 = (tr.train_step(tr.batch(step)) for tr in trs)
            assert r0["total"] == pytest.approx(r1["total"], rel=1e-4)
        for (n, p0), p1 in zip(
            trs[0].model.named_parameters(), trs[1].model.parameters(), strict=True
        ):
            torch.testing.assert_close(p0, p1, rtol=1e-4, atol=1e-5, msg=n)


def test_precision_choice_picks_the_head_path():
    from clipfields.train import Trainer

    ds = synthetic_dataset(n=600)
    with cpu.override(bf16=False):
        tr = Trainer(ds, _cfg(precision="auto"), SMALL_FIELD)
        assert tr.precision == "fp32" and tr.fused_heads and not tr.model.bf16
    if cpu.has_bf16():
        tr = Trainer(ds, _cfg(precision="auto"), SMALL_FIELD)
        assert tr.precision == "bf16" and tr.model.bf16 and not tr.fused_heads


def test_cli_train_and_resume(dataset_dir, tmp_path, capsys):
    from clipfields.cli import main

    run = tmp_path / "run"
    args = [str(dataset_dir), "-o", str(run), "--batch-size", "128", "--seed", "1",
            "--precision", "fp32", "--backend", "torch"]  # fmt: skip
    assert main(["train", *args, "--steps", "4", *_small_grid_args()]) == 0
    out = capsys.readouterr().out
    assert "steps" in out and str(run) in out and "points/s" in out
    assert main(["train", *args, "--steps", "6", "--resume"]) == 0
    assert json.loads((run / "config.json").read_text())["step"] == 6
    assert main(["train", *args, "--steps", "6", *_small_grid_args()]) == 2  # exists
    assert "error:" in capsys.readouterr().err


def _small_grid_args():
    return ["--grid-levels", "4", "--grid-log2-table-size", "10", "--grid-features", "2",
            "--grid-base-resolution", "4", "--hidden", "32"]  # fmt: skip


def test_time_budget_stops_the_run(dataset_dir, tmp_path):
    # no step cap and no plateau stop (on this small dataset it can come first): time alone
    res = train(dataset_dir, tmp_path / "run", _cfg(steps=None, minutes=0.02, stop="steps"),
                SMALL_FIELD, progress=False)  # fmt: skip
    assert res.stopped_by == "time" and res.finished and res.step >= 1
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["step"] == res.step and cfg["finished"]
    load_field(tmp_path / "run", backend="torch")


@pytest.mark.serial  # the stages timed apart add up to the timed step
def test_bench_structure_on_a_tiny_field():
    from benchmarks.train import format_result, run

    r = run(quick=True, field_config=SMALL_FIELD, batch=512)
    assert r["batch"] == 512 and r["backend"] == "torch"
    assert set(r["breakdown_ms"]) >= {"grid_fwd", "grid_bwd", "heads_fwd", "heads_bwd",
                                      "losses", "optimizer"}  # fmt: skip
    parts = sum(r["breakdown_ms"][k] for k in ("grid_fwd", "grid_bwd", "heads_fwd", "heads_bwd",
                                               "losses", "optimizer"))  # fmt: skip
    assert parts == pytest.approx(r["step_ms"], rel=0.5)  # the stages are the whole step
    assert r["peak_rss_gb"] > 0 and np.isfinite(r["final_loss"])
    assert "points/s" in format_result(r)


APC_TRAIN = dict(steps=40, checkpoint_every=0)  # with TrainConfig.preset("fast"): 40 steps
# took the loss from 9.37 to 0.14 and the held-out accuracy to 0.99 (bf16 and fp32, 2026-12-25)


@pytest.fixture(scope="module")
def apc_three_views(apc_path, tmp_path_factory):
    """The APC dataset of frames 0, 5, 10 (trained) and 3, 12 (held out), ground-truth labels,
    objects only (no background class: the held-out accuracy is over the 4 objects); built
    once for both precisions."""
    from clipfields.dataset import BuildConfig, build_dataset, load_dataset

    tmp = tmp_path_factory.mktemp("apc-three-views")
    cfg = BuildConfig(labels="gt", label_frames=[0, 5, 10, 3, 12], clip="none", background=None)
    build_dataset(apc_path, tmp / "built", cfg, progress=False)
    ds = load_dataset(tmp / "built")
    ds.meta["heldout_frames"] = [3, 12]
    save_dataset(ds, tmp / "ds")
    return tmp / "ds"


@pytest.mark.slow
# ``auto`` is bf16 where the CPU has bf16 units and fp32 elsewhere: there it would train the
# fp32 run twice (what ``auto`` resolves to is tested in tests/test_cpu.py)
@pytest.mark.parametrize("precision", ["auto", "fp32"] if cpu.has_bf16() else ["fp32"])
def test_apc_three_views_converges(apc_three_views, tmp_path, precision):
    """The paper's field and losses on 3 ground-truth-labelled APC views (frames 0, 5, 10);
    frames 3 and 12 are held out: their points are never trained on, only scored. ``auto``
    is bf16 where the CPU has bf16 units; ``fp32`` runs the fused heads everywhere."""
    from clipfields.dataset import load_dataset
    from clipfields.train import read_run_config

    ds = load_dataset(apc_three_views)
    res = train(apc_three_views, tmp_path / "run",
                TrainConfig.preset("fast", precision=precision, **APC_TRAIN), FieldConfig(),
                progress=False)  # fmt: skip
    first, last = np.mean(res.history[:5]), np.mean(res.history[-5:])
    print(f"APC 3 views, {res.precision}, {res.step} steps in {res.seconds:.0f} s ({res.points_per_s:,.0f} pts/s): "
          f"loss {first:.3f} -> {last:.3f}, train accuracy {res.train_accuracy:.3f}, "
          f"held-out accuracy {res.heldout_accuracy:.3f} ({len(ds.vocabulary)} labels)")  # fmt: skip
    assert last < first - 1.0
    assert res.heldout_accuracy > 0.9  # 4 labels here; the majority label is ~31% of points
    assert read_run_config(tmp_path / "run")["summary"]["heldout_accuracy"] == res.heldout_accuracy


def test_fit_in_memory_equals_train_bit_for_bit(dataset_dir, tmp_path):
    """``fit`` (nothing written) gives the weights ``train`` saves; its callbacks see every step
    and each checkpoint step."""

    train(dataset_dir, tmp_path / "run", _cfg(steps=12), SMALL_FIELD, progress=False)
    saved, _ = load_field(tmp_path / "run")
    steps, ckpts = [], []
    field = fit(
        load_dataset(dataset_dir), _cfg(steps=12), SMALL_FIELD,
        on_step=lambda p: steps.append((p.trainer.step, p.last["total"])),
        on_checkpoint=lambda p: ckpts.append(p.trainer.step),
    )  # fmt: skip
    assert [s for s, _ in steps] == list(range(1, 13)) and ckpts == [5, 10]
    assert all(np.isfinite(loss) for _, loss in steps)
    assert not field.training and not field.bf16
    a, b = saved.state_dict(), field.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert list(tmp_path.iterdir()) == [tmp_path / "ds", tmp_path / "run"]  # fit wrote nothing


def test_memory_from_field_equals_the_loaded_run(dataset_dir, tmp_path):
    """``Memory.from_field`` on ``fit``'s field is the memory ``load`` opens from the run that
    ``train`` wrote with the same configs: the same cloud, label embeddings, stored features
    and answers, bit for bit, with nothing written."""
    from clipfields.memory import Memory, load

    ds = load_dataset(dataset_dir)

    class Text:  # "label i" -> the dataset's embedding of label i; other texts: fixed noise
        name, dim = "fake-text", ds.text_embeddings.shape[1]

        def encode(self, texts):
            vocab = list(ds.vocabulary)
            return np.stack([
                ds.text_embeddings[vocab.index(t)] if t in vocab
                else np.random.default_rng(len(t)).normal(size=self.dim).astype(np.float32)
                for t in texts
            ])  # fmt: skip

    train(dataset_dir, tmp_path / "run", _cfg(steps=12), SMALL_FIELD, progress=False)
    before = sorted(p.name for p in tmp_path.iterdir())
    a = load(
        tmp_path / "run",
        text_encoder=Text(),
        backend="torch",
        progress=False,
        options={"prompt_template": "plain"},
    )  # fmt: skip (the backend fit's field has)
    b = Memory.from_field(fit(ds, _cfg(steps=12), SMALL_FIELD), ds, text_encoder=Text(),
                          prompt_template="plain")  # fmt: skip
    assert b.run_dir is None and b.vocabulary == a.vocabulary and b.background == a.background
    for x, y in [(a.xyz, b.xyz), (a.rgb, b.rgb), (a.label_embeddings, b.label_embeddings),
                 (a.instance, b.instance)]:  # fmt: skip
        np.testing.assert_array_equal(x, y)
    assert a.store.heads.keys() == b.store.heads.keys() == {"semantic", "visual"}
    for h in a.store.heads:
        for part in ("codes", "scale", "basis"):
            np.testing.assert_array_equal(getattr(a.store.heads[h], part),
                                          getattr(b.store.heads[h], part), err_msg=f"{h}.{part}")  # fmt: skip
    for text in ("label 0", "label 3"):
        qa, qb = a.query(text, top_k=3), b.query(text, top_k=3)
        np.testing.assert_array_equal(qa.scores, qb.scores)
        assert qa.top_k == qb.top_k and qa.found == qb.found
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # from_field wrote nothing


def test_fit_stops_between_steps_when_asked(dataset_dir):
    """``should_stop`` ends the loop between steps: 4 steps then a stop equal a 4-step fit."""
    ds = load_dataset(dataset_dir)
    short = fit(ds, _cfg(steps=4), SMALL_FIELD)
    with deterministic_mode():
        tr = Trainer(ds, _cfg(steps=20), SMALL_FIELD)
        p = fit_loop(tr, should_stop=lambda: tr.step >= 4, progress=False)
    assert (p.stopped_by, tr.step, len(p.history), p.start_step) == ("stop", 4, 4, 0)
    assert p.points_per_s > 0
    for k, v in short.state_dict().items():
        assert torch.equal(v, tr.model.state_dict()[k]), k
    assert fit_loop(tr, progress=False).stopped_by == "steps" and tr.step == 20


def test_normalized_heads_decay_unless_asked_and_runs_resume_as_trained():
    from clipfields.field import ClipField
    from clipfields.train._trainer import make_optimizers

    model = ClipField(
        FieldConfig(grid=HashGridConfig(levels=2, log2_table_size=8), hidden=8, text_dim=4,
                    clip_dim=3, num_instances=5, backend="torch"),
        bounds=[[0, 0, 0], [1, 1, 1]],
    )  # fmt: skip

    def decay_of(cfg):
        groups = make_optimizers(model, cfg)["heads"].param_groups
        assert len(groups) == 2  # one layout either way (checkpoints keep their shape)
        return {name: next(g["weight_decay"] for g in groups
                           if any(p is q for q in g["params"]))
                for name, h in model.heads.items() for p in list(h.parameters())[:1]}  # fmt: skip

    paper = TrainConfig(weight_decay=0.01)  # the default: every head decays
    assert decay_of(paper) == {"semantic": 0.01, "visual": 0.01, "instance": 0.01}
    free = TrainConfig(weight_decay=0.01, decay_normalized_heads=False)
    assert decay_of(free) == {"semantic": 0.0, "visual": 0.0, "instance": 0.01}
    assert not TrainConfig.from_dict(free.to_dict()).decay_normalized_heads  # resumes as trained
    old = TrainConfig.from_dict({k: v for k, v in free.to_dict().items()
                                 if k != "decay_normalized_heads"})  # fmt: skip
    assert old.decay_normalized_heads  # a run saved before the option: as it was trained
