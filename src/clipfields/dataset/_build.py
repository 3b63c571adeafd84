"""The streaming builder: capture + label source -> dataset folder, resumable
(:func:`build_dataset`).

:func:`build_dataset` runs its stages in order: open the capture (:func:`_open_capture`), the
labellers (:mod:`._chunks`: the label source and CLIP, in this process or on Ray workers,
:mod:`._ray`) and the text encoder (:func:`_open_inputs`), read the resume ledger
(:mod:`._ledger`), then label the chunks of frames (:meth:`ChunkLabeller.label
<clipfields.dataset._chunks.ChunkLabeller.label>`) and write each, in chunk order, before its
ledger record (:func:`_write_chunk`), and last finalise (:func:`_finalise`: text embeddings,
view table, scene cloud, ``meta.json``).
"""

from __future__ import annotations

import shutil
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from safetensors.numpy import load_file

from clipfields.dataset._chunks import (
    ChunkJob,
    ChunkLabeller,
    ChunkResult,
    LabellerInfo,
    new_timer,
)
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
from clipfields.dataset._storage import DATASET_VERSION, check_points
from clipfields.encoders import TextEncoder
from clipfields.errors import DatasetError
from clipfields.files import atomic_save_safetensors, atomic_write_json
from clipfields.fusion import VoxelGrid
from clipfields.geometry import unproject
from clipfields.ingest import pixel_stride_for
from clipfields.io import open_capture
from clipfields.runs import DatasetFolder, writer_lock
from clipfields.text import normalize_text

if TYPE_CHECKING:
    from clipfields.dataset._ray import RayConfig


@dataclass
class _Inputs:
    """What the builder itself reads: the capture (opened with the build's options), its
    frames and label frames, the scene pixel stride, the text encoder, and what the labellers
    made of the label source and CLIP (``info``)."""

    cap: object
    frame_ids: list[int]
    label_frames: list[int]
    scene_stride: int
    text_encoder: object
    info: LabellerInfo
    config: BuildConfig  # the build's, its voxel chosen (:func:`scene_voxel`) when it was None


@dataclass
class _Run:
    """The build-wide state the chunk writer shares: the output folder, the settings and
    inputs, the timer, the vocabulary so far (``vindex``: name -> row) and the views so far."""

    out: Path
    config: BuildConfig
    inp: _Inputs
    timer: dict[str, float]
    vocab: list[str]
    vindex: dict[str, int]
    n_views: int


class _InProcess:
    """One :class:`~clipfields.dataset._chunks.ChunkLabeller` in the builder's process."""

    def __init__(self, labeller: ChunkLabeller):
        self.labeller = labeller
        self.info = labeller.open()

    def results(self, jobs, bar):
        for job in jobs:
            yield self.labeller.label(job, on_frame=lambda: bar.update(1))

    def close(self) -> None:
        self.labeller.close()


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
    ray: RayConfig | None = None,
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
        ray: label the chunks on Ray workers (:class:`RayConfig`; the ``clipfields[ray]``
            extra), each making its own label source and CLIP from ``config`` (so ``source``
            and ``clip_encoder`` must be None); the capture's path must be readable on every
            node. The dataset is the one a build in this process writes (embeddings to float
            tolerance), and either kind of build resumes the other's.

    Returns:
        :class:`BuildResult` (``path``, ``summary`` with frames, labelled frames, points, label
        point counts, views, scene points, seconds per stage: summed over the workers with
        ``ray``, and then ``ray``: workers and restarted workers).

    Raises:
        ClipFieldsError: bad settings or input (named file and frame); DatasetError when
        ``out_dir`` holds a build with other settings or nothing gets labelled.
    """
    t_start = time.perf_counter()
    config = config or BuildConfig()
    config.check()
    if ray is not None:
        from clipfields.dataset._ray import import_ray  # lazy: Ray only when asked for

        ray.check()
        import_ray()  # no Ray installed: the one error, before anything is read or written
        if source is not None or clip_encoder is not None:
            raise DatasetError(
                "build_dataset(ray=...) makes the label source and CLIP on each Ray worker "
                "from BuildConfig.labels and BuildConfig.clip: pass source=None and "
                "clip_encoder=None"
            )
    out = Path(out_dir)
    _prepare_out(out, overwrite)
    with writer_lock(out, "building a dataset into it"):
        return _build_into(out, capture, config, source=source, text_encoder=text_encoder,
                           clip_encoder=clip_encoder, progress=progress, ray=ray,
                           t_start=t_start)  # fmt: skip


def _build_into(out: Path, capture, config: BuildConfig, *, source, text_encoder, clip_encoder,
                progress: bool, ray: RayConfig | None, t_start: float) -> BuildResult:  # fmt: skip
    """:func:`build_dataset` after its checks, ``out``'s writer lock held."""
    from tqdm import tqdm  # imported on use: importing clipfields.dataset stays light

    timer = new_timer()
    t0 = time.perf_counter()
    cap, frame_ids, config, scene_stride = _open_capture(capture, config)
    if ray is None:
        labellers = _InProcess(ChunkLabeller(capture, config, scene_stride, source=source,
                                             clip_encoder=clip_encoder, cap=cap))  # fmt: skip
    else:
        from clipfields.dataset._ray import RayLabellers  # lazy: Ray only when asked for

        labellers = RayLabellers(ray, capture, config, scene_stride)
    try:
        for message in labellers.info.warnings:  # re-emitted at build_dataset's caller's level
            warnings.warn(message, UserWarning, stacklevel=2)
        inp = _open_inputs(capture, config, cap, frame_ids, scene_stride, labellers.info,
                           text_encoder)  # fmt: skip
        timer["model_load"] += time.perf_counter() - t0  # capture open + model loading
        settings = _settings(capture, config, inp)
        fp = _fingerprint(settings)
        finished = _finished(out, fp)
        if finished is not None:
            return finished
        led = _open_ledger(out, fp, settings, inp.frame_ids, config.frames_per_shard,
                           config.vocabulary)  # fmt: skip
        chunks, done = led.chunks, led.done
        resumed_from = chunks[len(done)][0] if len(done) < len(chunks) else None
        run = _Run(out=out, config=config, inp=inp, timer=timer, vocab=led.vocab,
                   vindex={n: i for i, n in enumerate(led.vocab)},
                   n_views=sum(c["views"] for c in done))  # fmt: skip
        label_set = set(inp.label_frames)
        jobs = [
            ChunkJob(ci, chunks[ci], [i for i in chunks[ci] if i in label_set])
            for ci in range(len(done), len(chunks))
        ]
        if ray is not None and 0 < len(jobs) < ray.workers:
            warnings.warn(
                f"{len(jobs)} chunk(s) of BuildConfig.frames_per_shard {config.frames_per_shard} "
                f"frames to label on RayConfig.workers {ray.workers} workers: some stay idle "
                "(a smaller BuildConfig.frames_per_shard spreads the frames over more chunks)",
                UserWarning,
                stacklevel=2,
            )
        bar = tqdm(total=len(inp.frame_ids), initial=sum(len(chunks[k]) for k in range(len(done))),
                   desc="label", unit="frame", disable=None if progress else True)  # fmt: skip
        for res in labellers.results(jobs, bar):
            # --- write the chunk: files first (atomic), then the progress record -------------
            t6 = time.perf_counter()
            done.append(_write_chunk(run, res))
            _write_progress(led.path, fp, settings, done)
            timer["unproject_write"] += time.perf_counter() - t6
            for k, v in res.seconds.items():
                timer[k] += v
            del res
        bar.close()
        extra = None
        if ray is not None:
            extra = {"workers": ray.workers, "restarted_workers": labellers.restarted()}
    finally:
        labellers.close()
    resumed = resumed_from if led.prog is not None and done else None
    res = _finalise(run, done, capture=capture, fp=fp, resumed_from=resumed, t_start=t_start)
    if extra is not None:
        res.summary["ray"] = extra
    return res


def _open_capture(capture, config: BuildConfig):
    """Open the capture with the build's options: ``(capture, frame ids, config with its
    voxel chosen, scene pixel stride)``."""
    opts = dict(stride=config.stride, depth_min=config.depth_min, depth_max=config.depth_max)
    cap = open_capture(capture, config.format, **opts)
    frame_ids = cap.frame_ids
    if not frame_ids:
        raise DatasetError(f"{capture}: the capture has no frames (after BuildConfig.stride)")
    if config.voxel_size is None:
        config = replace(config, voxel_size=scene_voxel(_sample_scene(cap, frame_ids)))
    scene_stride = config.scene_pixel_stride
    if scene_stride is None:
        scene_stride = pixel_stride_for(cap.read(frame_ids[0]), config.voxel_size)
    return cap, frame_ids, config, scene_stride


def _open_inputs(capture, config, cap, frame_ids, scene_stride, info: LabellerInfo,
                 text_encoder) -> _Inputs:  # fmt: skip
    """Choose the label frames (those the label source annotates, ``info.frames``) and load
    the text encoder the caller did not give."""
    label_frames = choose_label_frames(frame_ids, config, info.frames)
    if not label_frames:
        annotated = info.frames
        extra = (
            f"; it annotates frames {sorted(annotated)[:10]}, the capture has frames "
            f"{frame_ids[0]}..{frame_ids[-1]}"
            if annotated
            else ""
        )
        raise DatasetError(
            f"{capture}: no frame to label (the label source annotates none of its frames{extra})"
        )
    if text_encoder is None:
        text_encoder = TextEncoder(config.text_encoder)
    return _Inputs(cap, frame_ids, label_frames, scene_stride, text_encoder, info, config)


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
        "source": inp.info.source,
        "text_encoder": inp.text_encoder.info(),
        "clip": inp.info.clip,
        "config": _jsonable(
            {
                k: v
                for k, v in vars(config).items()
                if k not in ("labels", "format", "text_encoder", "clip", "label_frames")
            }
        ),
    }


def _write_chunk(run: _Run, res: ChunkResult) -> dict:
    """Write one labelled chunk's files (atomically: its points shard when it has points, its
    scene voxel sums, its view rows), its labels and views renumbered into the dataset's
    (new labels join the vocabulary in the chunk's order, view rows follow the ones before),
    and return its ledger record."""
    out, vocab, vindex, ci = run.out, run.vocab, run.vindex, res.index
    lut = np.empty(len(res.vocabulary), np.int32)
    for k, name in enumerate(res.vocabulary):
        if name not in vindex:
            vindex[name] = len(vocab)
            vocab.append(name)
        lut[k] = vindex[name]
    files = {}
    npts = 0
    counts: dict[str, int] = {}
    if res.points is not None:
        part = dict(res.points)
        part["label"] = lut[part["label"]]
        view = part["view"]
        part["view"] = np.where(view >= 0, view + run.n_views, -1).astype(np.int32)
        npts = check_points(part)
        rel = DatasetFolder.shard_name(ci)
        files[rel] = atomic_save_safetensors(out / rel, part)
        ids, cnt = np.unique(part["label"], return_counts=True)
        counts = {vocab[a]: int(b) for a, b in zip(ids, cnt, strict=True)}
    rel = DatasetFolder.scene_part_name(ci)
    files[rel] = atomic_save_safetensors(out / rel, {"keys": res.scene_keys,
                                                     "sums": res.scene_sums})  # fmt: skip
    views = len(res.view_frame)
    if views:
        rel = DatasetFolder.views_part_name(ci)
        files[rel] = atomic_save_safetensors(
            out / rel,
            {"view_embeddings": res.view_embeddings.astype(np.float32),
             "view_frame": res.view_frame.astype(np.int32)},
        )  # fmt: skip
    run.n_views += views
    return {
        "chunk": ci,
        "frames": [res.frame_ids[0], res.frame_ids[-1]],
        "points": npts,
        "views": views,
        "label_counts": counts,
        "vocabulary": list(vocab),
        "files": files,
    }


def _finalise(run: _Run, done: list[dict], *, capture, fp: str, resumed_from, t_start: float):
    """Merge the finished chunks: text embeddings, view table, scene cloud and bounds, then
    ``meta.json`` last; removes ``parts/``. Returns the :class:`BuildResult`."""
    out, config, inp, timer, vocab = run.out, run.config, run.inp, run.timer, run.vocab
    info, text_encoder = inp.info, inp.text_encoder
    label_frames, frame_ids = inp.label_frames, inp.frame_ids
    # --- finalise: text embeddings, view table, scene cloud, meta.json last ------------------
    t7 = time.perf_counter()
    total_points = sum(c["points"] for c in done)
    if total_points == 0:
        raise DatasetError(
            f"{capture}: no labelled points in {len(label_frames)} label frame(s) "
            f"({info.source.get('name')}): no labels, or none with valid depth in "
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
    text_seconds = time.perf_counter() - t_text
    timer["text_encoder"] += text_seconds
    if info.clip is not None:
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
    timer["unproject_write"] += time.perf_counter() - t7 - text_seconds
    summary = {
        "frames": len(frame_ids),
        "labelled_frames": len(label_frames),
        "points": total_points,
        "labels": dict(sorted(counts.items(), key=lambda kv: -kv[1])),
        "views": run.n_views,
        "scene_points": int(len(scene_xyz)),
        "scene_pixel_stride": inp.scene_stride,
        "resumed_from_frame": resumed_from,
        "seconds": {k: round(v, 3) for k, v in timer.items()},
    }
    summary["seconds"]["total"] = round(time.perf_counter() - t_start, 3)
    meta = {
        "version": DATASET_VERSION,
        "complete": True,
        "fingerprint": fp,
        "vocabulary": list(vocab),
        "text_prompts": prompts,
        "background": info.background if info.background in vocab else None,
        "bounds": [lo.tolist(), hi.tolist()],
        "num_points": total_points,
        "shards": shards,
        "files": files,
        "visual": info.clip is not None,
        "text_encoder": text_encoder.info(),
        "clip": info.clip,
        "source": info.source,
        "capture": {"path": str(Path(capture).resolve()), "format": inp.cap.format},
        "frames": len(frame_ids),
        "label_frames": label_frames,
        "label_counts": summary["labels"],
        "build": _jsonable(vars(config)),
        "summary": summary,
    }
    if info.clip is None:
        meta["visual_disabled_reason"] = info.visual_reason or "no CLIP encoder given"
    atomic_write_json(ds.meta, meta)
    shutil.rmtree(ds.parts_dir, ignore_errors=True)
    return BuildResult(out, summary)
