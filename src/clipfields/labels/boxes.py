"""Boxes to masks: the depth-aware box mask, and SAM (``transformers`` SamModel)."""

from __future__ import annotations

import time

import numpy as np

from clipfields.encoders import from_pretrained_local_first
from clipfields.errors import ClipFieldsError


def depth_box_mask(
    depth: np.ndarray,
    box,
    bin_m: float = 0.02,
    tolerance: float = 0.1,
    min_tol_m: float = 0.03,
    min_share: float = 0.25,
) -> np.ndarray:
    """Pixels of ``box`` at the dominant foreground depth.

    The depths inside the box are binned (``bin_m`` metres); the dominant foreground depth is
    the nearest bin holding at least ``min_share`` of the most populated bin (an object in
    front of its background, even when the background fills more of the box; stray near
    pixels are too few to count). Kept: pixels with valid depth within
    ``max(min_tol_m, tolerance * d)`` metres of d, the median depth of that bin.

    Args:
        depth: ``[H,W] float32`` metres (0 invalid).
        box: ``[4]`` xyxy pixels.

    Returns:
        ``[H,W] bool`` (all False when the box has no valid depth).
    """
    h, w = depth.shape
    x0, y0, x1, y1 = np.asarray(box, dtype=np.float64)
    x0, y0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
    x1, y1 = min(int(np.ceil(x1)), w), min(int(np.ceil(y1)), h)
    out = np.zeros((h, w), bool)
    if x1 <= x0 or y1 <= y0:
        return out
    d = depth[y0:y1, x0:x1]
    z = d[d > 0]
    if z.size == 0:
        return out
    lo = float(z.min())
    nb = max(int(np.ceil((float(z.max()) - lo) / bin_m)), 1)
    hist, edges = np.histogram(z, bins=nb, range=(lo, lo + nb * bin_m))
    k = int(np.flatnonzero(hist >= min_share * hist.max())[0])
    dom = float(np.median(z[(z >= edges[k]) & (z <= edges[k + 1])]))
    tol = max(min_tol_m, tolerance * dom)
    out[y0:y1, x0:x1] = (d > 0) & (np.abs(d - dom) <= tol)
    return out


class SamMasker:
    """Box prompts -> masks with a ``transformers`` SAM model.

    Args:
        model: hub id (e.g. ``facebook/sam-vit-base``) or local folder with the model and its
            processor. Loaded with ``from_pretrained`` (local cache first).
    """

    def __init__(self, model: str, device: str = "cpu"):
        from transformers import SamModel, SamProcessor

        self.name = model
        self.model = from_pretrained_local_first(SamModel, model, "SAM").to(device).eval()
        self.processor = from_pretrained_local_first(SamProcessor, model, "SAM processor")
        self.device = device
        self.seconds = 0.0

    def __call__(self, rgb: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """``rgb [H,W,3] u8``, ``boxes [B,4]`` xyxy px -> ``[B,H,W] bool`` masks."""
        import torch

        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if len(boxes) == 0:
            return np.zeros((0, *rgb.shape[:2]), bool)
        t0 = time.perf_counter()
        inputs = self.processor(images=rgb, input_boxes=[boxes.tolist()], return_tensors="pt")
        inputs = {k: v.to(self.device) if hasattr(v, "to") else v for k, v in inputs.items()}
        with torch.inference_mode():
            out = self.model(**inputs, multimask_output=False)
        masks = self.processor.image_processor.post_process_masks(
            out.pred_masks.cpu(),
            inputs["original_sizes"].cpu(),
            inputs["reshaped_input_sizes"].cpu(),
        )[0]  # [B, 1, H, W] bool
        self.seconds += time.perf_counter() - t0
        m = masks[:, 0].numpy().astype(bool)
        if m.shape[1:] != rgb.shape[:2]:
            raise ClipFieldsError(
                f"SAM returned masks of size {m.shape[1:]}, image is {rgb.shape[:2]}"
            )
        return m
