"""The neural field: multi-resolution hash grid, MLP heads and the paper's losses."""

from clipfields.field.hashgrid import HashGrid, HashGridConfig
from clipfields.field.model import ClipField, FieldConfig

__all__ = ["ClipField", "FieldConfig", "HashGrid", "HashGridConfig"]
