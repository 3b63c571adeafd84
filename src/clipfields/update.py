"""Keeping a memory up with a changing home (issue 27): a new capture of the same place added
to a run, its changes carved in, its field fine-tuned.

:func:`update_run` takes a run folder and a second posed capture:

1. the capture's label frames are labelled (:func:`clipfields.dataset.build_dataset`, with the
   run's text encoder, CLIP setting and everything-else class) into ``RUN/updates/NNN/new``;
2. every frame of it is tested against the current scene cloud
   (:func:`clipfields.geometry.observe_points`): a point seen again gets this capture as its
   last sighting; a point some frame saw through and no frame saw is *carved*: it leaves the
   scene and is kept as gone (:class:`~clipfields.runs.Observations`, its label the nearest
   labelled point's of the run's dataset); a point out of view is kept as it was;
3. the scene becomes the kept points plus the new capture's cloud where no kept point lies
   (one voxel of the run's dataset);
4. the field is fine-tuned from the current weights (:func:`clipfields.train.train` with
   ``init``, :attr:`UpdateConfig.steps` steps) on the new labelled points, a replay sample of
   the old ones (:attr:`UpdateConfig.replay` per new point; none within two voxels of a carved
   point) and the carved points as the everything-else class (when the vocabulary has one);
   labels the run never had join its vocabulary. Where the new capture labels a place the run
   labelled otherwise (a new labelled point within a voxel), the new label wins: an old point
   at a place the capture saw again is replayed with the new label (an object the new labels
   name otherwise answers with the new name; a gone object's base, which depth cannot tell
   from the floor it stood on, is replayed as floor), one elsewhere is not replayed;
5. the merged dataset and its observations go to ``RUN/updates/NNN/dataset``, the fine-tuned
   run to ``RUN/updates/NNN/run``.

Crash safety: until the update's run has finished, :meth:`clipfields.runs.RunFolder.current`
(what :func:`clipfields.memory.load` opens) stays the previous one; calling again resumes (the
merged dataset is written once, atomically; the run resumes from its last checkpoint).
"""

from __future__ import annotations

import csv
import datetime as _dt
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from clipfields.dataset import BuildConfig, PointDataset, build_dataset, load_dataset, save_dataset
from clipfields.errors import CaptureError, ClipFieldsError, RunError
from clipfields.field.model import FieldConfig
from clipfields.files import temp_dir_beside
from clipfields.frame import Frame
from clipfields.fusion import voxel_coords
from clipfields.geometry import observe_points
from clipfields.io import open_capture, validate_frame
from clipfields.io.scannet import LABEL_MAP_NAME
from clipfields.runs import (
    DatasetFolder,
    Observations,
    RunFolder,
    UpdateFolder,
    load_field,
    read_observations,
    read_run_config,
    writer_lock,
)
from clipfields.train import TrainConfig, TrainResult, train


@dataclass
class UpdateConfig:
    """How :func:`update_run` folds a new capture in.

    Attributes:
        replay: old labelled points trained beside each new one (a random sample of the run's
            dataset), so the fine-tuning does not forget what the new capture did not see.
        steps: fine-tuning steps (the run's own training settings otherwise; no plateau
            stop: its kept-back points cover the whole scene, not the places that changed).
        tolerance, relative: the depth agreement of
            :func:`~clipfields.geometry.observe_points`, ``tolerance + relative * z`` metres.
    """

    replay: float = 1.0
    steps: int = 300
    tolerance: float = 0.03
    relative: float = 0.02

    def check(self) -> None:
        """One :class:`ClipFieldsError` naming the field of an absurd value."""
        for name, v, lo in (("replay", self.replay, 0.0), ("tolerance", self.tolerance, 0.0),
                            ("relative", self.relative, 0.0)):  # fmt: skip
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= lo):
                raise ClipFieldsError(
                    f"UpdateConfig.{name} must be a finite number >= 0, got {v!r}"
                )
        if not (isinstance(self.steps, int) and self.steps >= 1):
            raise ClipFieldsError(f"UpdateConfig.steps must be an integer >= 1, got {self.steps!r}")


@dataclass
class UpdateResult:
    """What :func:`update_run` did.

    Attributes:
        run_dir: the update's fine-tuned run (what the memory opens now).
        update: its number (1 for the run's first update).
        seen, carved, kept, added: scene points of the previous memory seen again, carved
            away and kept, and new points added from the capture.
        relabelled: old labelled points that took the new capture's label (module
            docstring, step 4).
        new_labels: labels the vocabulary gained.
        train: the fine-tuning's :class:`~clipfields.train.TrainResult`.
        seconds: wall time of the whole update.
    """

    run_dir: Path
    update: int
    seen: int
    carved: int
    kept: int
    added: int
    relabelled: int
    new_labels: list
    train: TrainResult
    seconds: float


def update_run(
    run_dir: str | Path,
    capture: str | Path | Sequence[Frame],
    build: BuildConfig | None = None,
    config: UpdateConfig | None = None,
    *,
    label_names: Sequence[str] | None = None,
    progress: bool = True,
) -> UpdateResult:
    """Fold ``capture`` (a second posed capture of the run's place) into the run at
    ``run_dir`` as its next update (see the module docstring), or finish one that was stopped.

    Args:
        capture: a capture folder or file (any format :func:`clipfields.io.open_capture`
            reads), or the frames themselves: a sequence of :class:`~clipfields.frame.Frame`
            (``rgb [H,W,3] uint8``, ``depth [H,W] float32`` metres (0 invalid), one ``K [3,3]``
            for all, ``pose [4,4]`` camera-to-world; for ``gt`` labels ``labels["semantic"]
            [H,W]`` ids into ``label_names``), checked before anything is written and then
            kept with the update (``RUN/updates/NNN/frames``, a ScanNet-layout capture: depth
            in millimetres, so beyond 65.535 m it is invalid).
        build: how the new capture is labelled (:class:`~clipfields.dataset.BuildConfig`:
            ``labels``, ``label_frames``, ...); its text encoder, CLIP model, everything-else
            class and voxel are the run's own, whatever it says (frames: ``format`` and
            ``stride`` too; ``label_frames`` are positions in the sequence).
        config: :class:`UpdateConfig`.
        label_names: with frames, ``label_names[i]`` names label id ``i`` of their
            ``labels["semantic"]`` (id 0 is the everything-else class, whatever its name).

    An update whose merge is done and whose fine-tuning was stopped is finished whatever
    ``capture`` is; one stopped before (or refused with a :class:`ClipFieldsError`: its folder
    is removed again) starts over with ``capture``.

    Raises:
        RunError: not a run, or its dataset is gone; ClipFieldsError: a bad setting;
        CaptureError: a malformed frame (naming it).
    """
    t0 = time.perf_counter()
    base = RunFolder(run_dir)
    if not base.is_run():
        raise RunError(f"{base.path}: not a clipfields run folder")
    with writer_lock(base.path, "updating it"):
        return _update(base, capture, build, config, label_names, progress, t0)


def _update(base: RunFolder, capture, build, config, label_names, progress, t0) -> UpdateResult:
    """:func:`update_run`, the run folder's writer lock held."""
    config = config or UpdateConfig()
    config.check()
    frames = None if isinstance(capture, str | os.PathLike) else list(capture)
    if frames is not None:
        _check_frames(frames, label_names)
    done = base.updates()
    k = done[-1] if done and not base.update_run(done[-1]).is_finished() else (done or [0])[-1] + 1
    prev = base if k == 1 else base.update_run(k - 1)
    cfg = read_run_config(prev.path)
    if not cfg.get("dataset") or not DatasetFolder(cfg["dataset"]).is_dataset():
        raise RunError(f"{prev.config}: its dataset {cfg.get('dataset')!r} is gone")
    work = base.update(k)
    merged_dir = work.dataset
    if not merged_dir.observations.is_file():  # written last: the merge is not done yet
        fresh = [p for p in (work.path.parent, work.path) if not p.exists()]
        try:
            if frames is not None:
                capture = _write_frames(frames, work, label_names)
                build = replace(build or BuildConfig(), format="scannet", stride=1)
            _merge(prev, cfg, Path(capture), build, config, work, k, progress)
        except ClipFieldsError:  # refused: what this call began goes again
            for p in reversed(fresh):
                shutil.rmtree(p, ignore_errors=True)
            raise
    stats = merged_dir.read_meta().get("update")
    if not isinstance(stats, dict) or not {"seen", "carved", "kept", "added"} <= set(stats):
        raise RunError(f"{merged_dir.meta}: damaged (no update record); delete {work.path} and "
                       "rerun")  # fmt: skip
    run = work.run
    tc = TrainConfig.from_dict(cfg["train"])
    # a fixed number of steps: the plateau rule scores kept-back points over the whole scene,
    # blind to the few places that changed
    tc.steps, tc.minutes, tc.stop = config.steps, None, "steps"
    field, _ = load_field(prev.path)
    res = train(merged_dir.path, run.path, tc, FieldConfig.from_dict(cfg["field"]),
                resume=run.is_run(), progress=progress, init=field)  # fmt: skip
    return UpdateResult(run.path, k, stats["seen"], stats["carved"], stats["kept"],
                        stats["added"], int(stats.get("relabelled", 0)), stats["new_labels"], res,
                        time.perf_counter() - t0)  # fmt: skip


def _check_frames(frames: list[Frame], label_names: Sequence[str] | None) -> None:
    """:class:`CaptureError` naming the frame for a malformed one
    (:func:`clipfields.io.validate_frame`), a second camera (one ``K`` for all frames) or
    label ids ``label_names`` does not name; :class:`ClipFieldsError` for no frames."""
    if not frames:
        raise ClipFieldsError("no frames to add: give a capture or at least one Frame")
    if label_names is not None and not all(isinstance(n, str) for n in label_names):
        raise ClipFieldsError("label_names must be a list of strings")
    for f in frames:
        if not isinstance(f, Frame):
            raise ClipFieldsError(f"frames must be clipfields.frame.Frame, got {type(f).__name__}")
        validate_frame(f)
        if not np.allclose(f.K, frames[0].K, rtol=0, atol=1e-9):
            raise CaptureError("its intrinsics K differ from the first frame's: one update takes "
                               "the frames of one camera", f.source or None, f.index)  # fmt: skip
        sem = f.labels.get("semantic")
        if sem is None:
            continue
        names = 0 if label_names is None else len(label_names)
        if sem.size and (sem.min() < 0 or sem.max() >= max(names, 1) or sem.max() > 65535):
            raise CaptureError(f"labels['semantic'] holds ids {int(sem.min())}..{int(sem.max())}"
                               f", but label_names names {names}", f.source or None, f.index)  # fmt: skip


def _write_frames(frames: list[Frame], work: UpdateFolder, label_names) -> Path:
    """Write checked ``frames`` as a ScanNet-layout capture (:mod:`clipfields.io.scannet`:
    colour PNG, depth 16-bit PNG in millimetres (beyond 65.535 m: 0, invalid), pose text,
    ``labels["semantic"]`` and ``["instance"]`` 16-bit PNGs, the label map of ``label_names``)
    into ``work.frames``, atomically (a temp folder renamed); the update's earlier labelling of
    other frames, if any, is dropped. Returns the folder."""
    shutil.rmtree(work.new.path, ignore_errors=True)
    tmp = temp_dir_beside(work.frames)
    try:
        for d in ("color", "depth", "pose", "intrinsic", "label-filt", "instance-filt"):
            (tmp / d).mkdir()
        M = np.eye(4)
        M[:3, :3] = frames[0].K
        for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
            np.savetxt(tmp / "intrinsic" / name, M)
        if label_names is not None:
            with open(tmp / LABEL_MAP_NAME, "w", newline="") as fh:
                w = csv.writer(fh, delimiter="\t")
                w.writerow(["id", "raw_category", "category"])
                w.writerows([i, n, n] for i, n in enumerate(label_names) if i > 0)

        def png(path: Path, img: np.ndarray) -> None:
            ok, buf = cv2.imencode(".png", img)
            if not ok:
                raise OSError(f"cannot encode {path}")
            path.write_bytes(buf.tobytes())

        for i, f in enumerate(frames):
            png(tmp / "color" / f"{i}.png", cv2.cvtColor(f.rgb, cv2.COLOR_RGB2BGR))
            mm = np.rint(f.depth.astype(np.float64) * 1000)
            png(tmp / "depth" / f"{i}.png", np.where(mm <= 65535, mm, 0).astype(np.uint16))
            np.savetxt(tmp / "pose" / f"{i}.txt", f.pose)
            for name, folder in (("semantic", "label-filt"), ("instance", "instance-filt")):
                if name in f.labels:
                    ids = np.clip(f.labels[name], 0, 65535).astype(np.uint16)
                    png(tmp / folder / f"{i}.png", ids)
        shutil.rmtree(work.frames, ignore_errors=True)
        os.replace(tmp, work.frames)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return work.frames


def _merge(prev: RunFolder, cfg: dict, capture: Path, build: BuildConfig | None,
           config: UpdateConfig, work: UpdateFolder, k: int, progress: bool) -> None:  # fmt: skip
    """Steps 1-3 and the dataset of step 4 (module docstring): write ``work.dataset`` (its
    ``meta.json`` ``"update"``: the counts) and its observations (last, the sign the merge is
    done)."""
    old = load_dataset(cfg["dataset"])
    if old.scene_xyz is None:
        raise RunError(f"{cfg['dataset']}: the run's dataset has no scene cloud to update")
    obs = read_observations(cfg["dataset"], len(old.scene_xyz))
    if obs is None:  # the run's own capture: every point seen in capture 0
        first = (DatasetFolder(cfg["dataset"]).read_meta().get("capture") or {}).get("path")
        obs = Observations.first(len(old.scene_xyz), first)
    voxel = float((old.meta.get("build") or {}).get("voxel_size") or 0.02)
    bc = replace(build or BuildConfig(), text_encoder=_encoder_name(old.meta.get("text_encoder")),
                 clip=_encoder_name(old.meta.get("clip")) or "none",
                 background=old.meta.get("background"), voxel_size=voxel)  # fmt: skip
    new = build_dataset(capture, work.new.path, bc, progress=progress)
    new_ds = load_dataset(new.path)
    if new_ds.scene_xyz is None:
        raise RunError(f"{capture}: the new capture gave no scene cloud")
    if old.has_visual != new_ds.has_visual:
        raise ClipFieldsError("the run and the new capture disagree on the visual head (CLIP)")

    # 2. what the new frames say about the scene points
    seen = np.zeros(len(old.scene_xyz), bool)
    through = np.zeros(len(old.scene_xyz), bool)
    cap = open_capture(capture, bc.format, stride=bc.stride, depth_min=bc.depth_min,
                       depth_max=bc.depth_max)  # fmt: skip
    for f in cap:
        s, c = observe_points(old.scene_xyz, f.depth, f.K, f.pose, tolerance=config.tolerance,
                              relative=config.relative)  # fmt: skip
        seen |= s
        through |= c
    carved = through & ~seen
    keep = ~carved

    # 3. the scene: kept points, then the new cloud where no kept point's voxel is
    fresh = ~np.isin(_keys(new_ds.scene_xyz, voxel), _keys(old.scene_xyz[keep], voxel))
    scene_xyz = np.concatenate([old.scene_xyz[keep], new_ds.scene_xyz[fresh]])
    rgb = [old.scene_rgb, new_ds.scene_rgb]
    scene_rgb = (None if any(r is None for r in rgb)
                 else np.concatenate([rgb[0][keep], rgb[1][fresh]]))  # fmt: skip
    n_new = int(fresh.sum())
    carved_xyz = old.scene_xyz[carved]
    gone_label = _gone_labels(old, carved_xyz, 2 * voxel)
    last = np.where(seen, k, obs.last_seen).astype(np.int32)
    stamp = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    merged_obs = Observations(
        first_seen=np.concatenate([obs.first_seen[keep], np.full(n_new, k, np.int32)]),
        last_seen=np.concatenate([last[keep], np.full(n_new, k, np.int32)]),
        gone_xyz=np.concatenate([obs.gone_xyz, carved_xyz]).astype(np.float32),
        gone_label=np.concatenate([obs.gone_label, gone_label]).astype(np.int32),
        gone_last_seen=np.concatenate([obs.gone_last_seen, obs.last_seen[carved]]).astype(np.int32),
        gone_in=np.concatenate([obs.gone_in, np.full(len(carved_xyz), k, np.int32)]),
        captures=[*obs.captures, {"capture": str(capture.resolve()), "time": stamp}],
    )

    # 4. the points to fine-tune on: the new ones, a replay of the old, the carved as background
    vocab = list(old.vocabulary)
    added = [v for v in new_ds.vocabulary if v not in vocab]
    vocab += added
    emb = np.concatenate([old.text_embeddings] + [
        new_ds.text_embeddings[new_ds.vocabulary.index(v)][None] for v in added
    ]).astype(np.float32)  # fmt: skip
    lut = np.array([vocab.index(v) for v in new_ds.vocabulary], np.int32)
    pn = {n: a.copy() for n, a in new_ds.points.items()}
    pn["label"] = lut[pn["label"]]
    pn["instance"][:] = -1  # the new capture's ids are not the run's
    views = 0 if old.view_embeddings is None else len(old.view_embeddings)
    pn["view"] = np.where(pn["view"] >= 0, pn["view"] + views, -1).astype(np.int32)
    rng = np.random.default_rng(int(cfg["train"].get("seed", 0)) * 1_000_003 + k)
    take, label, relabelled = _replay(old, pn, carved_xyz, old.scene_xyz[seen], voxel,
                                      int(round(config.replay * len(new_ds))), rng)  # fmt: skip
    replayed = {n: a[take] for n, a in old.points.items()}
    replayed["label"] = label
    parts = [replayed, pn]
    bg = old.meta.get("background")
    if bg in vocab and len(carved_xyz):
        m = len(carved_xyz)
        parts.append({"xyz": carved_xyz.astype(np.float32),
                      "label": np.full(m, vocab.index(bg), np.int32),
                      "confidence": np.ones(m, np.float32), "instance": np.full(m, -1, np.int32),
                      "frame": np.full(m, -1, np.int32), "distance": np.ones(m, np.float32),
                      "view": np.full(m, -1, np.int32), "rgb": np.zeros((m, 3), np.uint8)})  # fmt: skip
    points = {n: np.concatenate([p[n] for p in parts]) for n in old.points}
    ve = (None if old.view_embeddings is None
          else np.concatenate([old.view_embeddings, new_ds.view_embeddings]))  # fmt: skip
    vf = (None if old.view_frame is None or new_ds.view_frame is None
          else np.concatenate([old.view_frame, new_ds.view_frame]))  # fmt: skip
    prompts = list(old.meta.get("text_prompts") or old.vocabulary)
    prompts += [(new_ds.meta.get("text_prompts") or new_ds.vocabulary)[new_ds.vocabulary.index(v)]
                for v in added]  # fmt: skip
    meta = {**old.meta, "vocabulary": vocab, "text_prompts": prompts, "heldout_frames": [],
            "update": {"number": k, "capture": str(capture.resolve()), "time": stamp,
                       "seen": int(seen.sum()), "carved": int(carved.sum()),
                       "kept": int(keep.sum()), "added": n_new, "new_labels": added,
                       "replayed": int(len(take)), "relabelled": int(relabelled),
                       "new_points": int(len(new_ds))}}  # fmt: skip
    merged = PointDataset(points=points, vocabulary=vocab, text_embeddings=emb, bounds=old.bounds,
                          view_embeddings=ve, view_frame=vf, scene_xyz=scene_xyz,
                          scene_rgb=scene_rgb, meta=meta)  # fmt: skip
    out, tmp = work.dataset, work.partial
    shutil.rmtree(tmp.path, ignore_errors=True)
    save_dataset(merged, tmp.path)
    merged_obs.save(tmp.observations)
    shutil.rmtree(out.path, ignore_errors=True)  # a partial one of a killed merge
    os.replace(tmp.path, out.path)


def _keys(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """``[N] int64``: the voxel of each of ``xyz [N,3]`` (metres) at edge ``voxel``, packed
    (:func:`clipfields.fusion.voxel_coords`, 21 bits an axis)."""
    ijk = voxel_coords(xyz, voxel) + (1 << 20)
    return (ijk[:, 0] << 42) | (ijk[:, 1] << 21) | ijk[:, 2]


def _gone_labels(old: PointDataset, carved_xyz: np.ndarray, radius: float) -> np.ndarray:
    """``[C] int32``: the label of each carved point (``carved_xyz [C,3]``, metres), its nearest
    old labelled point within ``radius`` (-1: none). The tree holds only the labelled points
    in the carved points' bounds (a moved object's place, not the whole scene)."""
    out = np.full(len(carved_xyz), -1, np.int32)
    if not len(carved_xyz) or not len(old):
        return out
    xyz = old.points["xyz"]
    lo, hi = carved_xyz.min(axis=0) - radius, carved_xyz.max(axis=0) + radius
    near = np.nonzero(np.all((xyz >= lo) & (xyz <= hi), axis=1))[0]
    if len(near):
        d, j = cKDTree(xyz[near]).query(carved_xyz, distance_upper_bound=radius)
        hit = np.isfinite(d)
        out[hit] = old.points["label"][near[j[hit]]]
    return out


def _replay(old: PointDataset, new_points: dict, carved_xyz: np.ndarray, seen_xyz: np.ndarray,
            voxel: float, n: int, rng: np.random.Generator):  # fmt: skip
    """The old labelled points replayed: ``(rows [R] sorted, label [R] int32, relabelled)``,
    ``R <= n`` rows of ``old.points`` drawn at random (``rng``) among those that are not within
    two voxels of a carved point (``carved_xyz [C,3]``: the carved place trains as the
    everything-else class) and not *excluded* by :func:`_relabel`, with their labels after it
    (``relabelled``: how many of them took the new capture's label).

    The candidates are taken in random order, twice as many as still needed at a time, and only
    they are tested: the cost follows the replay, not the run's whole labelled set (millions of
    points for a capture of a thousand frames)."""
    empty = np.zeros(0, np.intp)
    if n <= 0 or not len(old):
        return empty, np.zeros(0, np.int32), 0
    carved_tree = cKDTree(carved_xyz) if len(carved_xyz) else None
    new_tree = cKDTree(new_points["xyz"]) if len(new_points["xyz"]) else None
    seen_keys = np.unique(_keys(seen_xyz, voxel))
    order = rng.permutation(len(old))
    rows, labels, relabelled, at = [], [], 0, 0
    while at < len(order) and sum(map(len, rows)) < n:
        need = n - sum(map(len, rows))
        cand = order[at : at + 2 * need + 1024]
        at += len(cand)
        # tested in row order (neighbours in space: the tree queries stay in cache, 5x faster
        # than in random order), chosen in random order
        back = np.argsort(cand)
        rows_sorted = cand[back]
        xyz = old.points["xyz"][rows_sorted]
        ok_s = np.ones(len(cand), bool)
        if carved_tree is not None:
            d, _ = carved_tree.query(xyz, distance_upper_bound=2 * voxel)
            ok_s &= ~np.isfinite(d)
        label_s, moved_s, excluded_s = _relabel(xyz, old.points["label"][rows_sorted], new_points,
                                                new_tree, seen_keys, voxel)  # fmt: skip
        ok_s &= ~excluded_s
        ok, label, moved = np.empty_like(ok_s), np.empty_like(label_s), np.empty_like(moved_s)
        ok[back], label[back], moved[back] = ok_s, label_s, moved_s
        keep = np.nonzero(ok)[0][:need]
        rows.append(cand[keep])
        labels.append(label[keep])
        relabelled += int(moved[keep].sum())
    rows_a, labels_a = np.concatenate(rows), np.concatenate(labels)
    o = np.argsort(rows_a)
    return rows_a[o], labels_a[o].astype(np.int32), relabelled


def _relabel(xyz: np.ndarray, label: np.ndarray, new_points: dict, new_tree, seen_keys, voxel):
    """The labels old labelled points (``xyz [N,3]``, metres; ``label [N]``) are replayed
    with: ``(label [N] int32, relabelled [N] bool, excluded [N] bool)``.

    Where the new capture labels a place (a new labelled point within a voxel) otherwise than
    the run did, its label wins: at a place it saw again (the voxel of a scene point it saw,
    ``seen_xyz [S,3]``) the old point takes the new label (*relabelled*: an object the new
    labels call otherwise answers with the new name, and a gone object's base, which depth
    cannot tell from the floor it stood on, is replayed as floor); elsewhere neither label is
    sure and the point is not replayed (*excluded*). ``new_points["label"]`` indexes the
    merged vocabulary, as ``label`` does; ``new_tree`` is a KD-tree of its ``xyz`` (None: no
    new points), ``seen_keys`` the sorted voxel keys (:func:`_keys`) of the seen places.
    """
    label = np.asarray(label).copy()
    none = np.zeros(len(xyz), bool)
    if not len(xyz) or new_tree is None:
        return label, none, none.copy()
    d, j = new_tree.query(xyz, distance_upper_bound=voxel)
    hit = np.nonzero(np.isfinite(d))[0]
    other = hit[new_points["label"][j[hit]] != label[hit]]
    again = np.isin(_keys(xyz[other], voxel), seen_keys)
    relabelled, excluded = none, none.copy()
    relabelled[other[again]] = True
    excluded[other[~again]] = True
    label[other[again]] = new_points["label"][j[other[again]]]
    return label, relabelled, excluded


def _encoder_name(info) -> str | None:
    """The spec to build an encoder a dataset recorded (``{"name", "path"}``): the local path
    when it still exists, else the name."""
    if not info:
        return None
    p = info.get("path")
    return p if p and Path(p).is_dir() else info.get("name")
