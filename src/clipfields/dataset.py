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
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from clipfields.encoders import TextEncoder, load_clip
from clipfields.errors import CaptureError, DatasetError
from clipfields.files import atomic_save_safetensors, atomic_write_json, sha256_file
from clipfields.fusion import VoxelGrid
from clipfields.ingest import RayCache, pixel_stride_for, reduce_frame
from clipfields.io import open_capture
from clipfields.labels import check_instance, make_source
from clipfields.labels.boxes import depth_box_mask
from clipfields.text import normalize_text

DATASET_VERSION = 1

POINT_FIELDS: dict[str, tuple[type, tuple[int, ...]]] = {
    "xyz": (np.float32, (3,)),
    "label": (np.int32, ()),
    "confidence": (np.float32, ()),
    "instance": (np.int32, ()),
    "frame": (np.int32, ()),
    "distance": (np.float32, ()),
    "view": (np.int32, ()),
    "rgb": (np.uint8, (3,)),
}


@dataclass
class PointDataset:
    """A labelled point dataset held in memory (all arrays numpy, N points).

    Attributes:
        points: dict of the :data:`POINT_FIELDS` arrays, each with N rows.
        vocabulary: label names; ``points["label"]`` indexes it.
        text_embeddings: ``[L,Dt] float32``, L2-normalised text embedding of each label.
        view_embeddings: ``[V,Dc] float32`` L2-normalised CLIP embeddings of views/regions, or
            None when the visual objective is off.
        view_frame: ``[V] int32`` frame index of each view row, or None.
        bounds: ``[2,3] float64`` (min, max) of the scene, metres, world frame.
        scene_xyz, scene_rgb: the voxel-downsampled capture cloud ``[M,3]`` (f32 m / u8), or None.
        meta: free-form metadata saved to ``meta.json`` (encoders, source, counts, notes).
    """

    points: dict[str, np.ndarray]
    vocabulary: list[str]
    text_embeddings: np.ndarray
    bounds: np.ndarray
    view_embeddings: np.ndarray | None = None
    view_frame: np.ndarray | None = None
    scene_xyz: np.ndarray | None = None
    scene_rgb: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points["xyz"].shape[0])

    @property
    def has_visual(self) -> bool:
        return self.view_embeddings is not None


def check_points(points: dict[str, np.ndarray]) -> int:
    """Validate point arrays against :data:`POINT_FIELDS`; returns N."""
    n = None
    for name, (dtype, tail) in POINT_FIELDS.items():
        if name not in points:
            raise DatasetError(f"point field {name!r} is missing")
        a = points[name]
        if a.dtype != dtype or a.shape[1:] != tail:
            raise DatasetError(f"point field {name!r} must be {np.dtype(dtype)} [N{list(tail)}]")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise DatasetError(f"point field {name!r} has {a.shape[0]} rows, expected {n}")
    return int(n or 0)


def save_dataset(ds: PointDataset, out_dir: str | Path, shard_size: int = 1 << 20) -> None:
    """Write a whole in-memory dataset to ``out_dir`` (meta.json written last)."""
    out = Path(out_dir)
    n = check_points(ds.points)
    shards = []
    for k, s in enumerate(range(0, max(n, 1), shard_size)):
        part = {name: a[s : s + shard_size] for name, a in ds.points.items()}
        fname = f"points/shard-{k:05d}.safetensors"
        digest = atomic_save_safetensors(out / fname, part)
        shards.append({"file": fname, "points": int(part["xyz"].shape[0]), "sha256": digest})
    emb = {"text_embeddings": ds.text_embeddings.astype(np.float32)}
    if ds.view_embeddings is not None:
        emb["view_embeddings"] = ds.view_embeddings.astype(np.float32)
        emb["view_frame"] = (
            ds.view_frame
            if ds.view_frame is not None
            else np.full(len(ds.view_embeddings), -1, np.int32)
        ).astype(np.int32)
    files = {"embeddings.safetensors": atomic_save_safetensors(out / "embeddings.safetensors", emb)}
    if ds.scene_xyz is not None:
        files["scene.safetensors"] = atomic_save_safetensors(
            out / "scene.safetensors",
            {"xyz": ds.scene_xyz.astype(np.float32), "rgb": ds.scene_rgb.astype(np.uint8)},
        )
    meta = dict(ds.meta)
    meta.update(
        version=DATASET_VERSION,
        complete=True,
        vocabulary=list(ds.vocabulary),
        bounds=np.asarray(ds.bounds, dtype=np.float64).tolist(),
        num_points=n,
        shards=shards,
        files=files,
        visual=ds.view_embeddings is not None,
    )
    atomic_write_json(out / "meta.json", meta)


def load_dataset(path: str | Path, verify: bool = True) -> PointDataset:
    """Load a dataset folder, verifying version, completeness and file checksums."""
    root = Path(path)
    mpath = root / "meta.json"
    if not mpath.is_file():
        if (root / "progress.json").is_file():
            raise DatasetError(
                f"{root}: dataset build did not finish; rerun the same `clipfields label` "
                "command to resume it"
            )
        raise DatasetError(f"{root}: not a clipfields dataset (no meta.json)")
    try:
        meta = json.loads(mpath.read_text())
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise DatasetError(f"{mpath}: corrupt JSON ({e})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{mpath}: corrupt (top level is not a JSON object)")
    if meta.get("version") != DATASET_VERSION:
        raise DatasetError(
            f"{mpath}: dataset version {meta.get('version')!r}, this clipfields reads "
            f"{DATASET_VERSION}; rebuild it with `clipfields label`"
        )
    if not meta.get("complete"):
        raise DatasetError(f"{root}: dataset build did not finish; rerun it to resume")

    def _load(rel: str, digest: str | None):
        p = root / rel
        if not p.is_file():
            raise DatasetError(f"{p}: missing")
        if verify and digest and sha256_file(p) != digest:
            raise DatasetError(f"{p}: checksum mismatch (truncated or modified)")
        try:
            return load_file(str(p))
        except Exception as e:  # safetensors raises several types for corrupt files
            raise DatasetError(f"{p}: unreadable ({e})") from None

    try:
        shard_files = [(str(s["file"]), s.get("sha256")) for s in meta["shards"]]
        vocabulary = list(meta["vocabulary"])
        bounds = np.asarray(meta["bounds"], dtype=np.float64)
        files = dict(meta.get("files") or {})
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise DatasetError(f"{mpath}: malformed ({type(e).__name__}: {e})") from None
    if not all(isinstance(v, str) for v in vocabulary):
        raise DatasetError(f"{mpath}: vocabulary must be a list of label names")
    parts = [_load(f, d) for f, d in shard_files]
    try:
        points = {
            name: np.concatenate([p[name] for p in parts]) if parts else np.zeros((0, *tail), dtype)
            for name, (dtype, tail) in POINT_FIELDS.items()
        }
    except (KeyError, ValueError) as e:
        raise DatasetError(f"{root / 'points'}: shards disagree or lack a field ({e})") from None
    check_points(points)
    emb = _load("embeddings.safetensors", files.get("embeddings.safetensors"))
    scene = (
        _load("scene.safetensors", files.get("scene.safetensors"))
        if "scene.safetensors" in files
        else None
    )
    if "text_embeddings" not in emb or (scene is not None and "xyz" not in scene):
        raise DatasetError(f"{root}: embeddings or scene file lacks its arrays")
    ds = PointDataset(
        points=points,
        vocabulary=vocabulary,
        text_embeddings=emb["text_embeddings"],
        view_embeddings=emb.get("view_embeddings"),
        view_frame=emb.get("view_frame"),
        bounds=bounds,
        scene_xyz=None if scene is None else scene["xyz"],
        scene_rgb=None if scene is None else scene.get("rgb"),
        meta=meta,
    )
    check_contents(ds, root)
    return ds


def check_contents(ds: PointDataset, where) -> None:
    """Refuse a dataset whose values cannot be trained on (NaN/inf, ids out of range, an empty
    vocabulary); raises :class:`DatasetError` naming the folder and the field."""

    def bad(msg):
        raise DatasetError(f"{where}: {msg}")

    L = len(ds.vocabulary)
    if L == 0:
        bad("the vocabulary is empty (no label names)")
    te = np.asarray(ds.text_embeddings)
    if te.ndim != 2 or te.shape[0] != L:
        bad(f"text_embeddings has shape {list(te.shape)}, expected [{L}, D] (one per label)")
    if not np.isfinite(te).all():
        bad("text_embeddings has NaN or infinite values")
    b = np.asarray(ds.bounds)
    if b.shape != (2, 3) or not np.isfinite(b).all() or (b[0] > b[1]).any():
        bad("bounds must be finite [[min x,y,z], [max x,y,z]] with min <= max")
    p = ds.points
    for name in ("xyz", "confidence", "distance"):
        if not np.isfinite(p[name]).all():
            bad(f"point field {name!r} has NaN or infinite values")
    lab = p["label"]
    if len(lab) and (lab.min() < 0 or lab.max() >= L):
        bad(f"point labels must be in [0, {L}) (the vocabulary), found {lab.min()}..{lab.max()}")
    V = 0 if ds.view_embeddings is None else len(ds.view_embeddings)
    if ds.view_embeddings is not None and not np.isfinite(ds.view_embeddings).all():
        bad("view_embeddings has NaN or infinite values")
    view = p["view"]
    if len(view) and (view.min() < -1 or view.max() >= V):
        bad(f"point views must be -1 or in [0, {V}), found {view.min()}..{view.max()}")
    if len(p["instance"]) and p["instance"].min() < -1:
        bad("point instance ids must be >= -1")


# =============================================================================================
# Streaming builder: capture + label source -> dataset folder, resumable.
# =============================================================================================
#
# While building, the folder also holds ``progress.json`` (the settings fingerprint, the
# vocabulary so far and, per finished chunk of frames, its files with their sha256) and
# ``parts/`` (per-chunk view embeddings and scene voxels). Chunks are fixed runs of
# ``frames_per_shard`` frames of the capture, so a resumed build cuts the same chunks as an
# uninterrupted one, and every random choice is seeded per frame (``seed``, frame index):
# resuming gives the same dataset, bit for bit. ``meta.json`` with ``complete: true`` is
# written last; ``parts/`` is removed after it.

PROGRESS_VERSION = 2  # 2: scene parts hold voxel keys and sums (1: voxel means)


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
            metres. The memory answers over one point per occupied voxel,
            so this sets its size: the default 2 cm gives a few hundred thousand points for a
            room or an apartment (0.2-0.5 M for the 1000-frame 7-Scenes kitchen) where 5 mm
            gave millions; 5 mm suits a table-top or a shelf bin. Fused in one pass over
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
    voxel_size: float = 0.02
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
        if not self.voxel_size > 0:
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


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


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


def _pixels_to_world(depth, K, pose, flat):
    """World xyz ``[n,3] f32`` and camera distance ``[n] f32`` of flat pixel indices."""
    h, w = depth.shape
    z = depth.ravel()[flat].astype(np.float64)
    u = (flat % w).astype(np.float64)
    v = (flat // w).astype(np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy * z
    x = ((u - cx) - s * (v - cy) / fy) / fx * z
    cam = np.stack([x, y, z], axis=1)
    dist = np.sqrt((cam * cam).sum(1)).astype(np.float32)
    world = cam @ np.asarray(pose, np.float64)[:3, :3].T + np.asarray(pose, np.float64)[:3, 3]
    return world.astype(np.float32), dist


class _Timer:
    def __init__(self):
        self.t = {
            "model_load": 0.0,
            "decode": 0.0,
            "model": 0.0,
            "unproject_write": 0.0,
            "text_encoder": 0.0,
        }


def build_dataset(
    capture: str | Path,
    out_dir: str | Path,
    config: BuildConfig | None = None,
    *,
    source=None,
    text_encoder=None,
    clip_encoder=None,
    overwrite: bool = False,
    progress: bool = True,
) -> BuildResult:
    """Build (or resume building) a labelled point dataset from a capture.

    Streams the capture once; memory is bounded by one chunk of frames. Every frame feeds the
    scene cloud (and, with CLIP, one view embedding); the label frames also give points.

    Args:
        capture: capture folder/file (any registered format).
        out_dir: dataset folder. If it holds an unfinished build with the same settings, the
            build resumes at the first unfinished chunk; a finished one is returned as is.
        config: :class:`BuildConfig` (defaults: ``gt`` labels, mpnet, default CLIP).
        source: a ready :class:`~clipfields.labels.LabelSource` instead of ``config.labels``
            (its ``describe()`` goes into the settings fingerprint).
        text_encoder: a ready :class:`~clipfields.encoders.TextEncoder` (else from config).
        clip_encoder: a ready :class:`~clipfields.encoders.ClipEncoder` (else from config).
        overwrite: discard whatever ``out_dir`` holds (an unfinished or finished build).
        progress: show a tqdm bar (stderr; hidden off a TTY).

    Returns:
        :class:`BuildResult` (``path``, ``summary`` with frames, labelled frames, points, label
        point counts, views, scene points, seconds per stage).

    Raises:
        ClipFieldsError: bad settings or input (named file and frame); DatasetError when
        ``out_dir`` holds a build with other settings or nothing gets labelled.
    """
    import shutil
    import time
    import warnings

    from tqdm import tqdm

    t_start = time.perf_counter()
    config = config or BuildConfig()
    config.check()
    out = Path(out_dir)
    if overwrite and out.exists():
        if out.is_dir() and (
            (out / "meta.json").exists()
            or (out / "progress.json").exists()
            or not any(out.iterdir())
        ):
            shutil.rmtree(out)
        else:
            raise DatasetError(f"{out}: exists and is not a clipfields dataset; not overwriting")
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")

    timer = _Timer()
    t0 = time.perf_counter()
    opts = dict(stride=config.stride, depth_min=config.depth_min, depth_max=config.depth_max)
    cap = open_capture(capture, config.format, **opts)
    if source is None:
        source = make_source(
            config.labels,
            cap,
            vocabulary=config.vocabulary,
            detector_model=config.detector_model,
            sam=config.sam,
            threshold=config.detector_threshold,
            background=config.background,
        )
    cap_labels = (
        open_capture(capture, cap.format, load_labels=True, **opts)
        if getattr(source, "needs_frame_labels", False)
        else cap
    )
    frame_ids = cap.frame_ids
    if not frame_ids:
        raise DatasetError(f"{capture}: the capture has no frames (after BuildConfig.stride)")
    label_frames = choose_label_frames(frame_ids, config, getattr(source, "frames", None))
    if not label_frames:
        annotated = getattr(source, "frames", None)
        extra = (
            f"; it annotates frames {sorted(annotated)[:10]}, the capture has frames "
            f"{frame_ids[0]}..{frame_ids[-1]}"
            if annotated
            else ""
        )
        raise DatasetError(
            f"{capture}: no frame to label (the label source annotates none of its frames{extra})"
        )
    scene_stride = config.scene_pixel_stride
    if scene_stride is None:
        scene_stride = pixel_stride_for(cap.read(frame_ids[0]), config.voxel_size)
    if text_encoder is None:
        text_encoder = TextEncoder(config.text_encoder)
    if clip_encoder is None:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            clip_encoder, visual_reason = load_clip(config.clip)
        for w in caught:  # re-emit once, at the caller's level
            warnings.warn(str(w.message), w.category, stacklevel=2)
    else:
        visual_reason = None
    timer.t["model_load"] += time.perf_counter() - t0  # capture open + model loading

    settings = {
        "capture": str(Path(capture).resolve()),
        "format": cap.format,
        "frame_ids": _fingerprint(frame_ids),
        "label_frames": label_frames,
        "source": source.describe(),
        "text_encoder": text_encoder.info(),
        "clip": None if clip_encoder is None else clip_encoder.info(),
        "config": _jsonable(
            {
                k: v
                for k, v in vars(config).items()
                if k not in ("labels", "format", "text_encoder", "clip", "label_frames")
            }
        ),
    }
    fp = _fingerprint(settings)
    prog_path = out / "progress.json"
    meta_path = out / "meta.json"
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text())
        except ValueError:  # corrupt JSON or not UTF-8
            old = {}
        if not isinstance(old, dict):
            old = {}
        if old.get("complete") and old.get("fingerprint") == fp:
            return BuildResult(out, old.get("summary", {}))
        raise DatasetError(
            f"{out}: holds a finished dataset built with other settings; choose a new "
            "output folder or pass overwrite=True"
        )
    prog = None
    if prog_path.is_file():
        try:
            prog = json.loads(prog_path.read_text())
        except ValueError:  # corrupt JSON or not UTF-8: start afresh
            prog = None
        if not isinstance(prog, dict):
            prog = None
        if prog is not None and prog.get("fingerprint") != fp:
            raise DatasetError(
                f"{out}: holds an unfinished build with other settings; rerun it with the same "
                "options to resume, or pass overwrite=True"
            )
    elif out.is_dir() and any(p.name not in ("points", "parts") for p in out.iterdir()):
        raise DatasetError(f"{out}: folder is not empty and holds no clipfields build")

    # Verify finished chunks; keep the longest verified prefix.
    F = config.frames_per_shard
    chunks = [frame_ids[s : s + F] for s in range(0, len(frame_ids), F)]
    done: list[dict] = []
    vocab: list[str] = list(config.vocabulary or [])
    if prog is not None and prog.get("version") != PROGRESS_VERSION:
        prog = {**prog, "chunks": []}  # parts of another layout: redo them
    if prog is not None:
        for c in prog.get("chunks", []):
            ok = all(
                (out / f).is_file() and sha256_file(out / f) == d for f, d in c["files"].items()
            )
            if not ok:
                break
            done.append(c)
        if done:
            vocab = list(done[-1]["vocabulary"])
    resumed_from = chunks[len(done)][0] if len(done) < len(chunks) else None
    if prog is None or len(done) != len(prog.get("chunks", [])):
        _write_progress(prog_path, fp, settings, done)
    vindex = {n: i for i, n in enumerate(vocab)}
    label_set = set(label_frames)
    n_views = sum(c["views"] for c in done)
    vdim = None if clip_encoder is None else clip_encoder.dim

    bar = tqdm(
        total=len(frame_ids),
        initial=sum(len(chunks[k]) for k in range(len(done))),
        desc="label",
        unit="frame",
        disable=None if progress else True,
    )
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(max_workers=2)  # decoding releases the GIL: overlap it
    scene_pool = ThreadPoolExecutor(max_workers=1)
    rays = RayCache()  # used by the one scene thread only

    def fuse(grid, frame):
        keys, acc, _ = reduce_frame(frame, config.voxel_size, scene_stride, rays)
        grid.add_reduced(keys, acc)

    for ci in range(len(done), len(chunks)):
        grid = VoxelGrid(config.voxel_size)
        buf: dict[str, list] = {k: [] for k in POINT_FIELDS}
        views_emb, views_frame = [], []
        scene_jobs = []
        frames = _prefetch(
            lambda i: (cap_labels if i in label_set else cap).read(i), chunks[ci], pool
        )
        for i in chunks[ci]:
            labelled = i in label_set
            t0 = time.perf_counter()
            frame = next(frames)
            t1 = time.perf_counter()
            timer.t["decode"] += t1 - t0
            # The scene cloud is fused in its own single thread (FIFO: same order, same
            # result); numpy releases the GIL in the heavy parts, so it overlaps labelling.
            scene_jobs.append(scene_pool.submit(fuse, grid, frame))
            t2 = time.perf_counter()
            timer.t["unproject_write"] += t2 - t1
            frame_view = -1
            if clip_encoder is not None:
                before = clip_encoder.seconds
                views_emb.append(clip_encoder.encode_images([frame.rgb]))
                views_frame.append(i)
                frame_view = n_views
                n_views += 1
                timer.t["model"] += clip_encoder.seconds - before
            if not labelled:
                bar.update(1)
                continue
            before = getattr(source, "model_seconds", 0.0)
            t3 = time.perf_counter()
            raw = source(frame)
            t4 = time.perf_counter()
            model_dt = getattr(source, "model_seconds", 0.0) - before
            timer.t["model"] += model_dt
            timer.t["unproject_write"] += max(t4 - t3 - model_dt, 0.0)
            insts = []
            for inst in raw:
                inst = check_instance(inst, frame, getattr(source, "origin", None))
                if inst is None:
                    continue
                if inst.mask is None:
                    inst.mask = depth_box_mask(frame.depth, inst.box)
                    if not inst.mask.any():
                        continue
                insts.append(inst)
            region_rows = [frame_view] * len(insts)
            if clip_encoder is not None and insts:
                need = [k for k, it in enumerate(insts) if it.region_embedding is None]
                before = clip_encoder.seconds
                emb = clip_encoder.encode_regions(frame.rgb, [insts[k].bbox() for k in need])
                timer.t["model"] += clip_encoder.seconds - before
                regions = {k: e for k, e in zip(need, emb, strict=True)}
                for k, it in enumerate(insts):
                    e = regions.get(k)
                    if e is None:
                        e = np.asarray(it.region_embedding, np.float32).reshape(-1)
                        if e.shape != (vdim,):
                            raise CaptureError(
                                f"label {it.label!r}: region embedding has {e.shape[0]} values, "
                                f"CLIP has {vdim}",
                                frame.source or None,
                                i,
                            )
                        e = e / max(float(np.linalg.norm(e)), 1e-12)
                    views_emb.append(e[None].astype(np.float32))
                    views_frame.append(i)
                    region_rows[k] = n_views
                    n_views += 1
            t5 = time.perf_counter()
            valid = frame.depth.ravel() > 0
            cand_flat, cand_inst = [], []
            for k, it in enumerate(insts):
                f_ = np.flatnonzero(it.mask.ravel() & valid)
                cand_flat.append(f_)
                cand_inst.append(np.full(len(f_), k, np.int32))
            if insts:
                cflat = np.concatenate(cand_flat)
                cinst = np.concatenate(cand_inst)
            else:
                cflat = np.zeros(0, np.int64)
                cinst = np.zeros(0, np.int32)
            rng = np.random.default_rng([config.seed, i])
            if config.subsample < 1.0 and len(cflat):
                keep = rng.random(len(cflat)) < config.subsample
                cflat, cinst = cflat[keep], cinst[keep]
            if len(cflat) > config.max_points_per_frame:
                keep = np.sort(rng.choice(len(cflat), config.max_points_per_frame, replace=False))
                cflat, cinst = cflat[keep], cinst[keep]
            if len(cflat):
                xyz, dist = _pixels_to_world(frame.depth, frame.K, frame.pose, cflat)
                lab = np.empty(len(insts), np.int32)
                for k, it in enumerate(insts):
                    if it.label not in vindex:
                        vindex[it.label] = len(vocab)
                        vocab.append(it.label)
                    lab[k] = vindex[it.label]
                conf = np.empty(len(cflat), np.float32)
                for k, it in enumerate(insts):
                    sel = cinst == k
                    c = it.confidence
                    conf[sel] = c.ravel()[cflat[sel]] if isinstance(c, np.ndarray) else c
                inst_id = np.array(
                    [-1 if it.instance_id is None else int(it.instance_id) for it in insts],
                    np.int32,
                )
                buf["xyz"].append(xyz)
                buf["label"].append(lab[cinst])
                buf["confidence"].append(conf)
                buf["instance"].append(inst_id[cinst])
                buf["frame"].append(np.full(len(cflat), i, np.int32))
                buf["distance"].append(dist)
                buf["view"].append(np.asarray(region_rows, np.int32)[cinst])
                buf["rgb"].append(frame.rgb.reshape(-1, 3)[cflat])
            timer.t["unproject_write"] += time.perf_counter() - t5
            bar.update(1)
        # --- write the chunk: files first (atomic), then the progress record -----------------
        t6 = time.perf_counter()
        files = {}
        npts = 0
        counts: dict[str, int] = {}
        if buf["xyz"]:
            part = {
                k: np.concatenate(v).astype(POINT_FIELDS[k][0], copy=False) for k, v in buf.items()
            }
            npts = check_points(part)
            rel = f"points/shard-{ci:05d}.safetensors"
            files[rel] = atomic_save_safetensors(out / rel, part)
            ids, cnt = np.unique(part["label"], return_counts=True)
            counts = {vocab[a]: int(b) for a, b in zip(ids, cnt, strict=True)}
        for job in scene_jobs:
            job.result()  # re-raises a fusion error here
        skeys, sacc = grid.sums()  # exact sums, so the parts merge into the one-pass grid
        rel = f"parts/scene-{ci:05d}.safetensors"
        files[rel] = atomic_save_safetensors(out / rel, {"keys": skeys, "sums": sacc})
        del grid, skeys, sacc
        if views_emb:
            rel = f"parts/views-{ci:05d}.safetensors"
            files[rel] = atomic_save_safetensors(
                out / rel,
                {
                    "view_embeddings": np.concatenate(views_emb).astype(np.float32),
                    "view_frame": np.asarray(views_frame, np.int32),
                },
            )
        done.append(
            {
                "chunk": ci,
                "frames": [chunks[ci][0], chunks[ci][-1]],
                "points": npts,
                "views": len(views_frame),
                "label_counts": counts,
                "vocabulary": list(vocab),
                "files": files,
            }
        )
        _write_progress(prog_path, fp, settings, done)
        timer.t["unproject_write"] += time.perf_counter() - t6
    bar.close()
    pool.shutdown(wait=True)
    scene_pool.shutdown(wait=True)

    # --- finalise: text embeddings, view table, scene cloud, meta.json last ------------------
    t7 = time.perf_counter()
    total_points = sum(c["points"] for c in done)
    if total_points == 0:
        raise DatasetError(
            f"{capture}: no labelled points in {len(label_frames)} label frame(s) "
            f"({source.describe().get('name')}): no labels, or none with valid depth in "
            f"[{config.depth_min}, {config.depth_max}] m"
        )
    counts: dict[str, int] = {}
    for c in done:
        for k, v in c["label_counts"].items():
            counts[k] = counts.get(k, 0) + v
    grid = VoxelGrid(config.voxel_size)
    for c in done:
        s = load_file(str(out / f"parts/scene-{c['chunk']:05d}.safetensors"))
        grid.add_reduced(s["keys"], s["sums"])
        del s
    scene_xyz, scene_rgb = grid.points()
    del grid
    lo, hi = scene_xyz.min(0).astype(np.float64), scene_xyz.max(0).astype(np.float64)
    for c in done:  # labelled points lie in the scene's voxels; include them to be exact
        if c["points"]:
            xyz = load_file(str(out / f"points/shard-{c['chunk']:05d}.safetensors"))["xyz"]
            lo, hi = np.minimum(lo, xyz.min(0)), np.maximum(hi, xyz.max(0))
    emb = {}
    t_text = time.perf_counter()
    prompts = [normalize_text(n) for n in vocab]
    emb["text_embeddings"] = text_encoder.encode(prompts).astype(np.float32)
    timer.t["text_encoder"] += time.perf_counter() - t_text
    if clip_encoder is not None:
        vparts = [
            load_file(str(out / f"parts/views-{c['chunk']:05d}.safetensors"))
            for c in done
            if c["views"]
        ]
        emb["view_embeddings"] = np.concatenate([v["view_embeddings"] for v in vparts])
        emb["view_frame"] = np.concatenate([v["view_frame"] for v in vparts]).astype(np.int32)
    files = {
        "embeddings.safetensors": atomic_save_safetensors(out / "embeddings.safetensors", emb),
        "scene.safetensors": atomic_save_safetensors(
            out / "scene.safetensors", {"xyz": scene_xyz, "rgb": scene_rgb}
        ),
    }
    shards = [
        {"file": f, "points": c["points"], "sha256": d}
        for c in done
        for f, d in c["files"].items()
        if f.startswith("points/")
    ]
    timer.t["unproject_write"] += time.perf_counter() - t7 - timer.t["text_encoder"]
    summary = {
        "frames": len(frame_ids),
        "labelled_frames": len(label_frames),
        "points": total_points,
        "labels": dict(sorted(counts.items(), key=lambda kv: -kv[1])),
        "views": n_views,
        "scene_points": int(len(scene_xyz)),
        "scene_pixel_stride": scene_stride,
        "resumed_from_frame": resumed_from if prog is not None and done else None,
        "seconds": {k: round(v, 3) for k, v in timer.t.items()},
    }
    summary["seconds"]["total"] = round(time.perf_counter() - t_start, 3)
    meta = {
        "version": DATASET_VERSION,
        "complete": True,
        "fingerprint": fp,
        "vocabulary": list(vocab),
        "text_prompts": prompts,
        "background": bg if (bg := getattr(source, "background", None)) in vocab else None,
        "bounds": [lo.tolist(), hi.tolist()],
        "num_points": total_points,
        "shards": shards,
        "files": files,
        "visual": clip_encoder is not None,
        "text_encoder": text_encoder.info(),
        "clip": None if clip_encoder is None else clip_encoder.info(),
        "source": source.describe(),
        "capture": {"path": str(Path(capture).resolve()), "format": cap.format},
        "frames": len(frame_ids),
        "label_frames": label_frames,
        "label_counts": summary["labels"],
        "build": _jsonable(vars(config)),
        "summary": summary,
    }
    if clip_encoder is None:
        meta["visual_disabled_reason"] = visual_reason or "no CLIP encoder given"
    atomic_write_json(meta_path, meta)
    shutil.rmtree(out / "parts", ignore_errors=True)
    return BuildResult(out, summary)


def _write_progress(path: Path, fingerprint: str, settings: dict, chunks: list) -> None:
    """Record the finished chunks of a build (atomically), for resuming it."""
    atomic_write_json(
        path,
        {"version": PROGRESS_VERSION, "fingerprint": fingerprint, "settings": settings,
         "chunks": chunks},
    )  # fmt: skip


def _jsonable(d: dict) -> dict:
    """Config dict with infinities as None (strict JSON)."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def _prefetch(read, ids, pool, ahead: int = 4):
    """Yield ``read(i)`` for ``ids`` in order, decoding up to ``ahead`` frames in ``pool``."""
    from collections import deque

    q = deque()
    it = iter(ids)
    for i in it:
        q.append(pool.submit(read, i))
        if len(q) >= ahead:
            break
    while q:
        f = q.popleft()
        nxt = next(it, None)
        if nxt is not None:
            q.append(pool.submit(read, nxt))
        yield f.result()
