"""The streaming builder: capture + label source -> dataset folder, resumable
(:func:`build_dataset`).

:func:`build_dataset` runs its stages in order: open the inputs (capture, label source,
encoders: :func:`_open_inputs`), read the resume ledger (:mod:`._ledger`), then per chunk of
frames label each frame (:func:`_label_chunk`: the CLIP view and region embeddings, the label
instances, the point sampling and unprojection of :mod:`._points`, the scene cloud fused in
its own thread) and write the chunk's files before its ledger record (:func:`_write_chunk`),
and last finalise (:func:`_finalise`: text embeddings, view table, scene cloud, ``meta.json``).
"""

from __future__ import annotations

import shutil
import time
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from clipfields.dataset._config import (
    BuildConfig,
    BuildResult,
    _jsonable,
    choose_label_frames,
    scene_voxel,
)
from clipfields.dataset._ledger import (
    _fingerprint,
    _finished,
    _open_ledger,
    _prepare_out,
    _write_progress,
)
from clipfields.dataset._points import _point_rows, _sample_pixels
from clipfields.dataset._storage import DATASET_VERSION, POINT_FIELDS, check_points
from clipfields.encoders import TextEncoder, load_clip
from clipfields.errors import CaptureError, DatasetError
from clipfields.files import atomic_save_safetensors, atomic_write_json
from clipfields.fusion import VoxelGrid
from clipfields.geometry import unproject
from clipfields.ingest import RayCache, pixel_stride_for, reduce_frame
from clipfields.io import open_capture
from clipfields.labels import check_instance, make_source
from clipfields.labels.boxes import depth_box_mask
from clipfields.runs import DatasetFolder
from clipfields.text import normalize_text


class _Timer:
    def __init__(self):
        self.t = {
            "model_load": 0.0,
            "decode": 0.0,
            "model": 0.0,
            "unproject_write": 0.0,
            "text_encoder": 0.0,
        }


@dataclass
class _Inputs:
    """What a build reads: the capture (``cap_labels``: opened with its label images when the
    source needs them), the label source, the frames, the scene pixel stride and the encoders
    (``visual_reason``: why CLIP is off, or None)."""

    cap: object
    cap_labels: object
    source: object
    frame_ids: list[int]
    label_frames: list[int]
    scene_stride: int
    text_encoder: object
    clip_encoder: object | None
    visual_reason: str | None
    config: BuildConfig  # the build's, its voxel chosen (:func:`scene_voxel`) when it was None


@dataclass
class _Run:
    """The build-wide state the per-chunk stages share: the output folder, the settings and
    inputs, the timer, the vocabulary so far (``vindex``: name -> row) and the views so far."""

    out: Path
    config: BuildConfig
    inp: _Inputs
    timer: _Timer
    vocab: list[str]
    vindex: dict[str, int]
    label_set: set[int]
    n_views: int


@dataclass
class _Chunk:
    """What one chunk of frames accumulates before it is written: the scene voxel grid (and
    the fusion jobs filling it), the point rows per field, the view rows and their frames."""

    grid: VoxelGrid
    buf: dict[str, list] = field(default_factory=lambda: {k: [] for k in POINT_FIELDS})
    views_emb: list = field(default_factory=list)
    views_frame: list = field(default_factory=list)
    scene_jobs: list = field(default_factory=list)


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
    from tqdm import tqdm  # imported on use: importing clipfields.dataset stays light

    t_start = time.perf_counter()
    config = config or BuildConfig()
    config.check()
    out = Path(out_dir)
    _prepare_out(out, overwrite)

    timer = _Timer()
    inp = _open_inputs(capture, config, source, text_encoder, clip_encoder, timer)
    config = inp.config  # with the voxel chosen from the scene when it was None
    settings = _settings(capture, config, inp)
    fp = _fingerprint(settings)
    finished = _finished(out, fp)
    if finished is not None:
        return finished
    led = _open_ledger(out, fp, settings, inp.frame_ids, config.frames_per_shard,
                       config.vocabulary)  # fmt: skip
    chunks, done = led.chunks, led.done
    resumed_from = chunks[len(done)][0] if len(done) < len(chunks) else None
    run = _Run(
        out=out,
        config=config,
        inp=inp,
        timer=timer,
        vocab=led.vocab,
        vindex={n: i for i, n in enumerate(led.vocab)},
        label_set=set(inp.label_frames),
        n_views=sum(c["views"] for c in done),
    )

    bar = tqdm(
        total=len(inp.frame_ids),
        initial=sum(len(chunks[k]) for k in range(len(done))),
        desc="label",
        unit="frame",
        disable=None if progress else True,
    )
    pool = ThreadPoolExecutor(max_workers=2)  # decoding releases the GIL: overlap it
    scene_pool = ThreadPoolExecutor(max_workers=1)
    rays = RayCache()  # used by the one scene thread only

    for ci in range(len(done), len(chunks)):
        chunk = _label_chunk(run, chunks[ci], pool, scene_pool, rays, bar)
        # --- write the chunk: files first (atomic), then the progress record -----------------
        t6 = time.perf_counter()
        done.append(_write_chunk(run, ci, chunks[ci], chunk))
        del chunk
        _write_progress(led.path, fp, settings, done)
        timer.t["unproject_write"] += time.perf_counter() - t6
    bar.close()
    pool.shutdown(wait=True)
    scene_pool.shutdown(wait=True)
    resumed = resumed_from if led.prog is not None and done else None
    return _finalise(run, done, capture=capture, fp=fp, resumed_from=resumed, t_start=t_start)


def _open_inputs(capture, config, source, text_encoder, clip_encoder, timer) -> _Inputs:
    """Open the capture, make the label source and load the encoders the caller did not give;
    choose the label frames and the scene pixel stride (the time goes to ``model_load``)."""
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
    if config.voxel_size is None:
        config = replace(config, voxel_size=scene_voxel(_sample_scene(cap, frame_ids)))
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
        for w in caught:  # re-emit once, at build_dataset's caller's level
            warnings.warn(str(w.message), w.category, stacklevel=3)
    else:
        visual_reason = None
    timer.t["model_load"] += time.perf_counter() - t0  # capture open + model loading
    return _Inputs(cap, cap_labels, source, frame_ids, label_frames, scene_stride,
                   text_encoder, clip_encoder, visual_reason, config)  # fmt: skip


def _sample_scene(cap, frame_ids, frames: int = 16, pixels: int = 4096) -> np.ndarray:
    """``[N,3]`` world points (metres) from up to ``frames`` evenly spaced frames, about
    ``pixels`` valid depth pixels each: what :func:`scene_voxel` sizes the scene by."""
    pick = sorted({frame_ids[int(k)] for k in np.linspace(0, len(frame_ids) - 1, frames)})
    out = []
    for i in pick:
        f = cap.read(i)
        pts, _ = unproject(f.depth, f.K, f.pose)
        if len(pts) > pixels:
            pts = pts[:: len(pts) // pixels]
        out.append(pts)
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def _settings(capture, config: BuildConfig, inp: _Inputs) -> dict:
    """The settings a build's fingerprint covers (a resumed build must match them)."""
    return {
        "capture": str(Path(capture).resolve()),
        "format": inp.cap.format,
        "frame_ids": _fingerprint(inp.frame_ids),
        "label_frames": inp.label_frames,
        "source": inp.source.describe(),
        "text_encoder": inp.text_encoder.info(),
        "clip": None if inp.clip_encoder is None else inp.clip_encoder.info(),
        "config": _jsonable(
            {
                k: v
                for k, v in vars(config).items()
                if k not in ("labels", "format", "text_encoder", "clip", "label_frames")
            }
        ),
    }


def _fuse(grid, frame, voxel_size, scene_stride, rays) -> None:
    """Fuse one frame into the chunk's scene grid (run in the one scene thread)."""
    keys, acc, _ = reduce_frame(frame, voxel_size, scene_stride, rays)
    grid.add_reduced(keys, acc)


def _label_chunk(run: _Run, frame_ids, pool, scene_pool, rays, bar) -> _Chunk:
    """Read and label one chunk's frames (in order): every frame feeds the scene grid and,
    with CLIP, one view row; a label frame also gives its instances' region rows and points."""
    inp, timer = run.inp, run.timer
    chunk = _Chunk(VoxelGrid(run.config.voxel_size))
    frames = _prefetch(
        lambda i: (inp.cap_labels if i in run.label_set else inp.cap).read(i), frame_ids, pool
    )
    for i in frame_ids:
        labelled = i in run.label_set
        t0 = time.perf_counter()
        frame = next(frames)
        t1 = time.perf_counter()
        timer.t["decode"] += t1 - t0
        # The scene cloud is fused in its own single thread (FIFO: same order, same
        # result); numpy releases the GIL in the heavy parts, so it overlaps labelling.
        chunk.scene_jobs.append(
            scene_pool.submit(_fuse, chunk.grid, frame, run.config.voxel_size,
                              inp.scene_stride, rays)
        )  # fmt: skip
        t2 = time.perf_counter()
        timer.t["unproject_write"] += t2 - t1
        frame_view = -1
        if inp.clip_encoder is not None:
            before = inp.clip_encoder.seconds
            chunk.views_emb.append(inp.clip_encoder.encode_images([frame.rgb]))
            chunk.views_frame.append(i)
            frame_view = run.n_views
            run.n_views += 1
            timer.t["model"] += inp.clip_encoder.seconds - before
        if not labelled:
            bar.update(1)
            continue
        insts = _frame_instances(run, frame)
        region_rows = _region_rows(run, chunk, frame, i, insts, frame_view)
        t5 = time.perf_counter()
        cflat, cinst = _sample_pixels(frame.depth, insts, run.config, i)
        if len(cflat):
            rows = _point_rows(frame, i, insts, cflat, cinst, region_rows, run.vocab, run.vindex)
            for k, v in rows.items():
                chunk.buf[k].append(v)
        timer.t["unproject_write"] += time.perf_counter() - t5
        bar.update(1)
    return chunk


def _frame_instances(run: _Run, frame) -> list:
    """The label source's checked instances of one frame, each with a non-empty mask (a box
    without one gets the depth-aware box mask)."""
    source, timer = run.inp.source, run.timer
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
    return insts


def _region_rows(run: _Run, chunk: _Chunk, frame, i, insts, frame_view) -> list[int]:
    """The view row of each instance: with CLIP, a new row per instance (its region crop, or
    the source's own region embedding, L2-normalised); without, ``frame_view`` (-1)."""
    clip_encoder, timer = run.inp.clip_encoder, run.timer
    region_rows = [frame_view] * len(insts)
    if clip_encoder is not None and insts:
        vdim = clip_encoder.dim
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
            chunk.views_emb.append(e[None].astype(np.float32))
            chunk.views_frame.append(i)
            region_rows[k] = run.n_views
            run.n_views += 1
    return region_rows


def _write_chunk(run: _Run, ci: int, frame_ids, chunk: _Chunk) -> dict:
    """Write chunk ``ci``'s files (atomically: its points shard when it has points, its scene
    voxel sums, its view rows) and return its ledger record."""
    out, vocab = run.out, run.vocab
    buf, views_emb, views_frame = chunk.buf, chunk.views_emb, chunk.views_frame
    files = {}
    npts = 0
    counts: dict[str, int] = {}
    if buf["xyz"]:
        part = {k: np.concatenate(v).astype(POINT_FIELDS[k][0], copy=False) for k, v in buf.items()}
        npts = check_points(part)
        rel = DatasetFolder.shard_name(ci)
        files[rel] = atomic_save_safetensors(out / rel, part)
        ids, cnt = np.unique(part["label"], return_counts=True)
        counts = {vocab[a]: int(b) for a, b in zip(ids, cnt, strict=True)}
    for job in chunk.scene_jobs:
        job.result()  # re-raises a fusion error here
    skeys, sacc = chunk.grid.sums()  # exact sums, so the parts merge into the one-pass grid
    rel = DatasetFolder.scene_part_name(ci)
    files[rel] = atomic_save_safetensors(out / rel, {"keys": skeys, "sums": sacc})
    chunk.grid = None
    del skeys, sacc
    if views_emb:
        rel = DatasetFolder.views_part_name(ci)
        files[rel] = atomic_save_safetensors(
            out / rel,
            {
                "view_embeddings": np.concatenate(views_emb).astype(np.float32),
                "view_frame": np.asarray(views_frame, np.int32),
            },
        )
    return {
        "chunk": ci,
        "frames": [frame_ids[0], frame_ids[-1]],
        "points": npts,
        "views": len(views_frame),
        "label_counts": counts,
        "vocabulary": list(vocab),
        "files": files,
    }


def _finalise(run: _Run, done: list[dict], *, capture, fp: str, resumed_from, t_start: float):
    """Merge the finished chunks: text embeddings, view table, scene cloud and bounds, then
    ``meta.json`` last; removes ``parts/``. Returns the :class:`BuildResult`."""
    out, config, inp, timer, vocab = run.out, run.config, run.inp, run.timer, run.vocab
    source, clip_encoder, text_encoder = inp.source, inp.clip_encoder, inp.text_encoder
    label_frames, frame_ids = inp.label_frames, inp.frame_ids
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
    ds = DatasetFolder(out)
    grid = VoxelGrid(config.voxel_size)
    for c in done:
        s = load_file(str(ds.scene_part(c["chunk"])))
        grid.add_reduced(s["keys"], s["sums"])
        del s
    scene_xyz, scene_rgb = grid.points()
    del grid
    lo, hi = scene_xyz.min(0).astype(np.float64), scene_xyz.max(0).astype(np.float64)
    for c in done:  # labelled points lie in the scene's voxels; include them to be exact
        if c["points"]:
            xyz = load_file(str(ds.shard(c["chunk"])))["xyz"]
            lo, hi = np.minimum(lo, xyz.min(0)), np.maximum(hi, xyz.max(0))
    emb = {}
    t_text = time.perf_counter()
    prompts = [normalize_text(n) for n in vocab]
    emb["text_embeddings"] = text_encoder.encode(prompts).astype(np.float32)
    timer.t["text_encoder"] += time.perf_counter() - t_text
    if clip_encoder is not None:
        vparts = [load_file(str(ds.views_part(c["chunk"]))) for c in done if c["views"]]
        emb["view_embeddings"] = np.concatenate([v["view_embeddings"] for v in vparts])
        emb["view_frame"] = np.concatenate([v["view_frame"] for v in vparts]).astype(np.int32)
    files = {
        ds.EMBEDDINGS: atomic_save_safetensors(ds.embeddings, emb),
        ds.SCENE: atomic_save_safetensors(ds.scene, {"xyz": scene_xyz, "rgb": scene_rgb}),
    }
    shards = [
        {"file": f, "points": c["points"], "sha256": d}
        for c in done
        for f, d in c["files"].items()
        if f.startswith(ds.POINTS + "/")
    ]
    timer.t["unproject_write"] += time.perf_counter() - t7 - timer.t["text_encoder"]
    summary = {
        "frames": len(frame_ids),
        "labelled_frames": len(label_frames),
        "points": total_points,
        "labels": dict(sorted(counts.items(), key=lambda kv: -kv[1])),
        "views": run.n_views,
        "scene_points": int(len(scene_xyz)),
        "scene_pixel_stride": inp.scene_stride,
        "resumed_from_frame": resumed_from,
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
        "capture": {"path": str(Path(capture).resolve()), "format": inp.cap.format},
        "frames": len(frame_ids),
        "label_frames": label_frames,
        "label_counts": summary["labels"],
        "build": _jsonable(vars(config)),
        "summary": summary,
    }
    if clip_encoder is None:
        meta["visual_disabled_reason"] = inp.visual_reason or "no CLIP encoder given"
    atomic_write_json(ds.meta, meta)
    shutil.rmtree(ds.parts_dir, ignore_errors=True)
    return BuildResult(out, summary)


def _prefetch(read, ids, pool, ahead: int = 4):
    """Yield ``read(i)`` for ``ids`` in order, decoding up to ``ahead`` frames in ``pool``."""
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
