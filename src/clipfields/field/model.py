"""The CLIP-Field: hash grid encoding of world positions + one MLP head per objective.

``g(x, y, z)``: a world position (metres) is normalised to ``[0,1]^3`` by the scene bounds
(buffers ``bounds_min`` / ``bounds_max``, saved with the weights), encoded by the
multi-resolution hash grid (:class:`~clipfields.field.hashgrid.HashGrid`, ``[N,144]`` in the
paper's config) and decoded by separate two-layer MLP heads (``Linear(144, hidden), ReLU,
Linear(hidden, D)``):

- ``"semantic"``: ``[N, text_dim]``, trained to match the Sentence-BERT embedding of the label;
- ``"visual"``: ``[N, clip_dim]``, trained to match the CLIP embedding of the views (only when
  the dataset has view embeddings);
- ``"instance"``: ``[N, num_instances + 1]`` logits (class 0 = no instance), optional.

Head outputs are *not* normalised; the losses and the queries L2-normalise them.

The field also owns the learned contrastive temperatures (:meth:`ClipField.logit_scale`, one per
contrastive objective, stored as ``log(1/tau)``), so that a run folder's weights hold everything
a query needs.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import torch
from torch import nn

from clipfields import cpu
from clipfields.errors import ClipFieldsError, bad_option, check_int
from clipfields.field.hashgrid import HashGrid, HashGridConfig

#: Initial contrastive logit scale ``1/tau`` (CLIP's 1/0.07) and its upper clamp.
LOGIT_SCALE_INIT = 1.0 / 0.07
LOGIT_SCALE_MAX = 100.0


#: ``FieldConfig`` value ranges (inclusive): far above any real scene's (paper: hidden 600,
#: text 768, CLIP 512, a few hundred instances) and far below what would exhaust memory alone.
LIMITS = {
    "hidden": (1, 1 << 14),
    "text_dim": (1, 1 << 14),
    "clip_dim": (1, 1 << 14),
    "num_instances": (0, 1 << 16),
}


def available_memory() -> int | None:
    """Bytes this process may still allocate: ``MemAvailable`` of ``/proc/meminfo`` (Linux),
    capped by what the address-space rlimit leaves, when one is set; None when unknown."""
    have = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    have = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        if soft not in (resource.RLIM_INFINITY, -1) and soft > 0:
            used = 0
            with open("/proc/self/status") as f:  # address space already mapped
                for line in f:
                    if line.startswith("VmSize:"):
                        used = int(line.split()[1]) * 1024
            left = max(0, soft - used)
            have = left if have is None else min(have, left)
    except (ImportError, OSError, ValueError):
        pass
    return have


@dataclass
class FieldConfig:
    """Shape of a :class:`ClipField`.

    Attributes:
        grid: hash grid layout (paper: 18 levels x 8 features, 2**20 rows per level).
        hidden: hidden width of every head (paper: 600).
        text_dim: output dim of the semantic head (the text encoder's dim, 768 for
            all-mpnet-base-v2).
        clip_dim: output dim of the visual head (CLIP's, 512 for ViT-B/32), or None for no
            visual head.
        num_instances: number of instance ids (head has ``num_instances + 1`` classes), or None
            for no instance head.
        backend: hash grid backend, ``"auto"`` | ``"cpp"`` | ``"torch"`` (not a shape: a run
            trained with one backend loads with any other).
    """

    grid: HashGridConfig = field(default_factory=HashGridConfig)
    hidden: int = 600
    text_dim: int = 768
    clip_dim: int | None = 512
    num_instances: int | None = None
    backend: Literal["auto", "cpp", "torch"] = "auto"

    def to_dict(self) -> dict:
        return asdict(self)

    def check(self, training: bool = False, memory_bytes=None, batch_size: int = 0) -> None:
        """Refuse a shape that cannot be built, before anything is allocated: one
        :class:`~clipfields.errors.ClipFieldsError` naming the field (``FieldConfig.hidden``;
        the CLI rewrites it into the flag the user typed).

        Checks each value's type and range (:data:`LIMITS`), then the memory the field would
        take (:meth:`memory_bytes`; ``training``: with gradients, Adam's moments and the
        activations of a ``batch_size`` batch) against
        ``memory_bytes`` (default :func:`available_memory`: what the OS reports available,
        capped by the address-space rlimit). :func:`clipfields.train.train` and
        :func:`clipfields.train.load_field` call it before building the field.
        """
        if not isinstance(self.grid, HashGridConfig):
            bad_option("FieldConfig.grid", self.grid, "a HashGridConfig")
        self.grid.check()
        for name in ("hidden", "text_dim", "clip_dim", "num_instances"):
            v = getattr(self, name)
            if v is None and name in ("clip_dim", "num_instances"):
                continue
            lo, hi = LIMITS[name]
            check_int(f"FieldConfig.{name}", v, lo, hi)
        if self.backend not in ("auto", "cpp", "torch"):
            bad_option("FieldConfig.backend", self.backend, "one of auto, cpp, torch")
        need = self.memory_bytes(training, batch_size)
        have = available_memory() if memory_bytes is None else memory_bytes
        if have is not None and need > have:
            parts = self.parameter_counts()
            acts = self.memory_bytes(training, batch_size) - self.memory_bytes(training)
            if acts > need / 2:
                raise ClipFieldsError(
                    f"FieldConfig: training this field with batches of {batch_size} points would "
                    f"take {need / 2**30:.1f} GiB ({acts / 2**30:.1f} GiB of them activations), "
                    f"more than the {have / 2**30:.1f} GiB of memory available; use a smaller "
                    "TrainConfig.batch_size"
                )
            big = max(parts, key=parts.get)
            why = {
                "grid": f"FieldConfig.grid (levels={self.grid.levels}, log2_table_size="
                f"{self.grid.log2_table_size}, features={self.grid.features})",
                "semantic": f"FieldConfig.text_dim={self.text_dim} x hidden={self.hidden}",
                "visual": f"FieldConfig.clip_dim={self.clip_dim} x hidden={self.hidden}",
                "instance": f"FieldConfig.num_instances={self.num_instances} x hidden="
                f"{self.hidden}",
            }[big]
            raise ClipFieldsError(
                f"FieldConfig: this field would take {need / 2**30:.1f} GiB"
                f"{' to train' if training else ''}, more than the {have / 2**30:.1f} GiB of "
                f"memory available; most of it ({parts[big] / 1e6:,.0f} M parameters) from {why}"
            )

    def tensor_shapes(self) -> dict[str, tuple[int, ...]]:
        """Shapes of the :class:`ClipField` parameters this config builds (its state dict
        minus the bounds), computed from the config alone: nothing is allocated."""
        d_in = self.grid.out_dim
        outs = {"semantic": self.text_dim}
        if self.clip_dim:
            outs["visual"] = self.clip_dim
        if self.num_instances:
            outs["instance"] = self.num_instances + 1
        shapes = {"grid.table": (self.grid.level_layout()[0][-1], self.grid.features)}
        for name, d in outs.items():  # mlp_head: Linear(d_in, hidden), ReLU, Linear(hidden, d)
            shapes |= {f"heads.{name}.0.weight": (self.hidden, d_in),
                       f"heads.{name}.0.bias": (self.hidden,),
                       f"heads.{name}.2.weight": (d, self.hidden),
                       f"heads.{name}.2.bias": (d,)}  # fmt: skip
        return shapes

    def parameter_counts(self) -> dict[str, int]:
        """Parameters of the field this config builds, per part (``"grid"`` and each head),
        from :meth:`tensor_shapes` (nothing is allocated)."""
        counts: dict[str, int] = {}
        for key, shape in self.tensor_shapes().items():
            part = "grid" if key == "grid.table" else key.split(".")[1]
            counts[part] = counts.get(part, 0) + math.prod(shape)
        return counts

    def memory_bytes(self, training: bool = False, batch_size: int = 0) -> int:
        """Bytes of the field's float32 parameters (x4 when ``training``: the gradients and
        Adam's two moments), from :meth:`parameter_counts`, plus, for a ``batch_size`` batch,
        an estimate of its activations (grid features and each head's hidden and output
        values, kept for the backward pass and their gradients: 3 float32 copies)."""
        params = 4 * sum(self.parameter_counts().values()) * (4 if training else 1)
        outs = [self.text_dim, self.clip_dim or 0, (self.num_instances or -1) + 1]
        per_point = self.grid.out_dim + sum(self.hidden + d for d in outs if d)
        return params + 3 * 4 * int(batch_size) * per_point

    @classmethod
    def from_dict(cls, d: dict) -> FieldConfig:
        d = dict(d)
        # runs saved before line-aligned levels have no ``line_align`` key: their layout is
        # the unpadded one
        d["grid"] = HashGridConfig(**{"line_align": False, **d.get("grid", {})})
        return cls(**d)


def _linear_bf16(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, relu: bool) -> torch.Tensor:
    """``x @ w.T + b`` (then ReLU), bf16, contiguous result.

    Uses oneDNN's linear with the bias (and ReLU) fused into the GEMM's epilogue
    (``torch.ops.mkldnn._linear_pointwise``, what ``torch.compile`` emits on CPU) where this
    torch has it: measured here at batch 12,544 it is ~2.5x less CPU time than ``addmm`` (which
    first copies the broadcast bias into the output) + ``relu_``. Same arithmetic either way:
    fp32 accumulation, one rounding to bf16 (ReLU commutes with that rounding).
    """
    if _HAS_ONEDNN_LINEAR:
        return torch.ops.mkldnn._linear_pointwise(x, w, b, "relu" if relu else "none", [], "")
    y = torch.addmm(b, x, w.T)
    return y.relu_() if relu else y


_HAS_ONEDNN_LINEAR = torch.backends.mkldnn.is_available() and hasattr(
    torch.ops.mkldnn, "_linear_pointwise"
)


class _FusedHeadsBF16(torch.autograd.Function):
    """All heads in bf16 with a hand-written backward (training only; see
    :meth:`ClipField.decode_train`).

    Same arithmetic as the heads under ``torch.autocast("cpu", torch.bfloat16)`` (bf16 operands,
    fp32 accumulation inside the GEMMs, bf16 activations and activation gradients, fp32 master
    weights with their gradients rounded through bf16), minus autocast's overhead: the input
    and weights are cast to bf16 once per call, bias (+ ReLU) are fused into the forward GEMMs
    (:func:`_linear_bf16`), the input gradient of all heads is accumulated in one buffer, and
    nothing of size ``[B, D]`` is converted to fp32 (the outputs stay bf16 for the losses).

    ``forward(x [B,in] fp32, n, W1_0, b1_0, W2_0, b2_0, W1_1, ...)`` returns the n head
    outputs ``[B, D_i]`` in bf16.
    """

    @staticmethod
    def forward(ctx, x, n, *params):
        bf = torch.bfloat16
        xb = x.to(bf)
        w = [p.to(bf) for p in params]
        hs, outs = [], []
        for i in range(n):
            w1, b1, w2, b2 = w[4 * i : 4 * i + 4]
            h = _linear_bf16(xb, w1, b1, relu=True)  # [B, H]
            outs.append(_linear_bf16(h, w2, b2, relu=False))  # [B, D_i]
            hs.append(h)
        ctx.save_for_backward(
            xb, *hs, *[w[4 * i] for i in range(n)], *[w[4 * i + 2] for i in range(n)]
        )
        ctx.n, ctx.x_dtype = n, x.dtype
        return tuple(outs)

    @staticmethod
    def backward(ctx, *gouts):
        n = ctx.n
        saved = ctx.saved_tensors
        xb, hs, w1s, w2s = saved[0], saved[1 : 1 + n], saved[1 + n : 1 + 2 * n], saved[1 + 2 * n :]
        grads: list = []
        gx = None
        for i in range(n):
            go, h, w1, w2 = gouts[i], hs[i], w1s[i], w2s[i]
            if go is None:  # head unused by the loss: zero gradients
                grads += [torch.zeros(w1.shape), torch.zeros(w1.shape[0]),
                          torch.zeros(w2.shape), torch.zeros(w2.shape[0])]  # fmt: skip
                continue
            go = go.to(torch.bfloat16).contiguous()
            gw2 = (go.T @ h).float()
            gb2 = go.sum(0).float()  # fp32 accumulation inside
            gh = torch.ops.aten.threshold_backward(go @ w2, h, 0)  # ReLU: h > 0
            gw1 = (gh.T @ xb).float()
            gb1 = gh.sum(0).float()
            gx = gh @ w1 if gx is None else gx.addmm_(gh, w1)
            grads += [gw1, gb1, gw2, gb2]
        if gx is not None and ctx.needs_input_grad[0]:
            gx = gx.to(ctx.x_dtype)
        else:
            gx = None
        return (gx, None, *grads)


def mlp_head(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """The paper's head: ``Linear(in_dim, hidden), ReLU, Linear(hidden, out_dim)``."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


class ClipField(nn.Module):
    """Neural field ``world xyz [N,3] (metres) -> {head name: [N, D]}``.

    Args:
        config: the field's shape.
        bounds: ``[2,3]`` scene (min, max) in metres, world frame; positions are mapped to
            ``(xyz - min) / (max - min)`` and clamped to ``[0,1]``. Default: the unit cube.

    Attributes:
        bf16: when True (set by the trainer where the CPU has bf16 units), the heads run under
            ``torch.autocast("cpu", torch.bfloat16)``; their outputs are returned as float32.
            The hash grid always runs in float32. Setting it True on a CPU without bf16
            units (:func:`clipfields.cpu.has_bf16`) raises :class:`ClipFieldsError`.
    """

    def __init__(self, config: FieldConfig, bounds=None):
        super().__init__()
        self.config = config
        self.grid = HashGrid(config.grid, backend=config.backend)
        d_in = self.grid.out_dim
        heads = {"semantic": mlp_head(d_in, config.hidden, config.text_dim)}
        scales = {"semantic": nn.Parameter(torch.tensor(math.log(LOGIT_SCALE_INIT)))}
        if config.clip_dim:
            heads["visual"] = mlp_head(d_in, config.hidden, config.clip_dim)
            scales["visual"] = nn.Parameter(torch.tensor(math.log(LOGIT_SCALE_INIT)))
        if config.num_instances:
            heads["instance"] = mlp_head(d_in, config.hidden, config.num_instances + 1)
        self.heads = nn.ModuleDict(heads)
        self.log_logit_scales = nn.ParameterDict(scales)
        if bounds is None:
            bounds = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]
        b = torch.as_tensor(bounds, dtype=torch.float32).reshape(2, 3)
        self.register_buffer("bounds_min", b[0].clone())
        self.register_buffer("bounds_max", b[1].clone())
        self._bf16 = False

    @property
    def bf16(self) -> bool:
        return self._bf16

    @bf16.setter
    def bf16(self, on: bool) -> None:
        if on:
            cpu.require_bf16("ClipField.bf16=True")
        self._bf16 = bool(on)

    @property
    def head_names(self) -> list[str]:
        return list(self.heads.keys())

    def logit_scale(self, name: str) -> torch.Tensor:
        """Learned ``1/tau`` of a contrastive head, ``exp(param)`` clamped to ``<= 100``."""
        return self.log_logit_scales[name].exp().clamp(max=LOGIT_SCALE_MAX)

    def normalize(self, xyz_world: torch.Tensor) -> torch.Tensor:
        """World positions ``[N,3]`` (metres) -> grid coordinates ``[N,3]`` in ``[0,1]``."""
        extent = (self.bounds_max - self.bounds_min).clamp(min=1e-6)
        return ((xyz_world.to(extent.dtype) - self.bounds_min) / extent).clamp(0.0, 1.0)

    def encode(self, xyz_world: torch.Tensor) -> torch.Tensor:
        """Hash grid features ``[N, L*F]`` (float32) of world positions ``[N,3]``."""
        return self.grid(self.normalize(xyz_world).contiguous())

    def decode(self, features: torch.Tensor, heads: list[str] | None = None) -> dict:
        """Run the heads on grid features ``[N, L*F]``; returns ``{name: [N, D] float32}``."""
        names = self.head_names if heads is None else heads
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            out = {name: self.heads[name](features) for name in names}
        return {k: v.float() for k, v in out.items()}

    def decode_train(self, features: torch.Tensor) -> dict:
        """Every head on grid features ``[N, L*F]``, for training (autograd on).

        With ``bf16`` False this is :meth:`decode` (float32 outputs). With ``bf16`` True the
        heads run as :class:`_FusedHeadsBF16` (the same bf16 arithmetic as :meth:`decode`'s
        autocast, a fraction of its overhead) and the outputs stay **bf16** ``[N, D]``: the
        losses take them as they are (:func:`clipfields.field.losses.contrastive_loss`).
        """
        if not self.bf16:
            return self.decode(features)
        names = self.head_names
        params = []
        for name in names:
            h = self.heads[name]
            params += [h[0].weight, h[0].bias, h[2].weight, h[2].bias]
        outs = _FusedHeadsBF16.apply(features, len(names), *params)
        return dict(zip(names, outs, strict=True))

    def forward(self, xyz_world: torch.Tensor, heads: list[str] | None = None) -> dict:
        """``xyz_world [N,3]`` metres -> ``{"semantic": [N,Dt], "visual": [N,Dc],
        "instance": [N,I+1]}`` (heads the field does not have are absent)."""
        return self.decode(self.encode(xyz_world), heads)

    @torch.no_grad()
    def predict_labels(self, xyz_world, label_embeddings, chunk: int = 65536) -> torch.Tensor:
        """``[N] int64``: for each of ``xyz_world [N,3]`` (metres) the label whose embedding
        (``label_embeddings [L, Dt]``) is nearest in cosine to the semantic head's output,
        as ``predict(...)["semantic"] @ normalize(label_embeddings).T`` argmaxes, without the
        ``[N, Dt]`` outputs: the head's last layer is folded into the ``L`` labels (the
        output's norm scales every label's cosine alike), ``Dt / L`` times less work there."""
        xyz = torch.as_tensor(xyz_world, dtype=torch.float32)
        bank = torch.nn.functional.normalize(
            torch.as_tensor(label_embeddings, dtype=torch.float32), dim=-1
        )
        head = self.heads["semantic"]
        W = head[2].weight.T @ bank.T  # [H, L]
        b = head[2].bias @ bank.T  # [L]
        out = [
            torch.addmm(b, head[1](head[0](self.encode(xyz[s : s + chunk]))), W).argmax(1)
            for s in range(0, xyz.shape[0], chunk)
        ]
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.int64)

    @torch.no_grad()
    def predict(
        self,
        xyz_world,
        heads: list[str] | None = None,
        chunk: int = 65536,
        normalize: bool = True,
    ) -> dict:
        """Inference over many points in chunks (no autograd), every output kept (the
        evaluation's field method uses it; :meth:`clipfields.memory.Memory.segment` and
        :func:`clipfields.store.write_store` stream instead, reducing each chunk before the
        next).

        Args:
            xyz_world: ``[N,3]`` world positions, metres (tensor or array).
            heads: which heads (default all).
            chunk: points per forward pass (bounds memory).
            normalize: L2-normalise the ``"semantic"`` and ``"visual"`` outputs (the instance
                logits are returned as they are).

        Returns:
            ``{name: [N, D] float32 tensor}``.
        """
        xyz = torch.as_tensor(xyz_world, dtype=torch.float32)
        names = self.head_names if heads is None else heads
        parts: dict = {n: [] for n in names}
        for s in range(0, xyz.shape[0], chunk):
            out = self.forward(xyz[s : s + chunk], names)
            for n in names:
                parts[n].append(out[n])
        res = {}
        for n in names:
            v = torch.cat(parts[n]) if parts[n] else torch.zeros(0, self.heads[n][2].out_features)
            if normalize and n != "instance":
                v = torch.nn.functional.normalize(v, dim=-1)
            res[n] = v
        return res
