"""The builder's settings: :class:`BuildConfig` (the ``clipfields label`` options) and its
checks, :class:`BuildResult` (what :func:`~clipfields.dataset.build_dataset` returns) and the
choice of label frames the settings describe (:func:`choose_label_frames`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clipfields.errors import DatasetError


@dataclass
class BuildConfig:
    """Settings of :func:`build_dataset` (the ``clipfields label`` options).

    Attributes:
        labels: label source spelling (:func:`clipfields.labels.make_source`): ``gt``,
            ``labelme:DIR``, ``scores``, ``owlv2``, ``owlvit``, ``grounding-dino``, ``detic``.
        format: capture format (None auto-detects).
        stride: keep every ``stride``-th frame of the capture.
        label_frames: capture frame indices that carry labels (None: see ``num_labelled``).
        num_labelled: label K frames drawn with ``seed`` from the kept frames. With neither,
            every frame is labelled (``labelme``: every annotated frame).
        seed: seeds the frame draw and the per-frame pixel sub-sampling.
        vocabulary: the user's label names: detector prompts; for the other
            sources the allowed names. The dataset's vocabulary is this list (in order), then
            every other label the source produced, in order of first appearance; without it,
            only the labels actually used.
        text_encoder: ``mpnet`` (default), ``minilm`` or a folder.
        clip: CLIP hub id or folder, or ``"none"`` (visual objective off).
        detector_model, sam, detector_threshold: detector weights, SAM weights (None: the
            depth-aware box mask), score threshold.
        background: name of the everything-else class (``gt``: id 0; ``scores`` and detectors:
            the pixels no class claims; ``labelme`` and ``detic`` have none), recorded in
            ``meta.json`` as ``background``; None: no such class (the old behaviour).
        max_points_per_frame: cap on kept labelled pixels per frame (uniform random subset).
        subsample: keep each labelled pixel with this probability (before the cap).
        depth_min, depth_max: metres; depth outside is invalid (labels and scene cloud).
        voxel_size: the query resolution: edge of the voxels the scene cloud is fused into,
            metres, or None (default) for :func:`scene_voxel` of the capture (5 mm for a
            table-top or a shelf bin, 1 cm for a kitchen, 2 cm for a room or an apartment).
            The memory answers over one point per occupied voxel, so this sets its size: 2 cm
            gives a few hundred thousand points for a room or an apartment (0.2-0.5 M for the
            1000-frame 7-Scenes kitchen) where 5 mm gave millions; at 2 cm the APC shelf's
            tissue box falls into pieces too small to be an object. Fused in one pass over
            the capture with the code ``clipfields ingest`` uses
            (:func:`clipfields.ingest.reduce_frame`), in bounded memory: one voxel grid per
            chunk of frames, whose exact sums merge at the end.
        scene_pixel_stride: the scene cloud uses every n-th pixel in each image direction;
            None (default) picks :func:`clipfields.ingest.pixel_stride_for` on the first
            frame (``max(1, floor(voxel_size * fx / z))``, z its median valid depth: about one
            sample per voxel on a surface facing the camera; denser samples only average into
            the same voxels).
        frames_per_shard: frames per chunk (one points shard per chunk with points); bounds
            the builder's memory to about ``frames_per_shard * max_points_per_frame`` points.
    """

    labels: str = "gt"
    format: str | None = None
    stride: int = 1
    label_frames: list[int] | None = None
    num_labelled: int | None = None
    seed: int = 0
    vocabulary: list[str] | None = None
    text_encoder: str = "mpnet"
    clip: str | None = "openai/clip-vit-base-patch32"
    detector_model: str | None = None
    sam: str | None = None
    detector_threshold: float | None = None
    background: str | None = "background"
    max_points_per_frame: int = 50_000
    subsample: float = 1.0
    depth_min: float = 0.0
    depth_max: float = float("inf")
    voxel_size: float | None = None
    scene_pixel_stride: int | None = None
    frames_per_shard: int = 64

    def check(self) -> None:
        if not 0.0 < self.subsample <= 1.0:
            raise DatasetError(f"BuildConfig.subsample must be in (0, 1], got {self.subsample}")
        if self.max_points_per_frame < 1:
            raise DatasetError(
                f"BuildConfig.max_points_per_frame must be >= 1, got {self.max_points_per_frame}"
            )
        if self.label_frames is not None and self.num_labelled is not None:
            raise DatasetError(
                "give either BuildConfig.label_frames or BuildConfig.num_labelled, not both"
            )
        if self.num_labelled is not None and self.num_labelled < 1:
            raise DatasetError(f"BuildConfig.num_labelled must be >= 1, got {self.num_labelled}")
        if self.voxel_size is not None and not self.voxel_size > 0:
            raise DatasetError(f"BuildConfig.voxel_size must be > 0 m, got {self.voxel_size}")
        if self.scene_pixel_stride is not None and self.scene_pixel_stride < 1:
            raise DatasetError(
                f"BuildConfig.scene_pixel_stride must be >= 1, got {self.scene_pixel_stride}"
            )
        if self.frames_per_shard < 1:
            raise DatasetError(
                f"BuildConfig.frames_per_shard must be >= 1, got {self.frames_per_shard}"
            )


@dataclass
class BuildResult:
    """What :func:`build_dataset` returns: the folder and the summary (also in meta.json)."""

    path: Path
    summary: dict


def choose_label_frames(frame_ids: list[int], config: BuildConfig, default=None) -> list[int]:
    """The sorted capture frame indices that carry labels (see :class:`BuildConfig`)."""
    if config.label_frames is not None:
        chosen = sorted(set(int(i) for i in config.label_frames))
        keep = set(frame_ids)
        missing = [i for i in chosen if i not in keep]
        if missing:
            raise DatasetError(
                f"BuildConfig.label_frames {missing[:5]} are not frames of this capture (after "
                f"BuildConfig.stride {config.stride}; it has {len(frame_ids)} frames: "
                f"{frame_ids[:3]}...{frame_ids[-1:]})"
            )
        return chosen
    pool = list(frame_ids) if default is None else [i for i in frame_ids if i in set(default)]
    if config.num_labelled is not None:
        if config.num_labelled > len(pool):
            raise DatasetError(
                f"BuildConfig.num_labelled {config.num_labelled} but only {len(pool)} frames can "
                "be labelled"
            )
        rng = np.random.default_rng(config.seed)
        return sorted(int(i) for i in rng.choice(pool, config.num_labelled, replace=False))
    return pool


def _jsonable(d: dict) -> dict:
    """Config dict with infinities as None (strict JSON)."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


#: The query resolutions :func:`scene_voxel` chooses from, metres.
SCENE_VOXELS = (0.005, 0.01, 0.02)
#: :func:`scene_voxel` aims at about this many voxels along the scene's diagonal.
VOXELS_PER_DIAGONAL = 400


def scene_voxel(points: np.ndarray) -> float:
    """The query resolution for a scene sampled by ``points`` (``[N,3]`` metres, world frame;
    a few thousand points from a spread of its views are enough): the voxel of
    :data:`SCENE_VOXELS` nearest (in log scale) to the diagonal of the points' 2nd-98th
    percentile box over :data:`VOXELS_PER_DIAGONAL`, so that a room gets 2 cm and a shelf bin
    5 mm. No points: the coarsest."""
    p = np.asarray(points, np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2:
        return SCENE_VOXELS[-1]
    lo, hi = np.percentile(p, 2, axis=0), np.percentile(p, 98, axis=0)
    want = float(np.linalg.norm(hi - lo)) / VOXELS_PER_DIAGONAL
    if not want > 0:
        return SCENE_VOXELS[0]
    logs = np.abs(np.log(np.asarray(SCENE_VOXELS)) - np.log(want))
    return float(SCENE_VOXELS[int(np.argmin(logs))])
