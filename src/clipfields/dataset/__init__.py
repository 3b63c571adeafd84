"""The labelled point dataset: what the field learns from.

On disk (a folder)::

    meta.json                 version, encoders and dims, vocabulary, bounds, counts, shards
                              (file, points, sha256), source capture, label frames, notes
    embeddings.safetensors    text_embeddings [L,Dt] f32 (one row per vocabulary label),
                              view_embeddings [V,Dc] f32 (one row per view or region; absent
                              when CLIP is off), view_frame [V] i32
    points/shard-NNNNN.safetensors
                              xyz [N,3] f32 (metres, world), label [N] i32 (vocabulary index),
                              confidence [N] f32 in [0,1], instance [N] i32 (-1 none),
                              frame [N] i32, distance [N] f32 (metres, camera to point),
                              view [N] i32 (row of view_embeddings, -1 none), rgb [N,3] u8
    scene.safetensors         xyz [M,3] f32, rgb [M,3] u8: voxel-downsampled cloud of the whole
                              capture (every frame, labelled or not), for queries

Every file is written atomically (temp file + rename) and each shard's size and sha256 are in
``meta.json``; :func:`load_dataset` verifies them, so a half-written shard is never taken for a
complete one.

The package: :mod:`._storage` (the dataset type, saving and loading), :mod:`._config` (the
builder's settings and their checks), :mod:`._build` (:func:`build_dataset` in stages), with
:mod:`._chunks` (labelling one chunk of frames: what a worker does), :mod:`._points` (point
sampling and unprojection), :mod:`._ledger` (the resume ledger, ``progress.json``) and
:mod:`._ray` (:class:`RayConfig`: the chunks labelled on Ray workers, the optional
``clipfields[ray]`` extra; Ray itself is imported only when a build is given one).
"""

from clipfields.dataset._build import build_dataset
from clipfields.dataset._config import (
    SCENE_VOXELS,
    BuildConfig,
    BuildResult,
    choose_label_frames,
    scene_voxel,
)
from clipfields.dataset._ledger import PROGRESS_VERSION
from clipfields.dataset._ray import RayConfig
from clipfields.dataset._storage import (
    DATASET_VERSION,
    POINT_FIELDS,
    MappedPoints,
    PointDataset,
    check_contents,
    check_points,
    load_dataset,
    save_dataset,
)

__all__ = [
    "DATASET_VERSION",
    "POINT_FIELDS",
    "PROGRESS_VERSION",
    "SCENE_VOXELS",
    "BuildConfig",
    "BuildResult",
    "MappedPoints",
    "PointDataset",
    "RayConfig",
    "build_dataset",
    "check_contents",
    "check_points",
    "choose_label_frames",
    "scene_voxel",
    "load_dataset",
    "save_dataset",
]
