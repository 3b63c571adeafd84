"""Training a :class:`~clipfields.field.model.ClipField` on a labelled point dataset, and run
folders.

A run folder (``docs/design.md``)::

    config.json              clipfields version, run_version, field (FieldConfig), train
                             (TrainConfig), dataset path, encoders {text, clip}, vocabulary,
                             precision, step, finished, summary
    model.safetensors        ClipField state dict (grid.table, heads.*, log_logit_scales.*,
                             bounds_min, bounds_max) + "label_embeddings" [L,Dt]; metadata:
                             run_version, step, vocabulary (JSON), encoders (JSON), field (JSON)
    optimizer.safetensors    every tensor of the optimizers' state dicts
    state.json               step, the optimizers' state-dict structure (tensors by name),
                             sampler/RNG state, sha256 of model and optimizer files
    scene.safetensors        copied from the dataset when it has one

A checkpoint (every ``checkpoint_every`` steps and at the end) writes the three files as temp
files first, then renames them into place (optimizer, model, state.json last) and rewrites
``config.json``; each records its step, and resuming checks they agree. Only safetensors and JSON
are ever read back.

Stopping: SIGINT/SIGTERM during training finish the current step, write a checkpoint there and
raise :class:`TrainingStopped` (:class:`StopRequest`); a second signal stops at once, temp files
removed. A checkpoint that hits a full disk is skipped with a warning (training goes on); the
final one is retried and, failing that, the whole run is written to a rescue folder elsewhere
(:func:`save_final`), so a full disk never throws the training away. A run stopped before its
first checkpoint (config.json at step 0, the scene copy, temp files) is started afresh by
``resume=True`` or by the same call without it.

Determinism: the model is initialised from ``torch.manual_seed(seed)``; batch ``k`` is a pure
function of ``(seed, k)`` (epoch-wise permutations from a generator seeded with ``(seed,
epoch)``), so a resumed run samples exactly the batches the uninterrupted run would have; and
``torch.use_deterministic_algorithms(True, warn_only=True)`` is on while training.
"""

from __future__ import annotations

import base64
import json
import math
import os
import shutil
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from clipfields import cpu
from clipfields._version import __version__
from clipfields.dataset import PointDataset, load_dataset
from clipfields.errors import ClipFieldsError, DatasetError, RunError, bad_option, check_int
from clipfields.field.fused import fused_contrastive_loss
from clipfields.field.losses import instance_loss, semantic_loss, visual_loss
from clipfields.field.model import ClipField, FieldConfig
from clipfields.field.optim import TableAdam
from clipfields.files import atomic_write_json, fix_mode, sha256_file, temp_file_beside

RUN_VERSION = 1
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"
CONFIG_FILE = "config.json"
SCENE_FILE = "scene.safetensors"


@dataclass
class TrainConfig:
    """Training hyper-parameters; defaults are the paper's (Adam, lr 1e-4, weight decay 3e-3,
    betas (0.9, 0.999), batch 12,544 points).

    Attributes:
        steps: optimisation steps to reach (total, counting resumed ones), or None for no limit
            (then ``minutes`` must be set).
        minutes: wall-clock budget of this invocation in minutes, or None; training stops at the
            first of ``steps`` / ``minutes``.
        batch_size: points per step.
        lr, weight_decay, betas, eps: Adam's (L2 weight decay, as torch Adam; not applied to the
            learned temperatures).
        seed: seeds the initialisation and the batch sampler.
        checkpoint_every: steps between checkpoints (one is always written at the end).
        precision: ``"auto"`` (bf16 autocast for the heads when the CPU has AMX-BF16 or
            AVX512-BF16), ``"bf16"`` or ``"fp32"``. The hash grid is float32. In bf16 the
            heads run fused (:meth:`ClipField.decode_train`) and the losses take their bf16
            outputs; the ``[B, U]`` logits and all after them are float32. ``"fp32"`` is
            float32 throughout; there the semantic and visual heads are fused with their losses
            (:mod:`clipfields.field.fused`: an exact rewrite that never forms the ``[B, D]``
            outputs, ~1.6x less work for the paper's semantic head; the plain autograd path is
            ``Trainer.fused_heads = False``, equal to float tolerance, tested).
        instance_alpha: weight of the instance cross-entropy (paper: 100).
        instance_head: train an instance head when the dataset has instance ids.
    """

    steps: int | None = 3000
    minutes: float | None = None
    batch_size: int = 12544
    lr: float = 1e-4
    weight_decay: float = 3e-3
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    seed: int = 0
    checkpoint_every: int = 500
    precision: str = "auto"
    instance_alpha: float = 100.0
    instance_head: bool = True

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    def check(self) -> None:
        """Refuse absurd values with one :class:`~clipfields.errors.ClipFieldsError` naming the
        option (its field, ``TrainConfig.steps``); :func:`train` calls it before writing
        anything."""

        def real(v) -> bool:
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

        if self.steps is None and self.minutes is None:
            raise ClipFieldsError("give a step count, a time budget in minutes, or both")
        check_int("TrainConfig.batch_size", self.batch_size, 1, 1 << 26)
        if self.steps is not None:
            check_int("TrainConfig.steps", self.steps, 0, 1 << 40)
        if self.minutes is not None and not (real(self.minutes) and self.minutes > 0):
            bad_option("TrainConfig.minutes", self.minutes, "a positive number of minutes")
        if not (real(self.lr) and self.lr > 0):
            bad_option("TrainConfig.lr", self.lr, "a positive finite number")
        if not (real(self.weight_decay) and self.weight_decay >= 0):
            bad_option("TrainConfig.weight_decay", self.weight_decay, "a finite number >= 0")
        b = self.betas
        if not (len(b) == 2 and all(real(x) and 0 <= x < 1 for x in b)):
            bad_option("TrainConfig.betas", b, "two numbers in [0, 1)")
        if not (real(self.eps) and self.eps > 0):
            bad_option("TrainConfig.eps", self.eps, "a positive finite number")
        check_int("TrainConfig.checkpoint_every", self.checkpoint_every, 0, 1 << 40)
        if self.precision not in ("auto", "bf16", "fp32"):
            bad_option("TrainConfig.precision", self.precision, "one of auto, bf16, fp32")
        if self.precision == "bf16":
            cpu.require_bf16("TrainConfig.precision='bf16'")
        if not (real(self.instance_alpha) and self.instance_alpha >= 0):
            bad_option("TrainConfig.instance_alpha", self.instance_alpha, "a finite number >= 0")

    @classmethod
    def preset(cls, name: str, **overrides) -> TrainConfig:
        """A :data:`PRESETS` configuration (``"paper"`` or ``"fast"``) with ``overrides``."""
        if name not in PRESETS:
            raise ClipFieldsError(f"unknown preset {name!r} ({', '.join(PRESETS)})")
        return cls(**{**PRESETS[name], **overrides})

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)


#: Named configurations. ``paper``: the paper's hyper-parameters (the defaults). ``fast``: the
#: same with Adam lr 1e-3. Measured on the APC shelf scene (3 ground-truth views trained, 2 held
#: out, paper field and batch, bf16 heads, seed 0; ``tests/test_train.py::
#: test_apc_three_views_converges`` runs it): held-out point accuracy after 25/50/75/100 steps
#: was 0.14/0.47/0.98/0.98 with lr 1e-4 and 0.49/0.99/0.99/0.99 with lr 1e-3, i.e. ``fast``
#: reaches the paper lr's final accuracy in about 2/3 of the steps and does not end worse. One
#: scene only: keep ``paper`` for faithful reproductions.
PRESETS: dict[str, dict] = {"paper": {}, "fast": {"lr": 1e-3}}


@dataclass
class TrainResult:
    """What a :func:`train` call did.

    Attributes:
        run_dir: the run folder.
        start_step, step: first and last step of this invocation (``step`` = total so far).
        seconds: wall time of the training loop (checkpoints included), s.
        points_per_s: ``batch_size * steps done / seconds`` of the steps alone (no checkpoints).
        final_loss: total loss of the last step (mean of the last 10 steps in ``smoothed_loss``).
        losses: last step's per-objective losses.
        precision: ``"bf16"`` or ``"fp32"`` (heads).
        backend: hash grid backend used.
        table_optimizer: ``"TableAdam"`` or ``"torch.optim.Adam"``.
        train_accuracy: label accuracy (argmax over the vocabulary) on up to 20,000 training
            points, or None.
        heldout_accuracy: same on the held-out points (``meta["heldout_frames"]``), or None.
        finished: whether the loop ended normally (``steps`` reached or time budget spent).
        stopped_by: ``"steps"`` or ``"time"``.
    """

    run_dir: Path
    start_step: int
    step: int
    seconds: float
    points_per_s: float
    final_loss: float
    smoothed_loss: float
    losses: dict
    precision: str
    backend: str
    table_optimizer: str
    train_accuracy: float | None = None
    heldout_accuracy: float | None = None
    finished: bool = False
    stopped_by: str = "steps"
    history: list = field(default_factory=list)


# ----------------------------------------------------------------------------- precision


def resolve_precision(precision: str) -> str:
    """``"auto"`` -> ``"bf16"`` where :func:`clipfields.cpu.has_bf16`, else ``"fp32"``;
    ``"bf16"`` on a CPU that cannot run it raises :class:`ClipFieldsError` naming
    ``TrainConfig.precision``.

    Measured on this project's 2-core Xeon (AMX): the paper's heads (semantic 768 + visual 512)
    fwd+bwd at batch 12,544 take ~440-580 ms in fp32 and ~150-250 ms under bf16 autocast; on
    a CPU without bf16 units bf16 is emulated (~1.5 GFLOP/s) or refused by oneDNN.
    """
    if precision not in ("auto", "bf16", "fp32"):
        raise ClipFieldsError(f"unknown precision {precision!r} (auto, bf16, fp32)")
    if precision == "auto":
        return "bf16" if cpu.has_bf16() else "fp32"
    if precision == "bf16":
        cpu.require_bf16("TrainConfig.precision='bf16'")
    return precision


@contextmanager
def deterministic_mode():
    """``torch.use_deterministic_algorithms(True, warn_only=True)`` for the block, without
    torch's NaN-filling of every uninitialised allocation (which that mode turns on and which
    costs ~0.5 s per paper-config step here; our code never reads uninitialised memory)."""
    import torch.utils.deterministic as tud

    prev = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
        tud.fill_uninitialized_memory,
    )
    torch.use_deterministic_algorithms(True, warn_only=True)
    tud.fill_uninitialized_memory = False
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev[0], warn_only=prev[1])
        tud.fill_uninitialized_memory = prev[2]


# ----------------------------------------------------------------------------- sampling


class BatchSampler:
    """Batches of point indices, a pure function of ``(seed, step)``.

    The index stream is the concatenation of epoch permutations; epoch ``e``'s permutation is
    ``randperm(n)`` from a generator seeded with ``seed * 1_000_003 + e``. Batch ``k`` is
    positions ``[k*B, (k+1)*B)`` of the stream (crossing epoch boundaries when needed).
    """

    def __init__(self, n: int, batch_size: int, seed: int):
        if n <= 0:
            raise ClipFieldsError("the dataset has no training points")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self._cache: dict[int, torch.Tensor] = {}

    def _perm(self, epoch: int) -> torch.Tensor:
        if epoch not in self._cache:
            if len(self._cache) > 2:
                self._cache.pop(min(self._cache))
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._cache[epoch] = torch.randperm(self.n, generator=g)
        return self._cache[epoch]

    def indices(self, step: int) -> torch.Tensor:
        """``[batch_size] int64`` point indices of batch ``step``."""
        start, end = step * self.batch_size, (step + 1) * self.batch_size
        parts = []
        while start < end:
            epoch, off = divmod(start, self.n)
            take = min(end - start, self.n - off)
            parts.append(self._perm(epoch)[off : off + take])
            start += take
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def state(self, step: int) -> dict:
        epoch, pos = divmod(step * self.batch_size, self.n)
        return {
            "kind": "epoch-permutation",
            "seed": self.seed,
            "n": self.n,
            "batch_size": self.batch_size,
            "epoch": epoch,
            "position": pos,
        }


# ----------------------------------------------------------------------------- optimisers


def make_optimizers(model: ClipField, cfg: TrainConfig) -> dict:
    """``{"table": TableAdam or torch Adam for grid.table, "heads": torch Adam for the rest}``.

    The table uses :class:`clipfields.field.optim.TableAdam` (lazy: only rows touched by the
    batch) when that module exists, else a fused torch Adam. The learned temperatures get no
    weight decay.
    """
    table = model.grid.table
    try:
        table_opt = TableAdam(
            table, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay,
            lazy=True,
        )  # fmt: skip
    except ModuleNotFoundError as e:
        if e.name != "clipfields.field.optim":
            raise
        table_opt = torch.optim.Adam(
            [table], lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay,
            fused=True,
        )  # fmt: skip
    heads_opt = torch.optim.Adam(
        [
            {"params": list(model.heads.parameters()), "weight_decay": cfg.weight_decay},
            {"params": list(model.log_logit_scales.parameters()), "weight_decay": 0.0},
        ],
        lr=cfg.lr,
        betas=cfg.betas,
        eps=cfg.eps,
        fused=True,
    )
    return {"table": table_opt, "heads": heads_opt}


def _opt_kind(opt) -> str:
    return "torch.optim.Adam" if isinstance(opt, torch.optim.Adam) else type(opt).__name__


def _flatten(obj, prefix: str, tensors: dict):
    """A state dict -> JSON tree with tensors replaced by ``{"__tensor__": name}``."""
    if torch.is_tensor(obj):
        tensors[prefix] = obj.detach().cpu().contiguous()
        return {"__tensor__": prefix}
    if isinstance(obj, dict):
        return {"__dict__": [[k, _flatten(v, f"{prefix}.{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_flatten(v, f"{prefix}.{i}", tensors) for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"cannot store {type(obj).__name__} in a run's optimizer state")


def _unflatten(tree, tensors: dict):
    if isinstance(tree, dict):
        if "__tensor__" in tree:
            return tensors[tree["__tensor__"]]
        if "__tuple__" in tree:
            return tuple(_unflatten(v, tensors) for v in tree["__tuple__"])
        return {k: _unflatten(v, tensors) for k, v in tree["__dict__"]}
    if isinstance(tree, list):
        return [_unflatten(v, tensors) for v in tree]
    return tree


# ----------------------------------------------------------------------------- the trainer


class Trainer:
    """Holds a field, its optimisers, the dataset as tensors and the batch sampler.

    Args:
        ds: the labelled points (see :class:`~clipfields.dataset.PointDataset`).
        cfg: training hyper-parameters.
        field_config: the field's grid, hidden width and backend; ``text_dim``, ``clip_dim`` and
            ``num_instances`` are taken from the dataset.
    """

    def __init__(self, ds: PointDataset, cfg: TrainConfig, field_config: FieldConfig | None = None):
        self.cfg = cfg
        fc = FieldConfig(**{**(field_config or FieldConfig()).__dict__})
        fc.text_dim = int(ds.text_embeddings.shape[1])
        fc.clip_dim = int(ds.view_embeddings.shape[1]) if ds.has_visual else None
        inst = ds.points["instance"]
        fc.num_instances = (
            int(inst.max()) + 1 if cfg.instance_head and len(inst) and inst.max() >= 0 else None
        )
        try:  # the dataset sets these dims: check them before allocating
            fc.check()
        except ClipFieldsError as e:
            raise DatasetError(
                f"the dataset asks for a field that cannot be built: {e} (text_dim comes from "
                "its text_embeddings, clip_dim from its view_embeddings, num_instances from its "
                "largest instance id)"
            ) from None
        fc.check(training=True, batch_size=cfg.batch_size)  # and the memory training takes
        self.field_config = fc
        self.precision = resolve_precision(cfg.precision)
        torch.manual_seed(cfg.seed)
        self.model = ClipField(fc, bounds=np.asarray(ds.bounds, dtype=np.float32))
        self.model.bf16 = self.precision == "bf16"
        #: fp32 only: the contrastive heads and their losses run as one exact autograd Function
        #: (:mod:`clipfields.field.fused`); False runs the plain path (head outputs, then the
        #: losses, autograd through both). Same losses and gradients to float tolerance.
        self.fused_heads = self.precision == "fp32"
        self.optimizers = make_optimizers(self.model, cfg)

        heldout = set(ds.meta.get("heldout_frames") or [])
        frame = ds.points["frame"]
        is_held = np.isin(frame, list(heldout)) if heldout else np.zeros(len(frame), bool)
        self.train_idx = np.nonzero(~is_held)[0]
        self.heldout_idx = np.nonzero(is_held)[0]
        P = ds.points
        self.data = {
            "xyz": torch.from_numpy(np.ascontiguousarray(P["xyz"], dtype=np.float32)),
            "label": torch.from_numpy(P["label"].astype(np.int64)),
            "confidence": torch.from_numpy(P["confidence"].astype(np.float32)),
            "instance": torch.from_numpy(P["instance"].astype(np.int64)),
            "distance": torch.from_numpy(P["distance"].astype(np.float32)),
            "view": torch.from_numpy(P["view"].astype(np.int64)),
        }
        self.label_embeddings = torch.from_numpy(np.asarray(ds.text_embeddings, np.float32))
        self.view_embeddings = (
            torch.from_numpy(np.asarray(ds.view_embeddings, np.float32)) if ds.has_visual else None
        )
        self.sampler = BatchSampler(len(self.train_idx), cfg.batch_size, cfg.seed)
        self._train_idx_t = torch.from_numpy(self.train_idx.astype(np.int64))
        self.step = 0

    @property
    def table_optimizer(self) -> str:
        return _opt_kind(self.optimizers["table"])

    def batch(self, step: int) -> dict:
        """The tensors of batch ``step`` (``{name: [B, ...]}``)."""
        idx = self._train_idx_t[self.sampler.indices(step)]
        return {k: v[idx] for k, v in self.data.items()}

    def losses(self, out: dict, b: dict) -> dict:
        """Per-objective losses (scalars) of head outputs ``out`` on batch ``b``."""
        m = self.model
        ls = {
            "semantic": semantic_loss(
                out["semantic"],
                self.label_embeddings,
                b["label"],
                b["confidence"],
                m.logit_scale("semantic"),
            )  # fmt: skip
        }
        if "visual" in out:
            ls["visual"] = visual_loss(
                out["visual"], self.view_embeddings, b["view"], b["distance"],
                m.logit_scale("visual"),
            )  # fmt: skip
        if "instance" in out:
            ls["instance"] = instance_loss(out["instance"], b["instance"], self.cfg.instance_alpha)
        return ls

    def fused_losses(self, f: torch.Tensor, b: dict) -> dict:
        """:meth:`losses` of the heads on grid features ``f [B, L*F]`` (float32), the semantic
        and visual heads each fused with its loss
        (:func:`clipfields.field.fused.fused_contrastive_loss`: their ``[B, D]`` outputs are
        never formed); the instance head, if any, runs plainly."""
        m = self.model
        ls = {
            "semantic": fused_contrastive_loss(
                f,
                m.heads["semantic"],
                self.label_embeddings,
                b["label"],
                b["confidence"],
                m.logit_scale("semantic"),
            )  # fmt: skip
        }
        if "visual" in m.heads:
            ls["visual"] = fused_contrastive_loss(
                f, m.heads["visual"], self.view_embeddings, b["view"], torch.exp(-b["distance"]),
                m.logit_scale("visual"),
            )  # fmt: skip
        if "instance" in m.heads:
            out = m.decode(f, ["instance"])
            ls["instance"] = instance_loss(out["instance"], b["instance"], self.cfg.instance_alpha)
        return ls

    def train_step(self, b: dict, timings: dict | None = None, clock=time.perf_counter) -> dict:
        """One optimisation step on batch ``b``; returns ``{objective: loss float, "total"}``.

        The graph is cut at the grid features so the stages can be timed: grid forward, heads
        forward, losses, heads+losses backward, grid backward, optimiser steps (seconds added to
        ``timings[stage]`` when given; ``clock`` e.g. ``time.process_time`` for CPU seconds).
        With :attr:`fused_heads` the heads' forward and their losses are one stage, counted as
        ``heads_fwd`` (``losses`` is then 0).
        """
        t = [clock()]
        for opt in self.optimizers.values():
            opt.zero_grad()  # torch Adam: set_to_none (the C++ grid then reuses its buffer)
        feats = self.model.encode(b["xyz"])
        t.append(clock())
        f = feats.detach().requires_grad_()
        if self.fused_heads and not self.model.bf16:
            ls = self.fused_losses(f, b)
            t.append(clock())
        else:
            out = self.model.decode_train(f)  # bf16 outputs in bf16 mode
            t.append(clock())
            ls = self.losses(out, b)
        total = sum(ls.values())
        t.append(clock())
        total.backward()
        t.append(clock())
        feats.backward(f.grad)
        t.append(clock())
        for opt in self.optimizers.values():
            opt.step()
        t.append(clock())
        if timings is not None:
            names = ("grid_fwd", "heads_fwd", "losses", "heads_bwd", "grid_bwd", "optimizer")
            for name, a, z in zip(names, t, t[1:], strict=False):
                timings[name] = timings.get(name, 0.0) + (z - a)
        res = {k: float(v.detach()) for k, v in ls.items()}
        res["total"] = float(total.detach())
        return res

    @torch.no_grad()
    def accuracy(self, idx: np.ndarray, limit: int = 20000, chunk: int = 8192) -> float | None:
        """Label accuracy (argmax of cosine similarity over the vocabulary) on points ``idx``
        (an evenly spaced subset of at most ``limit``)."""
        if len(idx) == 0:
            return None
        if len(idx) > limit:
            idx = idx[np.linspace(0, len(idx) - 1, limit).astype(np.int64)]
        t = torch.from_numpy(idx.astype(np.int64))
        bank = torch.nn.functional.normalize(self.label_embeddings, dim=-1)
        correct = 0
        for s in range(0, len(t), chunk):
            j = t[s : s + chunk]
            sem = self.model(self.data["xyz"][j], heads=["semantic"])["semantic"]
            pred = (torch.nn.functional.normalize(sem, dim=-1) @ bank.T).argmax(1)
            correct += int((pred == self.data["label"][j]).sum())
        return correct / len(t)

    # -------------------------------------------------------------------- state for resume

    def optimizer_state(self) -> tuple[dict, dict]:
        """``(tensors, json_tree)`` of both optimisers' state dicts."""
        tensors: dict = {}
        tree = {k: _flatten(o.state_dict(), k, tensors) for k, o in self.optimizers.items()}
        return tensors, tree

    def load_optimizer_state(self, tensors: dict, tree: dict) -> None:
        for k, o in self.optimizers.items():
            o.load_state_dict(_unflatten(tree[k], tensors))


# ----------------------------------------------------------------------------- run folder I/O


def _tmp_safetensors(path: Path, tensors: dict, metadata: dict) -> tuple[str, str]:
    """Write a safetensors temp file beside ``path``; returns ``(tmp path, sha256)``."""
    tmp = temp_file_beside(path)
    try:
        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp, metadata=metadata)
        fix_mode(tmp)  # save_file recreates the file: give it a normal mode, not mkstemp's 0600
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        return tmp, sha256_file(Path(tmp))
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _model_metadata(run_cfg: dict, step: int) -> dict:
    return {
        "format": "clipfields-run",
        "run_version": str(RUN_VERSION),
        "step": str(step),
        "vocabulary": json.dumps(run_cfg["vocabulary"]),
        "encoders": json.dumps(run_cfg["encoders"]),
        "field": json.dumps(run_cfg["field"]),
    }


def save_checkpoint(tr: Trainer, run_dir: Path, run_cfg: dict, extra_state: dict) -> None:
    """Write a checkpoint so that a kill at any moment leaves a resumable run.

    Order: the model and optimizer go to fsynced temp files; the optimizer's safetensors
    metadata carries the complete new state (step, RNG, the model's sha256 and its temp file's
    name). Renaming the optimizer into place is the commit point. Then the model is renamed and
    ``state.json`` / ``config.json`` are written. A kill after the commit point is rolled
    forward by :func:`recover_checkpoint`; a kill before it leaves the previous checkpoint.
    """
    step = tr.step
    model_t = {k: v.detach() for k, v in tr.model.state_dict().items()}
    model_t["label_embeddings"] = tr.label_embeddings
    opt_t, opt_tree = tr.optimizer_state()
    tmps = []
    try:
        m_tmp, m_sha = _tmp_safetensors(
            run_dir / MODEL_FILE, model_t, _model_metadata(run_cfg, step)
        )
        tmps.append(m_tmp)
        state = {
            "run_version": RUN_VERSION,
            "step": step,
            "optimizers": opt_tree,
            "optimizer_kinds": {k: _opt_kind(o) for k, o in tr.optimizers.items()},
            "rng": {
                "sampler": tr.sampler.state(step),
                "torch_cpu": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
            },
            "sha256": {MODEL_FILE: m_sha},
            "model_tmp": Path(m_tmp).name,
            **extra_state,
        }
        o_meta = {"step": str(step), "run_version": str(RUN_VERSION), "state": json.dumps(state)}
        o_tmp, o_sha = _tmp_safetensors(run_dir / OPTIM_FILE, opt_t, o_meta)
        tmps.append(o_tmp)
    except BaseException:
        for t in tmps:
            Path(t).unlink(missing_ok=True)
        raise
    os.replace(o_tmp, run_dir / OPTIM_FILE)  # commit point
    os.replace(m_tmp, run_dir / MODEL_FILE)
    state["sha256"][OPTIM_FILE] = o_sha
    atomic_write_json(run_dir / STATE_FILE, state)
    run_cfg["step"] = step
    atomic_write_json(run_dir / CONFIG_FILE, run_cfg)


# ----------------------------------------------------------------------------- stopping


class TrainingStopped(KeyboardInterrupt):
    """Training stopped by SIGINT/SIGTERM (:class:`StopRequest`): the step it reached and the
    step of the checkpoint the run folder now holds (None: none could be written).

    A :class:`KeyboardInterrupt`, so code that handles Ctrl-C handles it too.
    """

    def __init__(self, signum: int, run_dir: Path, step: int, saved_step: int | None,
                 target: int | None):  # fmt: skip
        super().__init__(signum)
        self.signum, self.run_dir, self.step = signum, Path(run_dir), step
        self.saved_step, self.target = saved_step, target


class Terminated(KeyboardInterrupt):
    """SIGTERM raised as an exception (see :class:`StopRequest` and ``clipfields.commands``),
    so ``finally`` blocks and temp-file cleanup run as for Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


class StopRequest:
    """While active (main thread only), SIGINT and SIGTERM do not interrupt training mid-step:
    the first one is recorded in ``signum`` and the training loop stops after the current
    step, writes a checkpoint and raises :class:`TrainingStopped`; a second one interrupts at
    once (:class:`KeyboardInterrupt` / :class:`Terminated`; temp files of a checkpoint being
    written are removed on the way out). Previous handlers are restored on exit."""

    def __init__(self):
        self.signum: int | None = None
        self._old: dict = {}

    def _handler(self, signum, frame):
        if self.signum is not None:  # asked twice: stop now
            raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)
        self.signum = signum

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}


def is_disk_full(e: BaseException) -> bool:
    """Whether ``e`` is a full disk (or quota): ``OSError`` ENOSPC/EDQUOT, or safetensors'
    own error for it (it reports I/O errors as ``SafetensorError`` text)."""
    import errno

    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(e)
    return "No space left on device" in text or "StorageFull" in text or "Disk quota" in text


def _warn_unsaved(run_dir: Path, step: int, saved_step: int | None, e: BaseException) -> None:
    import sys

    kept = f"it still holds step {saved_step}" if saved_step is not None else "no checkpoint yet"
    print(
        f"warning: {run_dir}: no space left on device: the checkpoint of step {step} was not "
        f"written ({kept}); training goes on and retries at the next checkpoint and the end",
        file=sys.stderr,
    )


#: Seconds :func:`save_final` waits before each retry of a final save that hit a full disk
#: (``$CLIPFIELDS_SAVE_RETRY_WAITS``, comma-separated, overrides it; empty: no retry).
SAVE_RETRY_WAITS = (2.0, 10.0)
RETRY_ENV = "CLIPFIELDS_SAVE_RETRY_WAITS"
#: Environment variable naming where :func:`save_final` rescues a run it cannot save in place
#: (default: ``<system temp dir>/clipfields-rescue``).
RESCUE_ENV = "CLIPFIELDS_RESCUE_DIR"


def save_final(tr: Trainer, run_dir: Path, run_cfg: dict, extra_state: dict,
               saved_step: int | None = None) -> None:  # fmt: skip
    """The final checkpoint, so a full disk does not throw the training away: retried after
    :data:`SAVE_RETRY_WAITS` (temp files of each failed try removed); if the disk is still
    full, the whole run (config, weights, optimizer, state, scene) is written to a rescue
    folder on another file system (:data:`RESCUE_ENV`, else the system temp dir) and a
    :class:`RunError` says where, what the run folder still holds and how to go on."""
    import sys

    waits = SAVE_RETRY_WAITS
    if os.environ.get(RETRY_ENV) is not None:
        try:
            waits = tuple(float(w) for w in os.environ[RETRY_ENV].split(",") if w.strip())
        except ValueError:
            raise ClipFieldsError(
                f"${RETRY_ENV} must be comma-separated seconds, got {os.environ[RETRY_ENV]!r}"
            ) from None
    last = None
    for wait in (*waits, None):
        try:
            save_checkpoint(tr, run_dir, run_cfg, extra_state)
            return
        except Exception as e:
            if not is_disk_full(e):
                raise
            last = e
        if wait is not None:
            print(
                f"warning: {run_dir}: no space left on device writing the final checkpoint "
                f"(step {tr.step}); retrying in {wait:g} s (free some space)",
                file=sys.stderr,
            )
            time.sleep(wait)
    kept = (f"still holds the checkpoint of step {saved_step}" if saved_step is not None
            else "holds no checkpoint")  # fmt: skip
    try:
        rescue = _rescue_run(tr, run_dir, run_cfg, extra_state)
    except Exception as e:
        raise RunError(
            f"{run_dir}: no space left on device writing the final checkpoint (step {tr.step}; "
            f"{last}), nor room to rescue it elsewhere ({e}); the run folder {kept}"
        ) from None
    done = "finished" if run_cfg.get("finished") else f"step {tr.step}"
    raise RunError(
        f"{run_dir}: no space left on device writing the final checkpoint (step {tr.step}), "
        f"tried {len(waits) + 1} times; the run folder {kept}. The {done} run was "
        f"saved whole to {rescue} instead: use it there (e.g. `clipfields query {rescue} ...`), "
        f"or free space and move it back: `rm -r {run_dir} && mv {rescue} {run_dir}`"
    )


def _rescue_run(tr: Trainer, run_dir: Path, run_cfg: dict, extra_state: dict) -> Path:
    """Write the run (checkpoint, config, scene) to a new folder beside the system's temp
    files; returns it."""
    import tempfile

    root = Path(os.environ.get(RESCUE_ENV) or Path(tempfile.gettempdir()) / "clipfields-rescue")
    root.mkdir(parents=True, exist_ok=True)
    dest = Path(tempfile.mkdtemp(prefix=f"{run_dir.name}-step{tr.step}-", dir=root))
    try:
        scene = run_dir / SCENE_FILE
        if not scene.is_file() and run_cfg.get("dataset"):
            scene = Path(run_cfg["dataset"]) / SCENE_FILE
        if scene.is_file():
            shutil.copyfile(scene, dest / SCENE_FILE)
        cfg = dict(run_cfg, rescued_from=str(run_dir.resolve()))
        save_checkpoint(tr, dest, cfg, extra_state)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return dest


def recover_checkpoint(run_dir: str | Path) -> bool:
    """Finish a checkpoint whose writing was interrupted after its commit point.

    If ``optimizer.safetensors`` carries a newer state than ``state.json`` (the run was killed
    between the renames of :func:`save_checkpoint`), the model temp file it names is renamed into
    place (when the final model is not already the one it records) and ``state.json`` and
    ``config.json`` are brought up to that step. Orphaned checkpoint temp files are removed.
    Returns True if anything was rolled forward.

    Raises:
        RunError: the checkpoint's model can be found neither in place nor as its temp file.
    """
    from safetensors import safe_open

    run_dir = Path(run_dir)
    opath, mpath = run_dir / OPTIM_FILE, run_dir / MODEL_FILE
    rolled = False
    if opath.is_file():
        try:
            with safe_open(str(opath), framework="pt") as f:
                emb = json.loads((f.metadata() or {}).get("state", "null"))
        except Exception:  # unreadable optimizer file: resume reports it properly
            emb = None
        try:
            st = _read_json(run_dir / STATE_FILE) if (run_dir / STATE_FILE).exists() else None
        except ClipFieldsError:
            st = None
        if isinstance(emb, dict) and (st is None or st.get("step") != emb.get("step")):
            want = emb["sha256"][MODEL_FILE]
            if not (mpath.is_file() and sha256_file(mpath) == want):
                mtmp = run_dir / emb.get("model_tmp", "")
                if not (emb.get("model_tmp") and mtmp.is_file() and sha256_file(mtmp) == want):
                    raise RunError(
                        f"{run_dir}: the checkpoint of step {emb.get('step')} lost its model "
                        "file; it cannot be recovered"
                    )
                os.replace(mtmp, mpath)
            emb["sha256"][OPTIM_FILE] = sha256_file(opath)
            atomic_write_json(run_dir / STATE_FILE, emb)
            cfg_path = run_dir / CONFIG_FILE
            if cfg_path.exists():
                cfg = _read_json(cfg_path)
                cfg["step"] = emb["step"]
                atomic_write_json(cfg_path, cfg)
            rolled = True
    # Temp files of interrupted writes: ours, and safetensors' own (``save_file`` writes a
    # ``.tmpXXXXXX`` beside its target and renames it).
    for pattern in (f".{MODEL_FILE}.*.tmp", f".{OPTIM_FILE}.*.tmp", ".tmp*"):
        for t in run_dir.glob(pattern):
            if t.is_file():
                t.unlink(missing_ok=True)
    return rolled


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise RunError(f"{path}: missing (not a clipfields run folder, or the run never saved)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{path}: corrupt JSON ({e})") from None


def _check_version(cfg: dict, path: Path) -> None:
    if not isinstance(cfg, dict):
        raise RunError(f"{path}: corrupt (the top level is not a JSON object)")
    v = cfg.get("run_version")
    if v != RUN_VERSION:
        raise RunError(
            f"{path}: run format version {v!r}, this clipfields reads {RUN_VERSION}; "
            "retrain with `clipfields train`"
        )


def _load_safetensors(path: Path) -> tuple[dict, dict]:
    if not path.is_file():
        raise RunError(f"{path}: missing (the run has no saved weights)")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        return load_file(str(path)), meta
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise RunError(f"{path}: unreadable, truncated or corrupt ({e})") from None


def read_run_config(run_dir: str | Path) -> dict:
    """``config.json`` of a run folder, version-checked (raises :class:`RunError`)."""
    path = Path(run_dir) / CONFIG_FILE
    cfg = _read_json(path)
    _check_version(cfg, path)
    return cfg


def _saved_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` of a safetensors file, read from its header alone."""
    if not path.is_file():
        raise RunError(f"{path}: missing (the run has no saved weights)")
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise RunError(f"{path}: unreadable, truncated or corrupt ({e})") from None


def _check_shapes_before_allocating(fc: FieldConfig, tensors: dict, run_dir: Path) -> None:
    """Refuse a config whose field does not match the saved weights *before* building it (an
    absurd size in a damaged config.json must not be allocated): every parameter's shape
    (:meth:`FieldConfig.tensor_shapes`) against the tensor (or shape) saved under its name."""
    try:
        want = fc.tensor_shapes()
    except (TypeError, ValueError, OverflowError) as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
    for name, shape in want.items():
        t = tensors.get(name)
        got = None if t is None else tuple(getattr(t, "shape", t))
        if got != shape:
            raise RunError(
                f"{run_dir / CONFIG_FILE}: the field config and {MODEL_FILE} do not match: the "
                f"config asks for {name} of shape {shape}, the weights hold {got}; the config "
                "or the weights are damaged"
            )


def check_field_files(run_dir: str | Path, cfg: dict | None = None) -> FieldConfig:
    """Check, without loading the weights, that a run's (or an exported memory's) field config
    and ``model.safetensors`` header agree (what :func:`load_field` would refuse): the version,
    a parseable field config, the hash table's shape. Returns the :class:`FieldConfig`.

    Raises:
        RunError: naming ``config.json`` or ``model.safetensors``.
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir) if cfg is None else cfg
    wpath = run_dir / MODEL_FILE
    if not wpath.is_file():
        raise RunError(f"{wpath}: missing (the run has no saved weights)")
    try:
        with safe_open(str(wpath), framework="pt") as f:
            meta = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise RunError(f"{wpath}: unreadable, truncated or corrupt ({e})") from None
    if meta.get("run_version") != str(RUN_VERSION):
        raise RunError(
            f"{wpath}: run format version {meta.get('run_version')!r}, expected {RUN_VERSION}"
        )
    try:
        fc = FieldConfig.from_dict(cfg["field"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
    try:
        fc.check()  # sane ranges first: the error names the field (FieldConfig.hidden)
    except ClipFieldsError as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: {e}") from None
    _check_shapes_before_allocating(fc, shapes, run_dir)  # before any field is built
    if "label_embeddings" not in shapes:
        raise RunError(f"{wpath}: no label_embeddings")
    meta_fc = FieldConfig.from_dict(fc.to_dict() | {"backend": "torch"})
    with torch.device("meta"):  # shapes only, nothing allocated
        want = {k: tuple(v.shape) for k, v in ClipField(meta_fc).state_dict().items()}
    got = {k: v for k, v in shapes.items() if k != "label_embeddings"}
    if want != got:
        bad = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        raise RunError(
            f"{wpath}: weights do not match config.json ({', '.join(bad[:4])}: "
            f"{[got.get(k) for k in bad[:4]]} stored, {[want.get(k) for k in bad[:4]]} expected)"
        )
    return fc


def load_field(run_dir: str | Path, backend: str = "auto") -> tuple[ClipField, dict]:
    """Load a trained field from its run folder alone.

    Args:
        run_dir: the run folder written by :func:`train`.
        backend: hash grid backend for inference (``"auto"``, ``"cpp"``, ``"torch"``).

    Returns:
        ``(field, config)``: the :class:`ClipField` in eval mode (float32, CPU; ``field.bf16``
        False) and ``config.json`` as a dict with, in addition, ``config["label_embeddings"]``
        (``[L, Dt] float32`` tensor, row ``i`` = ``config["vocabulary"][i]``).

    Raises:
        RunError: missing/corrupt ``config.json``, wrong run version, missing or truncated
            ``model.safetensors``, or weights that do not match the config.
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    wpath = run_dir / MODEL_FILE
    if not wpath.is_file() and _never_checkpointed(run_dir):
        raise RunError(
            f"{run_dir}: the run stopped before its first checkpoint, so it has no weights yet; "
            "resume its training (train(..., resume=True))"
        )
    tensors, meta = _load_safetensors(wpath)
    if meta.get("run_version") != str(RUN_VERSION):
        raise RunError(
            f"{wpath}: run format version {meta.get('run_version')!r}, expected {RUN_VERSION}"
        )
    try:
        fc = FieldConfig.from_dict(cfg["field"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
    fc.backend = backend
    try:  # sane ranges and the memory it would take, before building anything
        fc.check()
    except ClipFieldsError as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: {e}") from None
    _check_shapes_before_allocating(fc, tensors, run_dir)
    field_ = ClipField(fc)
    label_embeddings = tensors.pop("label_embeddings", None)
    if label_embeddings is None:
        raise RunError(f"{wpath}: no label_embeddings")
    try:
        field_.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise RunError(f"{wpath}: weights do not match config.json ({e})") from None
    field_.eval()
    out = dict(cfg)
    out["label_embeddings"] = label_embeddings
    return field_, out


def _is_temp_name(name: str) -> bool:
    """A temp file of an interrupted atomic write: ours (``.NAME.XXXX.tmp``) or safetensors'
    own (``.tmpXXXXXX``)."""
    return (name.startswith(".") and name.endswith(".tmp")) or name.startswith(".tmp")


def _never_checkpointed(run_dir: Path) -> bool:
    """True for a run folder whose training started but never wrote a checkpoint."""
    return (
        (run_dir / CONFIG_FILE).is_file()
        and not (run_dir / STATE_FILE).exists()
        and not (run_dir / OPTIM_FILE).exists()
        and _is_unstarted(run_dir)
    )


def _is_unstarted(run_dir: Path) -> bool:
    """True if ``run_dir`` holds only the config of a run that never saved a checkpoint."""
    try:
        return _read_json(run_dir / CONFIG_FILE).get("step", 0) == 0
    except ClipFieldsError:
        return False


def _copy_scene(dataset_dir: Path | None, run_dir: Path) -> None:
    if dataset_dir is None:
        return
    src = dataset_dir / SCENE_FILE
    if not src.is_file():
        return
    tmp = temp_file_beside(run_dir / SCENE_FILE)
    try:
        shutil.copyfile(src, tmp)
        os.replace(tmp, run_dir / SCENE_FILE)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ----------------------------------------------------------------------------- train()


def train(
    dataset_dir: str | Path | None,
    run_dir: str | Path,
    config: TrainConfig | None = None,
    field_config: FieldConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    dataset: PointDataset | None = None,
) -> TrainResult:
    """Train a field on a dataset folder and write (or continue) a run folder.

    Args:
        dataset_dir: the dataset folder (:func:`clipfields.dataset.load_dataset`); on resume
            None means the one recorded in ``config.json``.
        run_dir: the run folder to create (must be empty or absent) or, with ``resume``, to
            continue.
        config: hyper-parameters. On resume only ``steps``, ``minutes`` and
            ``checkpoint_every`` are taken from it (the rest is the run's own).
        field_config: grid/hidden/backend of a new run (default: the paper's).
        resume: continue from the run's last checkpoint.
        progress: show a tqdm bar on stderr (hidden off a TTY).
        dataset: an in-memory dataset to use instead of reading ``dataset_dir``.

    Returns:
        a :class:`TrainResult`.
    """
    from tqdm import tqdm

    run_dir = Path(run_dir)
    state = None
    if resume and _never_checkpointed(run_dir):
        # stopped before its first checkpoint: nothing to resume, so start it afresh with the
        # run's own settings (what resuming it would have continued)
        run_cfg = read_run_config(run_dir)
        try:
            config0 = TrainConfig.from_dict(run_cfg["train"])
            fc0 = FieldConfig.from_dict(run_cfg["field"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RunError(f"{run_dir / CONFIG_FILE}: bad train/field config ({e})") from None
        if config is not None:
            config0.steps, config0.minutes = config.steps, config.minutes
            config0.checkpoint_every = config.checkpoint_every
        if field_config is not None:
            fc0.backend = field_config.backend
        config, field_config, resume = config0, fc0, False
        if dataset_dir is None:
            dataset_dir = run_cfg.get("dataset")
    if resume:
        recover_checkpoint(run_dir)
        run_cfg = read_run_config(run_dir)
        state = _read_json(run_dir / STATE_FILE)
        _check_version(state, run_dir / STATE_FILE)
        cfg = TrainConfig.from_dict(run_cfg["train"])
        if config is not None:
            cfg.steps, cfg.minutes = config.steps, config.minutes
            cfg.checkpoint_every = config.checkpoint_every
        try:
            fc = FieldConfig.from_dict(run_cfg["field"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
        if field_config is not None:
            fc.backend = field_config.backend
        cfg.precision = run_cfg.get("precision", cfg.precision)
        if dataset_dir is None:
            dataset_dir = run_cfg.get("dataset")
    else:
        cfg = config or TrainConfig()
        fc = field_config or FieldConfig()
        if run_dir.exists():
            # Allowed: a `dataset/` folder (`clipfields build`), and what a run stopped before
            # its first checkpoint leaves (config.json at step 0, the scene copy, temp files):
            # nothing to resume, so it starts afresh without hand cleanup.
            if (run_dir / STATE_FILE).exists() or (run_dir / OPTIM_FILE).exists():
                raise RunError(f"{run_dir}: already holds a run; pass resume=True or a new folder")
            left = {p.name for p in run_dir.iterdir()} - {"dataset"}
            temps = {n for n in left if _is_temp_name(n)}
            kept = left - temps
            if kept - {CONFIG_FILE, SCENE_FILE, "cache"} or (kept and not _is_unstarted(run_dir)):
                raise RunError(f"{run_dir}: exists and is not empty; choose a new run folder")
            for n in temps:
                (run_dir / n).unlink(missing_ok=True)
    cfg.check()
    try:
        fc.check()
    except ClipFieldsError as e:
        if resume:  # the values come from the run's own config.json
            raise RunError(f"{run_dir / CONFIG_FILE}: {e}") from None
        raise
    if resume:  # the run's config against its saved weights, before building anything
        _check_shapes_before_allocating(fc, _saved_shapes(run_dir / MODEL_FILE), run_dir)
    dataset_path = Path(dataset_dir).resolve() if dataset_dir is not None else None
    if dataset is None:
        if dataset_path is None:
            raise ClipFieldsError("no dataset given")
        dataset = load_dataset(dataset_path)

    with deterministic_mode(), StopRequest() as stop:
        tr = Trainer(dataset, cfg, fc)
        if resume:
            if tr.field_config.to_dict() | {"backend": ""} != fc.to_dict() | {"backend": ""}:
                raise RunError(f"{run_dir}: the dataset no longer matches the run's field")
            if list(dataset.vocabulary) != run_cfg["vocabulary"]:
                raise RunError(f"{run_dir}: the dataset's vocabulary differs from the run's")
            _resume_into(tr, run_dir, state)
            run_cfg["train"] = cfg.to_dict()
            run_cfg["finished"] = False
            atomic_write_json(run_dir / CONFIG_FILE, run_cfg)
        else:
            run_dir.mkdir(parents=True, exist_ok=True)
            meta = dataset.meta
            run_cfg = {
                "clipfields_version": __version__,
                "run_version": RUN_VERSION,
                "field": tr.field_config.to_dict(),
                "train": cfg.to_dict(),
                "precision": tr.precision,
                "dataset": None if dataset_path is None else str(dataset_path),
                "encoders": {"text": meta.get("text_encoder"), "clip": meta.get("clip")},
                "vocabulary": list(dataset.vocabulary),
                "text_prompts": list(meta.get("text_prompts") or dataset.vocabulary),
                "background": meta.get("background"),
                "num_points": len(dataset),
                "heldout_frames": list(meta.get("heldout_frames") or []),
                "step": 0,
                "finished": False,
            }
            atomic_write_json(run_dir / CONFIG_FILE, run_cfg)
            _copy_scene(dataset_path, run_dir)
        backend = tr.model.grid.backend
        start_step = tr.step
        target = cfg.steps if cfg.steps is not None else math.inf
        deadline = time.monotonic() + cfg.minutes * 60 if cfg.minutes is not None else math.inf
        t_start = time.monotonic()
        step_seconds, history, last = 0.0, [], {"total": float("nan")}
        bar = tqdm(
            total=None if target == math.inf else int(target),
            initial=start_step,
            unit="step",
            disable=None if progress else True,
            dynamic_ncols=True,
        )
        saved_step = state["step"] if state is not None else None
        with bar:
            while tr.step < target and time.monotonic() < deadline and not stop.signum:
                t0 = time.perf_counter()
                last = tr.train_step(tr.batch(tr.step))
                step_seconds += time.perf_counter() - t0
                tr.step += 1
                history.append(last["total"])
                done = tr.step - start_step
                pps = done * cfg.batch_size / max(step_seconds, 1e-9)
                post = {"loss": f"{last['total']:.4f}", "pts/s": f"{pps:,.0f}"}
                if deadline != math.inf:
                    post["left"] = f"{max(deadline - time.monotonic(), 0):.0f}s"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
                if cfg.checkpoint_every and tr.step % cfg.checkpoint_every == 0:
                    try:
                        save_checkpoint(tr, run_dir, run_cfg, {"train_seconds": step_seconds})
                        saved_step = tr.step
                    except Exception as e:
                        if not is_disk_full(e):
                            raise
                        _warn_unsaved(run_dir, tr.step, saved_step, e)
        if stop.signum:  # SIGINT/SIGTERM: checkpoint where the loop stopped (between steps)
            saved = saved_step == tr.step
            if not saved:
                try:
                    save_checkpoint(tr, run_dir, run_cfg, {"train_seconds": step_seconds})
                    saved, saved_step = True, tr.step
                except Exception as e:
                    if not is_disk_full(e):
                        raise
            raise TrainingStopped(stop.signum, run_dir, tr.step, saved_step, int(target)
                                  if target != math.inf else None)  # fmt: skip
        stopped_by = "steps" if tr.step >= target else "time"
        train_acc = tr.accuracy(tr.train_idx)
        held_acc = tr.accuracy(tr.heldout_idx)
        seconds = time.monotonic() - t_start
        done = tr.step - start_step
        result = TrainResult(
            run_dir=run_dir,
            start_step=start_step,
            step=tr.step,
            seconds=seconds,
            points_per_s=done * cfg.batch_size / step_seconds if step_seconds else 0.0,
            final_loss=last["total"],
            smoothed_loss=float(np.mean(history[-10:])) if history else float("nan"),
            losses=last,
            precision=tr.precision,
            backend=backend,
            table_optimizer=tr.table_optimizer,
            train_accuracy=train_acc,
            heldout_accuracy=held_acc,
            finished=True,
            stopped_by=stopped_by,
            history=history,
        )
        run_cfg["finished"] = True
        run_cfg["summary"] = {
            k: v for k, v in asdict(result).items() if k not in ("history", "run_dir")
        }
        save_final(tr, run_dir, run_cfg, {"train_seconds": step_seconds}, saved_step)
        return result


def _resume_into(tr: Trainer, run_dir: Path, state: dict) -> None:
    step = int(state["step"])
    mpath, opath = run_dir / MODEL_FILE, run_dir / OPTIM_FILE
    for p in (mpath, opath):
        want = state.get("sha256", {}).get(p.name)
        if p.is_file() and want and sha256_file(p) != want:
            raise RunError(
                f"{p}: does not match {STATE_FILE} (the run was killed while checkpointing?); "
                "the checkpoint cannot be resumed"
            )
    tensors, meta = _load_safetensors(mpath)
    tensors.pop("label_embeddings", None)
    if meta.get("step") != str(step):
        raise RunError(f"{mpath}: step {meta.get('step')} but {STATE_FILE} says {step}")
    try:
        tr.model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise RunError(f"{mpath}: weights do not match the run config ({e})") from None
    opt_t, ometa = _load_safetensors(opath)
    if ometa.get("step") != str(step):
        raise RunError(f"{opath}: step {ometa.get('step')} but {STATE_FILE} says {step}")
    kinds = {k: _opt_kind(o) for k, o in tr.optimizers.items()}
    if state.get("optimizer_kinds") != kinds:
        raise RunError(
            f"{run_dir}: saved with optimizers {state.get('optimizer_kinds')}, this install "
            f"uses {kinds}; resuming would not reproduce the run"
        )
    tr.load_optimizer_state(opt_t, state["optimizers"])
    rng = state.get("rng", {}).get("torch_cpu")
    if rng:
        torch.set_rng_state(torch.from_numpy(np.frombuffer(base64.b64decode(rng), np.uint8).copy()))
    tr.step = step
