"""Instant-NGP multi-resolution hash encoding (Müller et al., 2022).

Layout, shared by the PyTorch reference below and the C++ kernel (:mod:`clipfields.field.cpp`):

- level ``l`` (0..L-1) has resolution ``R_l = floor(base_resolution * per_level_scale**l)``
  and ``R_l + 1`` grid vertices per axis;
- a level is *dense* when ``(R_l + 1)**3 <= 2**log2_table_size``: vertex ``(x, y, z)`` has index
  ``x + y*(R_l+1) + z*(R_l+1)**2`` and the level owns ``(R_l+1)**3`` table rows; otherwise it is
  *hashed*: index ``(x*1 ^ y*2654435761 ^ z*805459861) mod 2**log2_table_size`` (uint32
  arithmetic) and it owns ``2**log2_table_size`` rows;
- all levels' rows are stacked in one parameter ``table [sum rows, F]``; ``offsets[l]`` is
  level l's first row. With ``line_align`` (the default) each offset is rounded up to a whole
  64-byte cache line of float32 rows (a multiple of ``64 / (4 F)`` rows when ``4 F`` divides 64;
  a few unused padding rows after odd-sized dense levels), so that the x-neighbour corners
  ``h`` and ``h ^ 1`` of a hashed level share one line whenever x is even: forward+backward of the paper
  config ~9% faster (``python -m benchmarks.hashgrid --compare-layouts``). Runs saved before it have no padding
  (:meth:`FieldConfig.from_dict` reads a missing ``line_align`` as False);
- an input ``p`` in ``[0,1]^3`` is scaled to ``p * R_l``; the 8 corners of its cell are
  interpolated trilinearly; the output is ``[N, L*F]``, level-major
  (columns ``l*F .. l*F+F-1`` belong to level l).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from clipfields.errors import bad_option, check_int
from clipfields.field import cpp

PRIMES = (1, 2654435761, 805459861)

#: ``log2_table_size`` above this would allocate tens of GB per level (paper: 20).
MAX_LOG2_TABLE = 26


@dataclass
class HashGridConfig:
    """Hash grid hyper-parameters; defaults are the CLIP-Fields paper's (see the module
    docstring for the layout).

    Attributes:
        levels: resolution levels L.
        features: features per level F (the encoding is ``[N, L*F]``).
        log2_table_size: log2 of the table rows a hashed level owns.
        base_resolution: grid cells per axis of the coarsest level, over the unit cube.
        per_level_scale: the factor from one level's resolution to the next's.
        init_scale: table entries start uniform in ``[-init_scale, init_scale]``.
        line_align: round each level's first row up to a 64-byte cache line.
    """

    levels: int = 18
    features: int = 8
    log2_table_size: int = 20
    base_resolution: int = 16
    per_level_scale: float = 2.0
    init_scale: float = 1e-4
    line_align: bool = True

    def align_rows(self) -> int:
        """Rows per 64-byte line that level offsets are rounded up to (1: no padding)."""
        row = 4 * self.features
        return 64 // row if self.line_align and row <= 64 and 64 % row == 0 else 1

    @property
    def out_dim(self) -> int:
        return self.levels * self.features

    def check(self) -> None:
        """Refuse values that cannot build a grid, or would allocate absurd memory, with one
        :class:`~clipfields.errors.ClipFieldsError` naming the option."""
        check_int("HashGridConfig.levels", self.levels, 1, 64)
        check_int("HashGridConfig.features", self.features, 1, 64)
        check_int("HashGridConfig.log2_table_size", self.log2_table_size, 1,
                   MAX_LOG2_TABLE)  # fmt: skip
        check_int("HashGridConfig.base_resolution", self.base_resolution, 1, 1 << 16)
        s = self.per_level_scale
        if not (isinstance(s, int | float) and np.isfinite(s) and 1.0 <= s <= 16.0):
            bad_option("HashGridConfig.per_level_scale", s, "a number in [1, 16]")
        if not (isinstance(self.init_scale, int | float) and np.isfinite(self.init_scale)
                and self.init_scale >= 0):  # fmt: skip
            bad_option("HashGridConfig.init_scale", self.init_scale, "a finite number >= 0")

    def resolutions(self) -> list[int]:
        return [
            int(np.floor(self.base_resolution * self.per_level_scale**lvl))
            for lvl in range(self.levels)
        ]

    def level_layout(self) -> tuple[list[int], list[int], list[bool]]:
        """``(offsets, sizes, dense)`` per level; ``offsets`` has L+1 entries (last = total
        rows). ``sizes`` are the rows each level indexes; level l owns rows
        ``[offsets[l], offsets[l+1])``, which is ``sizes[l]`` plus any alignment padding."""
        T = 1 << self.log2_table_size
        a = self.align_rows()
        offsets, sizes, dense = [0], [], []
        for r in self.resolutions():
            n = (r + 1) ** 3
            is_dense = n <= T
            sizes.append(n if is_dense else T)
            dense.append(is_dense)
            offsets.append(-(-(offsets[-1] + sizes[-1]) // a) * a)
        return offsets, sizes, dense


def hash_encode_reference(
    x: torch.Tensor, table: torch.Tensor, config: HashGridConfig
) -> torch.Tensor:
    """Plain PyTorch hash encoding (the test oracle; differentiable in ``table``).

    Args:
        x: ``[N,3]`` positions in ``[0,1]`` (values outside are clamped).
        table: ``[rows, F]`` parameters laid out as in the module docstring.
        config: the grid's layout.

    Returns:
        ``[N, L*F]`` features, same dtype as ``table``.
    """
    idx, w = corner_indices_and_weights(x.to(table.dtype), config)
    feats = table[idx]  # [N, L, 8, F]: one gather, so autograd builds one gradient
    return (feats * w.unsqueeze(-1)).sum(dim=2).flatten(1)


def corner_indices_and_weights(
    x: torch.Tensor, config: HashGridConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Table rows ``[N,L,8] int64`` and trilinear weights ``[N,L,8]`` of each input's corners."""
    x = x.clamp(0.0, 1.0)
    offsets, _, dense = config.level_layout()
    T = 1 << config.log2_table_size
    corners = torch.tensor(
        [[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int64
    )  # [8,3]
    idxs, ws = [], []
    for lvl, res in enumerate(config.resolutions()):
        p = x * res
        p0 = torch.floor(p).clamp(max=res - 1)
        frac = (p - p0).unsqueeze(1)  # [N,1,3]
        v = p0.to(torch.int64).unsqueeze(1) + corners  # [N,8,3] vertex coords in 0..res
        if dense[lvl]:
            n1 = res + 1
            idx = v[..., 0] + v[..., 1] * n1 + v[..., 2] * (n1 * n1)
        else:
            h = (v[..., 0] * PRIMES[0]) ^ (v[..., 1] * PRIMES[1]) ^ (v[..., 2] * PRIMES[2])
            idx = (h & 0xFFFFFFFF) % T
        idxs.append(idx + offsets[lvl])
        ws.append(torch.where(corners.bool(), frac, 1.0 - frac).prod(dim=-1))  # [N,8]
    return torch.stack(idxs, dim=1), torch.stack(ws, dim=1)


class HashGrid(nn.Module):
    """Multi-resolution hash encoding ``[N,3] in [0,1] -> [N, L*F]``.

    Args:
        config: layout and initialisation.
        backend: ``"cpp"`` (the C++/OpenMP kernel), ``"torch"`` (the reference) or ``"auto"``
            (C++ when it builds, else the reference with one warning).
    """

    def __init__(self, config: HashGridConfig | None = None, backend: str = "auto"):
        super().__init__()
        self.config = config or HashGridConfig()
        offsets, _, _ = self.config.level_layout()
        table = torch.empty(offsets[-1], self.config.features)
        nn.init.uniform_(table, -self.config.init_scale, self.config.init_scale)
        self.table = nn.Parameter(table)
        self.backend = resolve_backend(backend)
        if self.backend == "cpp":
            cpp.use_hugepages_(self.table)  # ~14% faster lookups; a no-op where THP is off

    @property
    def out_dim(self) -> int:
        return self.config.out_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.backend == "cpp" and not x.is_cuda:
            return cpp.hash_encode(x, self.table, self.config)
        return hash_encode_reference(x, self.table, self.config)


_warned = False


def resolve_backend(backend: str) -> str:
    """Pick the hash grid backend; ``"auto"`` falls back to ``"torch"`` with one warning."""
    global _warned
    if backend not in ("auto", "cpp", "torch"):
        raise ValueError(f"unknown hash grid backend {backend!r} (auto, cpp, torch)")
    if backend != "auto":
        return backend
    try:
        cpp.load_extension()
        return "cpp"
    except Exception as e:  # no compiler, no ninja, build failure
        if not _warned:
            warnings.warn(
                f"C++ hash grid unavailable ({type(e).__name__}: {e}); using the slower "
                "PyTorch reference",
                stacklevel=2,
            )
            _warned = True
        return "torch"
