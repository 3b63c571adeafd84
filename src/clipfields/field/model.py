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

import torch
from torch import nn

from clipfields.field.hashgrid import HashGrid, HashGridConfig

#: Initial contrastive logit scale ``1/tau`` (CLIP's 1/0.07) and its upper clamp.
LOGIT_SCALE_INIT = 1.0 / 0.07
LOGIT_SCALE_MAX = 100.0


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
    backend: str = "auto"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FieldConfig:
        d = dict(d)
        d["grid"] = HashGridConfig(**d.get("grid", {}))
        return cls(**d)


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
            The hash grid always runs in float32.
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
        self.bf16 = False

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

    def forward(self, xyz_world: torch.Tensor, heads: list[str] | None = None) -> dict:
        """``xyz_world [N,3]`` metres -> ``{"semantic": [N,Dt], "visual": [N,Dc],
        "instance": [N,I+1]}`` (heads the field does not have are absent)."""
        return self.decode(self.encode(xyz_world), heads)

    @torch.no_grad()
    def predict(
        self,
        xyz_world,
        heads: list[str] | None = None,
        chunk: int = 65536,
        normalize: bool = True,
    ) -> dict:
        """Inference over many points in chunks (no autograd).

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
            dim = self.heads[n][2].out_features
            v = torch.cat(parts[n]) if parts[n] else torch.zeros(0, dim)
            if normalize and n != "instance":
                v = torch.nn.functional.normalize(v, dim=-1)
            res[n] = v
        return res
