"""Label sources: one interface from a posed frame to a list of labelled 2D regions.

Every source is a :class:`LabelSource`; calling it on a :class:`~clipfields.frame.Frame` returns
a list of :class:`LabelInstance` (a mask or a box, a label name, a confidence, optionally a
region embedding and an instance id). The dataset builder (:func:`clipfields.dataset.
build_dataset`) turns those into 3D points.

Sources (:func:`make_source` takes the CLI spelling):

- ``gt``: the capture's own ground truth (``Frame.labels["semantic"]`` ids into
  ``capture.label_names``, ``Frame.labels["instance"]`` when present);
- ``labelme:DIR``: LabelMe polygon JSON files, one per image (:mod:`clipfields.labels.labelme`);
- ``scores``: per-class confidence maps (``Frame.labels["scores"]``) cut at the capture's
  per-class thresholds; the confidence is the map itself;
- ``owlv2``, ``owlvit``, ``grounding-dino``: open-vocabulary detectors through ``transformers``
  (:mod:`clipfields.labels.detectors`), boxes turned into masks by SAM or by the depth-aware
  box mask (:mod:`clipfields.labels.boxes`);
- ``detic``: an adapter for a user-installed Detic (clear error when it is missing).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from clipfields.errors import ClipFieldsError
from clipfields.labels import detectors, masks
from clipfields.labels.base import (
    SOURCES,
    LabelInstance,
    LabelSource,
    LabelWarning,
    check_instance,
    warn_label,
)
from clipfields.labels.detic import DeticSource
from clipfields.labels.labelme import LabelMeSource

if TYPE_CHECKING:
    from clipfields.io.base import Capture


def make_source(
    spec: str,
    capture: Capture | None = None,
    *,
    vocabulary: list[str] | None = None,
    detector_model: str | None = None,
    sam: str | None = None,
    threshold: float | None = None,
    device: str = "cpu",
    background: str | None = "background",
) -> LabelSource:
    """Build a label source from its CLI spelling (see the module docstring).

    Args:
        spec: ``gt``, ``labelme:DIR``, ``scores``, ``owlv2``, ``owlvit``, ``grounding-dino`` or
            ``detic``.
        capture: the open capture (``gt``/``scores`` read its ``label_names``/``score_names``).
        vocabulary: detector prompts (default ScanNet200); for the other sources, the allowed
            label names (a label outside it is an error), or None to allow any.
        detector_model: hub id or local folder of the detector weights (default per detector).
        sam: hub id or folder of a SAM model turning boxes into masks; None uses the depth-aware
            box mask.
        threshold: detector score threshold (default per detector).
        background: name of the everything-else class (``gt``: id 0; ``scores`` and detectors:
            the pixels no class claims), or None for none.
    """
    if spec == "gt":
        return masks.GroundTruthSource(capture, vocabulary, background=background)
    if spec == "scores":
        return masks.ScoreMapSource(capture, vocabulary, background=background)
    if spec.startswith("labelme:") or spec == "labelme":
        folder = spec.split(":", 1)[1] if ":" in spec else ""
        if not folder:
            raise ClipFieldsError(
                "the label source labelme:DIR (BuildConfig.labels) needs the folder of LabelMe "
                "JSON files"
            )
        return LabelMeSource(folder, capture, vocabulary)
    if spec in ("owlv2", "owlvit", "grounding-dino"):
        return detectors.make_detector(
            spec,
            vocabulary,
            model=detector_model,
            sam=sam,
            threshold=threshold,
            device=device,
            background=background,
        )
    if spec == "detic":
        return DeticSource(vocabulary)
    raise ClipFieldsError(f"unknown label source {spec!r}; choose one of: {', '.join(SOURCES)}")


__all__ = [
    "SOURCES",
    "LabelInstance",
    "LabelSource",
    "LabelWarning",
    "check_instance",
    "make_source",
    "warn_label",
]
