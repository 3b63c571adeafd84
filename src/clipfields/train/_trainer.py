"""The in-memory trainer: the batch sampler (batch ``k`` a pure function of ``(seed, k)``), the
optimisers and :class:`Trainer` (a field, its optimisers, the dataset as tensors; one
optimisation step, label accuracy, the optimisers' state as tensors + a JSON tree). Nothing here
reads or writes files; run folders are :mod:`clipfields.train._checkpoint`'s.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from clipfields.dataset import PointDataset
from clipfields.errors import ClipFieldsError, DatasetError
from clipfields.field.fused import fused_contrastive_loss
from clipfields.field.losses import instance_loss, semantic_loss, visual_loss
from clipfields.field.model import ClipField, FieldConfig
from clipfields.field.optim import TableAdam
from clipfields.train._config import TrainConfig, resolve_precision

#: The most categories :func:`torch.multinomial` draws from (2**24); a weighted sampler over
#: more points draws by inverse CDF instead (a 1,000-frame capture with every frame labelled
#: has more).
_MULTINOMIAL_MAX = 1 << 24


class BatchSampler:
    """Batches of point indices, a pure function of ``(seed, step)``.

    The index stream is the concatenation of epochs of ``n`` indices each; epoch ``e`` is
    ``randperm(n)`` from a generator seeded with ``seed * 1_000_003 + e`` (every point once), or,
    with ``weights`` (``[n]``, >= 0), ``n`` draws with replacement in proportion to them from
    that generator. Batch ``k`` is positions ``[k*B, (k+1)*B)`` of the stream (crossing epoch
    boundaries when needed).
    """

    def __init__(self, n: int, batch_size: int, seed: int, weights=None):
        if n <= 0:
            raise ClipFieldsError("the dataset has no training points")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.weights = None if weights is None else torch.as_tensor(weights, dtype=torch.float64)
        self._cache: dict[int, torch.Tensor] = {}

    def _perm(self, epoch: int) -> torch.Tensor:
        if epoch not in self._cache:
            if len(self._cache) > 2:
                self._cache.pop(min(self._cache))
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            if self.weights is None:
                self._cache[epoch] = torch.randperm(self.n, generator=g)
            elif len(self.weights) <= _MULTINOMIAL_MAX:
                self._cache[epoch] = torch.multinomial(self.weights, self.n, replacement=True,
                                                       generator=g)  # fmt: skip
            else:  # torch.multinomial takes at most 2**24 categories: the same draw, by CDF
                cdf = torch.cumsum(self.weights, 0)
                u = torch.rand(self.n, generator=g, dtype=torch.float64) * cdf[-1]
                idx = torch.searchsorted(cdf, u, right=True)
                self._cache[epoch] = idx.clamp_(max=len(cdf) - 1)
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
            "kind": "epoch-permutation" if self.weights is None else "epoch-weighted-draws",
            "seed": self.seed,
            "n": self.n,
            "batch_size": self.batch_size,
            "epoch": epoch,
            "position": pos,
        }


def label_weights(labels: np.ndarray, balance: float) -> np.ndarray | None:
    """``[n] float64`` sampling weight of each training point, ``count(label) ** -balance``
    (``TrainConfig.label_balance``), or None for ``balance == 0`` (every point once an epoch):
    1 draws every label equally often, 0.5 a label in proportion to the root of its count."""
    if balance == 0:
        return None
    _, inv, counts = np.unique(np.asarray(labels), return_inverse=True, return_counts=True)
    return counts.astype(np.float64)[inv] ** -float(balance)


#: The heads whose losses use only the direction of their outputs (L2-normalised).
NORMALIZED_HEADS = ("semantic", "visual")


def make_optimizers(model: ClipField, cfg: TrainConfig) -> dict:
    """``{"table": TableAdam or torch Adam for grid.table, "heads": torch Adam for the rest}``.

    The table uses :class:`clipfields.field.optim.TableAdam` (lazy: only rows touched by the
    batch) when that module exists, else a fused torch Adam. The learned temperatures get no
    weight decay, nor do the :data:`NORMALIZED_HEADS` unless
    ``TrainConfig.decay_normalized_heads``. Two parameter groups either way (decayed, not).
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
    if cfg.decay_normalized_heads:  # the paper's training: every head decays
        groups = [
            {"params": list(model.heads.parameters()), "weight_decay": cfg.weight_decay},
            {"params": list(model.log_logit_scales.parameters()), "weight_decay": 0.0},
        ]
    else:  # the heads whose losses see only their outputs' direction do not decay
        free = [n for n in model.heads if n in NORMALIZED_HEADS]
        groups = [
            {"params": [p for n, h in model.heads.items() if n not in free
                        for p in h.parameters()], "weight_decay": cfg.weight_decay},
            {"params": [p for n in free for p in model.heads[n].parameters()]
             + list(model.log_logit_scales.parameters()), "weight_decay": 0.0},
        ]  # fmt: skip
    heads_opt = torch.optim.Adam(
        groups,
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


class Trainer:
    """Holds a field, its optimisers, the dataset as tensors and the batch sampler.

    Args:
        ds: the labelled points (see :class:`~clipfields.dataset.PointDataset`).
        cfg: training hyper-parameters.
        field_config: the field's grid, hidden width and backend; ``text_dim``, ``clip_dim`` and
            ``num_instances`` are taken from the dataset (``num_instances``: its largest id + 1,
            or the config's own when that is larger).
    """

    def __init__(self, ds: PointDataset, cfg: TrainConfig, field_config: FieldConfig | None = None):
        self.cfg = cfg
        fc = FieldConfig(**{**(field_config or FieldConfig()).__dict__})
        fc.text_dim = int(ds.text_embeddings.shape[1])
        fc.clip_dim = int(ds.view_embeddings.shape[1]) if ds.has_visual else None
        inst = ds.points["instance"]
        need = int(inst.max()) + 1 if len(inst) and inst.max() >= 0 else 0
        # a field config's own count is kept when it covers the dataset's ids (a field
        # fine-tuned on new points keeps its instance head)
        need = max(need, (field_config.num_instances or 0) if field_config else 0)
        fc.num_instances = need if cfg.instance_head and need else None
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
        #: the points the plateau rule scores (``TrainConfig.stop == "plateau"``): the held-out
        #: frames' points when the dataset has them, else ``val_points`` labelled points kept
        #: back from training (a seeded draw, at most 1/10 of them; drawn from the rows of
        #: the dataset's ``meta["validate_rows"]`` ``[first, end)`` when it names them: an
        #: update's news, :mod:`clipfields.update`); empty otherwise
        self.val_idx = np.zeros(0, np.int64)
        if cfg.stop == "plateau":
            self.val_idx, self.train_idx = validation_split(
                self.train_idx, self.heldout_idx, cfg.val_points, cfg.seed,
                rows=ds.meta.get("validate_rows"),
            )  # fmt: skip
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
        self.sampler = BatchSampler(len(self.train_idx), cfg.batch_size, cfg.seed,
                                    label_weights(P["label"][self.train_idx], cfg.label_balance))  # fmt: skip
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
            ls["instance"] = instance_loss(
                out["instance"], b["instance"], self.cfg.instance_alpha,
                self.cfg.instance_normalize,
            )  # fmt: skip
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
            ls["instance"] = instance_loss(
                out["instance"], b["instance"], self.cfg.instance_alpha,
                self.cfg.instance_normalize,
            )  # fmt: skip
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
    def predict(self, idx: np.ndarray, chunk: int = 8192) -> np.ndarray:
        """``[len(idx)] int64``: the label (row of the vocabulary) the semantic head gives
        points ``idx`` (argmax of cosine similarity)."""
        t = torch.from_numpy(np.asarray(idx, np.int64))
        bank = torch.nn.functional.normalize(self.label_embeddings, dim=-1)
        out = []
        for s in range(0, len(t), chunk):
            j = t[s : s + chunk]
            sem = self.model(self.data["xyz"][j], heads=["semantic"])["semantic"]
            out.append((torch.nn.functional.normalize(sem, dim=-1) @ bank.T).argmax(1))
        return torch.cat(out).numpy() if out else np.zeros(0, np.int64)

    def label_accuracy(self, idx: np.ndarray) -> float | None:
        """Mean per-label accuracy on points ``idx`` (each label present among them counts
        once, so a small object weighs as much as the floor), or None without points."""
        if len(idx) == 0:
            return None
        was = self.model.training
        self.model.eval()
        try:
            pred = self.predict(idx)
        finally:
            self.model.train(was)
        true = self.data["label"].numpy()[np.asarray(idx, np.int64)]
        labels = np.unique(true)
        return float(np.mean([np.mean(pred[true == k] == k) for k in labels]))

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


def validation_split(
    train_idx: np.ndarray, heldout_idx: np.ndarray, val_points: int, seed: int,
    rows=None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """``(val_idx, train_idx)``: the points the plateau rule scores and those left to train.

    With held-out points (the dataset's held-out frames) they are scored, evenly thinned to
    ``val_points``, and training keeps every other point. Without, ``min(val_points, n // 10)``
    of the ``n`` training points with an index in ``rows`` (``[first, end)``; None: all of
    them) are kept back (a draw seeded by ``seed``, sorted).
    """
    if len(heldout_idx):
        k = min(val_points, len(heldout_idx))
        pick = np.linspace(0, len(heldout_idx) - 1, k).round().astype(np.int64)
        return np.unique(heldout_idx[pick]), train_idx
    pool = np.arange(len(train_idx))
    if rows is not None:
        lo, hi = (int(v) for v in rows)
        pool = pool[(train_idx >= lo) & (train_idx < hi)]
    k = min(val_points, len(pool) // 10)
    if k == 0:
        return np.zeros(0, np.int64), train_idx
    rng = np.random.default_rng([seed, 0x7A1])
    sel = np.zeros(len(train_idx), bool)
    sel[pool[rng.choice(len(pool), k, replace=False)]] = True
    return train_idx[sel], train_idx[~sel]
