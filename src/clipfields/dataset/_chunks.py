"""What labels one chunk of frames: :class:`ChunkLabeller` (the capture, the label source and
CLIP, loaded once) and its :class:`ChunkResult`.

:func:`~clipfields.dataset.build_dataset` cuts the capture into chunks of
``BuildConfig.frames_per_shard`` frames. A labeller labels one chunk at a time
(:meth:`ChunkLabeller.label`): every frame feeds the chunk's scene voxel sums and, with CLIP,
one view row; a label frame also gives its instances' region rows and its points (sampled and
unprojected by :mod:`._points`). A result is numbered within its chunk (``label`` indexes the
chunk's own vocabulary, ``view`` counts the chunk's view rows from 0), so it does not depend
on the chunks before it; the builder renumbers the results into the dataset's as it writes
them in chunk order. One labeller in the builder's process, or one per Ray worker
(:mod:`._ray`), therefore give the same dataset.
"""

from __future__ import annotations

import os
import time
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from clipfields.dataset._config import BuildConfig
from clipfields.dataset._points import _point_rows, _sample_pixels
from clipfields.dataset._storage import POINT_FIELDS
from clipfields.encoders import load_clip
from clipfields.errors import CaptureError
from clipfields.fusion import VoxelGrid
from clipfields.ingest import RayCache, reduce_frame
from clipfields.io import open_capture
from clipfields.labels import check_instance, make_source
from clipfields.labels.boxes import depth_box_mask


def new_timer() -> dict[str, float]:
    """Seconds per build stage: ``model_load`` (capture open and model loading), ``decode``
    (reading frames), ``model`` (label source and CLIP), ``unproject_write`` (points, scene
    fusion, files), ``text_encoder`` (the vocabulary's text embeddings)."""
    return dict.fromkeys(("model_load", "decode", "model", "unproject_write", "text_encoder"), 0.0)


@dataclass
class LabellerInfo:
    """What the builder needs to know of a labeller's label source and CLIP (the settings
    fingerprint and ``meta.json`` record them).

    Attributes:
        source: the label source's ``describe()``.
        background: the source's everything-else class name, or None.
        frames: the capture frames the source annotates (``labelme``), or None: any.
        clip: the CLIP encoder's ``info()`` (name, dim, path), or None when CLIP is off.
        visual_reason: why CLIP is off (None when it is on).
        warnings: the messages of the warnings loading raised (the builder re-emits them).
        seconds: time spent opening the capture and loading the models, seconds.
        pid: the labeller's process id.
    """

    source: dict
    background: str | None
    frames: list[int] | None
    clip: dict | None
    visual_reason: str | None
    warnings: list[str]
    seconds: float
    pid: int


@dataclass
class ChunkJob:
    """One chunk to label: its index ``index`` (the ledger's chunk number), its capture frame
    indices ``frame_ids`` (in order) and those of them that carry labels, ``labelled``."""

    index: int
    frame_ids: list[int]
    labelled: list[int]


@dataclass
class ChunkResult:
    """One labelled chunk, numbered within the chunk.

    Attributes:
        index, frame_ids: the :class:`ChunkJob`'s.
        points: the :data:`~clipfields.dataset.POINT_FIELDS` arrays of the chunk's points (in
            frame order), or None when it has none; ``label`` indexes ``vocabulary``,
            ``view`` the rows of ``view_embeddings`` (-1 none).
        vocabulary: ``BuildConfig.vocabulary`` (the user's names), then every other label of
            the chunk's points in order of first appearance.
        view_embeddings: ``[V,Dc] float32`` L2-normalised view and region embeddings (V = 0
            when CLIP is off); view_frame: ``[V] int32`` the frame of each row.
        scene_keys, scene_sums: the chunk's scene voxel keys and exact sums
            (:meth:`clipfields.fusion.VoxelGrid.sums`).
        seconds: the time per stage (:func:`new_timer`) labelling it took.
    """

    index: int
    frame_ids: list[int]
    points: dict[str, np.ndarray] | None
    vocabulary: list[str]
    view_embeddings: np.ndarray
    view_frame: np.ndarray
    scene_keys: np.ndarray
    scene_sums: np.ndarray
    seconds: dict[str, float]


@dataclass
class _State:
    """A chunk's labelling state: its vocabulary so far (``vindex``: name -> row), its view
    rows, the point rows per field, the scene grid and the fusion jobs filling it."""

    grid: VoxelGrid
    vocab: list[str]
    vindex: dict[str, int]
    timer: dict[str, float]
    buf: dict[str, list] = field(default_factory=lambda: {k: [] for k in POINT_FIELDS})
    views_emb: list = field(default_factory=list)
    views_frame: list = field(default_factory=list)
    scene_jobs: list = field(default_factory=list)


class ChunkLabeller:
    """Labels chunks of one capture's frames: the capture, the label source and CLIP are
    opened on first use (:meth:`open`) and kept, so a Ray worker loads its models once, and
    again only after a restart.

    Args:
        capture: the capture folder or file.
        config: the build's settings, with ``voxel_size`` chosen (not None).
        scene_stride: the scene cloud's pixel stride (pixels).
        source, clip_encoder: a ready label source / CLIP encoder instead of
            ``config.labels`` / ``config.clip`` (the builder's process only).
        cap: the capture already opened with ``config``'s options (the builder's process).
        device: the torch device the models run on (``"cpu"``, ``"cuda"``).
    """

    def __init__(self, capture, config: BuildConfig, scene_stride: int, *, source=None,
                 clip_encoder=None, cap=None, device: str = "cpu"):  # fmt: skip
        if config.voxel_size is None:
            raise ValueError("ChunkLabeller needs the build's voxel_size chosen")
        self.capture = str(capture)
        self.config = config
        self.scene_stride = int(scene_stride)
        self.device = device
        self._given = (source, clip_encoder, cap)
        self._info: LabellerInfo | None = None

    def open(self) -> LabellerInfo:
        """Open the capture, make the label source and load CLIP (once); what they are."""
        if self._info is not None:
            return self._info
        t0 = time.perf_counter()
        config = self.config
        source, clip_encoder, cap = self._given
        opts = dict(stride=config.stride, depth_min=config.depth_min, depth_max=config.depth_max)
        if cap is None:
            cap = open_capture(self.capture, config.format, **opts)
        if source is None:
            source = make_source(
                config.labels,
                cap,
                vocabulary=config.vocabulary,
                detector_model=config.detector_model,
                sam=config.sam,
                threshold=config.detector_threshold,
                device=self.device,
                background=config.background,
            )
        self.cap = cap
        self.cap_labels = (
            open_capture(self.capture, cap.format, load_labels=True, **opts)
            if getattr(source, "needs_frame_labels", False)
            else cap
        )
        self.source = source
        caught: list = []
        if clip_encoder is None:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                clip_encoder, visual_reason = load_clip(config.clip, device=self.device)
        else:
            visual_reason = None
        self.clip_encoder = clip_encoder
        # decoding releases the GIL: overlap it; the scene cloud is fused in its own thread
        self._pool = ThreadPoolExecutor(max_workers=2)
        self._scene_pool = ThreadPoolExecutor(max_workers=1)
        self._rays = RayCache()  # used by the one scene thread only
        frames = getattr(source, "frames", None)
        self._info = LabellerInfo(
            source=source.describe(),
            background=getattr(source, "background", None),
            frames=None if frames is None else sorted(int(i) for i in frames),
            clip=None if clip_encoder is None else clip_encoder.info(),
            visual_reason=visual_reason,
            warnings=[str(w.message) for w in caught],
            seconds=time.perf_counter() - t0,
            pid=os.getpid(),
        )
        return self._info

    def close(self) -> None:
        """Stop the decoding and fusion threads."""
        if self._info is not None:
            self._pool.shutdown(wait=True)
            self._scene_pool.shutdown(wait=True)

    def label(self, job: ChunkJob, on_frame=None) -> ChunkResult:
        """Read and label one chunk's frames, in order (``on_frame()`` after each)."""
        self.open()
        config, timer = self.config, new_timer()
        vocab = list(config.vocabulary or [])
        st = _State(VoxelGrid(config.voxel_size), vocab, {n: i for i, n in enumerate(vocab)},
                    timer)  # fmt: skip
        label_set = set(job.labelled)
        frames = _prefetch(
            lambda i: (self.cap_labels if i in label_set else self.cap).read(i),
            job.frame_ids,
            self._pool,
        )
        for i in job.frame_ids:
            t0 = time.perf_counter()
            frame = next(frames)
            t1 = time.perf_counter()
            timer["decode"] += t1 - t0
            # FIFO in one thread: same order, same result; numpy releases the GIL in the heavy
            # parts, so fusion overlaps labelling.
            st.scene_jobs.append(
                self._scene_pool.submit(_fuse, st.grid, frame, config.voxel_size,
                                        self.scene_stride, self._rays)
            )  # fmt: skip
            timer["unproject_write"] += time.perf_counter() - t1
            frame_view = -1
            if self.clip_encoder is not None:
                before = self.clip_encoder.seconds
                st.views_emb.append(self.clip_encoder.encode_images([frame.rgb]))
                st.views_frame.append(i)
                frame_view = len(st.views_frame) - 1
                timer["model"] += self.clip_encoder.seconds - before
            if i in label_set:
                insts = self._frame_instances(frame, timer)
                region_rows = self._region_rows(st, frame, i, insts, frame_view)
                t5 = time.perf_counter()
                cflat, cinst = _sample_pixels(frame.depth, insts, config, i)
                if len(cflat):
                    rows = _point_rows(frame, i, insts, cflat, cinst, region_rows, st.vocab,
                                       st.vindex)  # fmt: skip
                    for k, v in rows.items():
                        st.buf[k].append(v)
                timer["unproject_write"] += time.perf_counter() - t5
            if on_frame is not None:
                on_frame()
        return self._result(job, st)

    def _result(self, job: ChunkJob, st: _State) -> ChunkResult:
        t0 = time.perf_counter()
        points = None
        if st.buf["xyz"]:
            points = {
                k: np.concatenate(v).astype(POINT_FIELDS[k][0], copy=False)
                for k, v in st.buf.items()
            }
        for j in st.scene_jobs:
            _result(j)  # re-raises a fusion error here
        keys, sums = st.grid.sums()  # exact sums: the chunks merge into the one-pass grid
        dim = 0 if self.clip_encoder is None else self.clip_encoder.dim
        emb = np.concatenate(st.views_emb).astype(np.float32) if st.views_emb else None
        st.timer["unproject_write"] += time.perf_counter() - t0
        return ChunkResult(
            index=job.index,
            frame_ids=list(job.frame_ids),
            points=points,
            vocabulary=st.vocab,
            view_embeddings=np.zeros((0, dim), np.float32) if emb is None else emb,
            view_frame=np.asarray(st.views_frame, np.int32),
            scene_keys=keys,
            scene_sums=sums,
            seconds=st.timer,
        )

    def _frame_instances(self, frame, timer) -> list:
        """The label source's checked instances of one frame, each with a non-empty mask (a
        box without one gets the depth-aware box mask)."""
        source = self.source
        before = getattr(source, "model_seconds", 0.0)
        t3 = time.perf_counter()
        raw = source(frame)
        t4 = time.perf_counter()
        model_dt = getattr(source, "model_seconds", 0.0) - before
        timer["model"] += model_dt
        timer["unproject_write"] += max(t4 - t3 - model_dt, 0.0)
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

    def _region_rows(self, st: _State, frame, i, insts, frame_view) -> list[int]:
        """The view row of each instance: with CLIP, a new row per instance (its region crop,
        or the source's own region embedding, L2-normalised); without, ``frame_view`` (-1)."""
        clip_encoder = self.clip_encoder
        region_rows = [frame_view] * len(insts)
        if clip_encoder is not None and insts:
            vdim = clip_encoder.dim
            need = [k for k, it in enumerate(insts) if it.region_embedding is None]
            before = clip_encoder.seconds
            emb = clip_encoder.encode_regions(frame.rgb, [insts[k].bbox() for k in need])
            st.timer["model"] += clip_encoder.seconds - before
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
                st.views_emb.append(e[None].astype(np.float32))
                st.views_frame.append(i)
                region_rows[k] = len(st.views_frame) - 1
        return region_rows


def _fuse(grid, frame, voxel_size, scene_stride, rays) -> None:
    """Fuse one frame into the chunk's scene grid (run in the one scene thread)."""
    keys, acc, _ = reduce_frame(frame, voxel_size, scene_stride, rays)
    grid.add_reduced(keys, acc)


def _result(f):
    """``f.result()``, waited for by polling: a Ctrl-C that lands while ``Future.result`` waits
    on its condition can leave the condition's lock released and raise "cannot release
    un-acquired lock" instead of KeyboardInterrupt (a CI run's label signal test did); a sleep
    is interrupted cleanly."""
    while not f.done():
        time.sleep(0.002)
    return f.result()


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
        yield _result(f)
