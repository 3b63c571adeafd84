"""The field a dataset gets when none is given (:func:`auto_field_config`): sized from the
scene's extent, its query resolution and its labelled points, for a CPU and the minutes a user
waits rather than the paper's GPU hour. Pure: a function of the dataset's arrays and meta.
"""

from __future__ import annotations

import numpy as np

from clipfields.dataset import PointDataset
from clipfields.field.hashgrid import HashGridConfig
from clipfields.field.model import FieldConfig

#: Grid levels and features per level of the automatic field (the paper: 18 x 8). The
#: room-scale test's field, 12 x 4 with 2**18 rows and 128-wide heads, located 30 of 38
#: apartment queries after 2 minutes where the paper's field located 11 (issue 25); the
#: automatic field keeps its shape and sets the finest level from the scene.
AUTO_LEVELS, AUTO_FEATURES, AUTO_HIDDEN = 12, 4, 128
#: Coarsest grid resolution (cells along the scene's longest side), as the paper's.
AUTO_BASE_RESOLUTION = 16
#: The finest level has this many cells per voxel of the query resolution (the scene cloud's
#: voxel): finer cells than the data only add hash collisions.
CELLS_PER_VOXEL = 2.0
#: Query resolution assumed when the dataset does not record one, metres.
DEFAULT_VOXEL = 0.02


def auto_field_config(dataset: PointDataset, *, backend: str = "auto") -> FieldConfig:
    """The :class:`~clipfields.field.model.FieldConfig` for ``dataset``.

    - grid: :data:`AUTO_LEVELS` levels of :data:`AUTO_FEATURES` features, from
      :data:`AUTO_BASE_RESOLUTION` cells along the longest side of the scene's bounds up to
      :data:`CELLS_PER_VOXEL` cells per scene voxel (``meta["build"]["voxel_size"]``, metres)
      at the finest level, in a geometric series (at least 64 and at most 8192 cells);
      ``2**18`` table rows per level, ``2**19`` above 4 M labelled points;
    - heads: :data:`AUTO_HIDDEN` wide, 256 for a vocabulary of more than 64 labels.

    ``text_dim``, ``clip_dim`` and ``num_instances`` are set from the dataset by the trainer.
    """
    lo, hi = (np.asarray(b, np.float64) for b in dataset.bounds)
    extent = float(np.max(hi - lo)) if np.all(np.isfinite(hi - lo)) else 1.0
    voxel = (dataset.meta.get("build") or {}).get("voxel_size") or DEFAULT_VOXEL
    finest = min(max(CELLS_PER_VOXEL * max(extent, 1e-3) / float(voxel), 64.0), 8192.0)
    scale = (finest / AUTO_BASE_RESOLUTION) ** (1.0 / (AUTO_LEVELS - 1))
    grid = HashGridConfig(
        levels=AUTO_LEVELS,
        features=AUTO_FEATURES,
        log2_table_size=19 if len(dataset) > 4_000_000 else 18,
        base_resolution=AUTO_BASE_RESOLUTION,
        per_level_scale=round(max(1.0, scale), 4),
    )
    hidden = 256 if len(dataset.vocabulary) > 64 else AUTO_HIDDEN
    return FieldConfig(grid=grid, hidden=hidden, backend=backend)


def describe_field(fc: FieldConfig) -> str:
    """One line: the field's grid and heads (for the build's report)."""
    g = fc.grid
    res = g.resolutions()
    return (
        f"field: {g.levels} levels x {g.features} features, 2^{g.log2_table_size} rows, "
        f"resolution {res[0]}..{res[-1]} (x{g.per_level_scale:g} a level), heads "
        f"{fc.hidden} wide, {_params(fc) / 1e6:.1f} M grid parameters"
    )


def _params(fc: FieldConfig) -> int:
    g = fc.grid
    return sum(min((r + 1) ** 3, 2**g.log2_table_size) for r in g.resolutions()) * g.features


__all__ = ["auto_field_config", "describe_field"]
