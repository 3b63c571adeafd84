"""The one frame type every capture reader yields."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Frame:
    """One posed RGB-D frame.

    Attributes:
        index: position of the frame in its capture (0-based, before stride is applied).
        rgb: ``[H,W,3] uint8`` colour image.
        depth: ``[H,W] float32`` depth in metres at the RGB resolution; 0 marks invalid pixels.
            Readers whose depth has another size resample it to the RGB size with
            nearest-neighbour interpolation (never blending depths across edges).
        K: ``[3,3] float64`` pinhole intrinsics valid for ``rgb`` (pixels).
        pose: ``[4,4] float64`` camera-to-world transform, metres, OpenCV camera axes
            (x right, y down, z forward).
        timestamp: seconds, when the format has them.
        confidence: optional ``[H,W]`` depth confidence at the RGB resolution (Record3D: uint8
            0 low, 1 medium, 2 high).
        labels: optional per-pixel maps at the RGB resolution, loaded only when asked for:
            ``"semantic"``: ``[H,W] int32`` ids into the capture's ``label_names`` (0 is
            background); ``"instance"``: ``[H,W] int32`` instance ids (0 none);
            ``"scores"``: ``[C,H,W] float32`` per-class confidences in [0,1] over the
            capture's ``score_names``.
        source: human-readable origin (a file path) used in error messages.
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    pose: np.ndarray
    timestamp: float | None = None
    confidence: np.ndarray | None = None
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    source: str = ""

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])
