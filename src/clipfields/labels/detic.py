"""Detic (Zhou et al. 2022) as an optional label source.

Detic is not on PyPI; it needs detectron2 and the Detic repository on ``PYTHONPATH``. This
adapter raises a clear error when they are missing.
"""

from __future__ import annotations

from clipfields.errors import ClipFieldsError
from clipfields.labels.base import LabelSource

INSTALL = (
    "Detic is not installed: install detectron2 "
    "(https://detectron2.readthedocs.io/en/latest/tutorials/install.html) and clone "
    "https://github.com/facebookresearch/Detic onto PYTHONPATH; or use the label source "
    "(BuildConfig.labels) owlv2, owlvit or grounding-dino, which need only transformers"
)


class DeticSource(LabelSource):
    """Adapter for a user-installed Detic (detectron2 predictor with a custom vocabulary)."""

    name = "detic"

    def __init__(self, vocabulary=None):
        super().__init__()
        try:
            import detectron2  # noqa: F401
            from detic.predictor import VisualizationDemo  # noqa: F401
        except ImportError:
            raise ClipFieldsError(INSTALL) from None
        raise ClipFieldsError(
            "Detic was found, but this clipfields has no tested Detic configuration; export "
            "its predictions as LabelMe JSON and use the label source (BuildConfig.labels) "
            "labelme:DIR"
        )
