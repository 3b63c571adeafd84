"""The neural field: multi-resolution hash grid, MLP heads and the paper's losses."""

from clipfields.field.hashgrid import HashGrid, HashGridConfig

__all__ = ["HashGrid", "HashGridConfig"]
