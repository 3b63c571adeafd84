"""Keeping a memory up with a changing home (issue 27): a new capture of the same place added
to a run, its changes carved in, its field fine-tuned.

:func:`update_run` takes a run folder and a second posed capture:

1. the capture's label frames are labelled (:func:`clipfields.dataset.build_dataset`, with the
   run's text encoder, CLIP setting and everything-else class) into ``RUN/updates/NNN/new``;
2. every frame of it is tested against the current scene cloud
   (:func:`clipfields.geometry.observe_frames`): a point seen again gets this capture as its
   last sighting; a point some frame saw through and no frame saw is *carved*: it leaves the
   scene and is kept as gone (:class:`~clipfields.runs.Observations`, its label the nearest
   labelled point's of the run's dataset); a point out of view is kept as it was;
3. the scene becomes the kept points plus the new capture's cloud where no kept point lies
   (one voxel of the run's dataset);
4. the field is fine-tuned from the current weights (:func:`clipfields.train.train` with
   ``init``; at most :attr:`UpdateConfig.steps` steps, stopped by the plateau rule on the
   news, :attr:`UpdateConfig.eval_every`) on a draw of the new labelled points
   (:attr:`UpdateConfig.points`), a replay sample of the old ones (:attr:`UpdateConfig.replay`
   per new point, read from the run's memory-mapped dataset; none within two voxels of a
   carved point) and the carved points as the everything-else class (when the vocabulary has
   one); with nothing carved, no new label and the field already labelling the news as they
   are labelled, it takes no step (:attr:`UpdateResult.news_accuracy`). Labels the run never
   had join its vocabulary. Where the new capture labels a place the run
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

from clipfields.dataset import (
    BuildConfig,
    MappedPoints,
    PointDataset,
    build_dataset,
    check_contents,
    load_dataset,
    save_dataset,
)
from clipfields.errors import CaptureError, ClipFieldsError, RunError
from clipfields.field.model import FieldConfig
from clipfields.files import temp_dir_beside
from clipfields.frame import Frame
from clipfields.fusion import voxel_coords, voxel_keys
from clipfields.geometry import observe_frames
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
        points: the new capture's labelled points the fine-tuning trains on at most (a random
            draw of them when it has more; all of them decide the relabelling of step 4).
            A thousand frames' worth of a room repeats each surface many times; the
            fine-tuning draws ``batch_size`` points a step for a few tens of steps.
        steps: fine-tuning steps at most (the run's own training settings otherwise).
        eval_every, patience: the fine-tuning stops once the field's mean per-label accuracy
            on kept-back points of the news (the new capture's labelled points and the carved
            ones) has not risen by the run's ``min_delta`` for ``patience`` scorings
            ``eval_every`` steps apart, counting the score before the first step: a field
            that must learn a moved object trains while it learns, one with little to learn
            stops ``eval_every * patience`` steps in (and one with nothing to learn takes no
            step: :attr:`UpdateResult.news_accuracy`). Chosen with ``points`` on calibration
            homes 1-3 rearranged between two captures (``python -m
            experiments.update_settings``): every setting tried passed the issue's checks there;
            these took the fewest seconds.
        tolerance, relative: the depth agreement of
            :func:`~clipfields.geometry.observe_points`, ``tolerance + relative * z`` metres.
    """

    replay: float = 1.0
    points: int = 100_000
    steps: int = 300
    eval_every: int = 10
    patience: int = 2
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
        for name in ("points", "steps", "eval_every", "patience"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
                raise ClipFieldsError(f"UpdateConfig.{name} must be an integer >= 1, got {v!r}")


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
        news_accuracy: the previous field's mean per-label accuracy on (a draw of) the new
            capture's labelled points, or None when points were carved or labels gained (it
            must learn those) and it was not asked: at ``>= 1 - min_delta`` (the
            run's ``TrainConfig.min_delta``) the field has nothing to learn and is kept as it
            is (0 fine-tuning steps).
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
    news_accuracy: float | None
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
    merged = None  # the merged dataset, when this call merged it
    field, fcfg = load_field(prev.path)
    tc = TrainConfig.from_dict(cfg["train"])
    if not merged_dir.observations.is_file():  # written last: the merge is not done yet
        fresh = [p for p in (work.path.parent, work.path) if not p.exists()]
        try:
            if frames is not None:
                capture = _write_frames(frames, work, label_names)
                build = replace(build or BuildConfig(), format="scannet", stride=1)
            merged = _merge(prev, cfg, Path(capture), build, config, work, k, progress,
                            (field, fcfg["label_embeddings"], tc))  # fmt: skip
        except ClipFieldsError:  # refused: what this call began goes again
            for p in reversed(fresh):
                shutil.rmtree(p, ignore_errors=True)
            raise
    stats = merged_dir.read_meta().get("update")
    if not isinstance(stats, dict) or not {"seen", "carved", "kept", "added"} <= set(stats):
        raise RunError(f"{merged_dir.meta}: damaged (no update record); delete {work.path} and "
                       "rerun")  # fmt: skip
    run = work.run
    # the plateau rule on the news (the merged dataset's "validate_rows"), scored from the
    # start: a field with little to learn stops soon, one with a moved object trains on
    tc.steps, tc.minutes, tc.stop, tc.min_steps = config.steps, None, "plateau", 0
    tc.eval_every, tc.patience = config.eval_every, config.patience
    news_acc = stats.get("news_accuracy")
    if stats.get("nothing_to_learn"):
        tc.steps = 0  # the run is written with the field as it is
    res = train(merged_dir.path, run.path, tc, FieldConfig.from_dict(cfg["field"]),
                resume=run.is_run(), progress=progress, init=field, dataset=merged)  # fmt: skip
    return UpdateResult(run.path, k, stats["seen"], stats["carved"], stats["kept"],
                        stats["added"], int(stats.get("relabelled", 0)), stats["new_labels"],
                        news_acc, res, time.perf_counter() - t0)  # fmt: skip


def _news_accuracy(field, label_embeddings, xyz: np.ndarray, label: np.ndarray) -> float | None:
    """The mean per-label accuracy (each label among them counted once, as the plateau rule
    scores) of ``field`` on labelled points ``xyz [N,3]`` (metres), ``label [N]`` (into the
    field's vocabulary), labels by the nearest of ``label_embeddings [L, Dt]``; None without
    points. (On the ~100k points an update trains on: a few thousand would leave a rare label
    a handful of points, and the mean a noise of a few tenths of a percent.)"""
    if not len(xyz):
        return None
    pred = field.predict_labels(xyz, label_embeddings).numpy()
    true = np.asarray(label)
    return float(np.mean([np.mean(pred[true == v] == v) for v in np.unique(true)]))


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
           config: UpdateConfig, work: UpdateFolder, k: int, progress: bool,
           current: tuple) -> PointDataset:  # fmt: skip
    """Steps 1-3 and the dataset of step 4 (module docstring): write ``work.dataset`` (its
    ``meta.json`` ``"update"``: the counts and whether the field has anything to learn;
    ``"validate_rows"``: the news, what the fine-tuning's plateau rule scores) and its
    observations (last, the sign the merge is done). ``current``: the previous run's
    ``(field, label embeddings, TrainConfig)``. Returns the merged dataset."""
    # the old labelled points stay on disk: the replay reads the rows it draws
    old = load_dataset(cfg["dataset"], points=False)
    old_points = MappedPoints(Path(cfg["dataset"]), old.meta["shards"])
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
    new = build_dataset(capture, work.new.path, bc, progress=progress,
                        text_encoder=_KnownText(bc.text_encoder, old))  # fmt: skip
    new_ds = load_dataset(new.path)
    if new_ds.scene_xyz is None:
        raise RunError(f"{capture}: the new capture gave no scene cloud")
    if old.has_visual != new_ds.has_visual:
        raise ClipFieldsError("the run and the new capture disagree on the visual head (CLIP)")

    # 2. what the new frames say about the scene points
    cap = open_capture(capture, bc.format, stride=bc.stride, depth_min=bc.depth_min,
                       depth_max=bc.depth_max)  # fmt: skip
    seen, carved = observe_frames(old.scene_xyz, ((f.depth, f.K, f.pose) for f in cap),
                                  tolerance=config.tolerance, relative=config.relative)  # fmt: skip
    keep = ~carved

    # 3. the scene: kept points, then the new cloud where no kept point's voxel is
    fresh = ~_member(voxel_keys(new_ds.scene_xyz, voxel),
                     np.sort(voxel_keys(old.scene_xyz[keep], voxel)))  # fmt: skip
    scene_xyz = np.concatenate([old.scene_xyz[keep], new_ds.scene_xyz[fresh]])
    rgb = [old.scene_rgb, new_ds.scene_rgb]
    scene_rgb = (None if any(r is None for r in rgb)
                 else np.concatenate([rgb[0][keep], rgb[1][fresh]]))  # fmt: skip
    n_new = int(fresh.sum())
    carved_xyz = old.scene_xyz[carved]
    gone_label = _gone_labels(old_points, carved_xyz, 2 * voxel)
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
    n_train = min(len(new_ds), config.points)
    n_replay = int(round(config.replay * n_train))
    # the fine-tuning trains on a draw of the new points (the relabelling sees them all)
    pick = np.sort(rng.choice(len(new_ds), n_train, replace=False))
    # nothing carved, no label gained, and the field labels the drawn news as they are
    # labelled already (a place the news labels otherwise lowers this too): nothing to learn,
    # and no relabelling (the old labels the field learnt agree with the news)
    field, field_emb, tc = current
    news_acc = None
    if not (carved.any() or added):
        news_acc = _news_accuracy(field, field_emb, pn["xyz"][pick], pn["label"][pick])
    learn = news_acc is None or news_acc < 1 - tc.min_delta
    if learn:
        take, label, relabelled = _replay(old_points, pn, carved_xyz, old.scene_xyz[seen], voxel,
                                          n_replay, rng)  # fmt: skip
    else:
        take = _draw(len(old_points), n_replay, rng)
        label, relabelled = old_points.take(take, ["label"])["label"], 0
    pn = {n: a[pick] for n, a in pn.items()}
    replayed = old_points.take(take)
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
    points = {n: np.concatenate([p[n] for p in parts]) for n in replayed}
    ve = (None if old.view_embeddings is None
          else np.concatenate([old.view_embeddings, new_ds.view_embeddings]))  # fmt: skip
    vf = (None if old.view_frame is None or new_ds.view_frame is None
          else np.concatenate([old.view_frame, new_ds.view_frame]))  # fmt: skip
    prompts = list(old.meta.get("text_prompts") or old.vocabulary)
    prompts += [(new_ds.meta.get("text_prompts") or new_ds.vocabulary)[new_ds.vocabulary.index(v)]
                for v in added]  # fmt: skip
    news = [len(take), len(points["xyz"])]  # the new capture's points and the carved ones
    meta = {**old.meta, "vocabulary": vocab, "text_prompts": prompts, "heldout_frames": [],
            "validate_rows": news,
            "update": {"number": k, "capture": str(capture.resolve()), "time": stamp,
                       "seen": int(seen.sum()), "carved": int(carved.sum()),
                       "kept": int(keep.sum()), "added": n_new, "new_labels": added,
                       "replayed": int(len(take)), "relabelled": int(relabelled),
                       "news_accuracy": news_acc, "nothing_to_learn": not learn,
                       "new_points": int(len(new_ds))}}  # fmt: skip
    merged = PointDataset(points=points, vocabulary=vocab, text_embeddings=emb, bounds=old.bounds,
                          view_embeddings=ve, view_frame=vf, scene_xyz=scene_xyz,
                          scene_rgb=scene_rgb, meta=meta)  # fmt: skip
    check_contents(merged, cfg["dataset"])  # the replayed rows were read unchecked
    out, tmp = work.dataset, work.partial
    shutil.rmtree(tmp.path, ignore_errors=True)
    save_dataset(merged, tmp.path)
    merged_obs.save(tmp.observations)
    shutil.rmtree(out.path, ignore_errors=True)  # a partial one of a killed merge
    os.replace(tmp.path, out.path)
    return merged


def _gone_labels(old: MappedPoints, carved_xyz: np.ndarray, radius: float) -> np.ndarray:
    """``[C] int32``: the label of each carved point (``carved_xyz [C,3]``, metres), its nearest
    old labelled point within ``radius`` (-1: none). The tree holds only the labelled points
    in the carved points' bounds (a moved object's place, not the whole scene)."""
    out = np.full(len(carved_xyz), -1, np.int32)
    if not len(carved_xyz) or not len(old):
        return out
    lo, hi = carved_xyz.min(axis=0) - radius, carved_xyz.max(axis=0) + radius
    near = np.concatenate([np.nonzero(np.all((a["xyz"] >= lo) & (a["xyz"] <= hi), axis=1))[0]
                           + start for a, start in zip(old.arrays, old.starts, strict=False)])  # fmt: skip
    if len(near):
        got = old.take(near, ["xyz", "label"])
        d, j = cKDTree(got["xyz"]).query(carved_xyz, distance_upper_bound=radius, workers=-1)
        hit = np.isfinite(d)
        out[hit] = got["label"][j[hit]]
    return out


def _member(keys: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """``[N] bool``: which of ``keys [N] int64`` are among ``ref [M] int64``, **sorted**
    (``np.isin`` by binary search: on voxel keys many times faster than its hash path, and
    than its ``kind="sort"``, which sorts both every call)."""
    if not len(ref):
        return np.zeros(len(keys), bool)
    i = np.minimum(np.searchsorted(ref, keys), len(ref) - 1)
    return ref[i] == keys


def _replay(old: MappedPoints, new_points: dict, carved_xyz: np.ndarray, seen_xyz: np.ndarray,
            voxel: float, n: int, rng: np.random.Generator):  # fmt: skip
    """The old labelled points replayed: ``(rows [R] sorted, label [R] int32, relabelled)``,
    ``R <= n`` rows of ``old`` drawn at random (``rng``) among those that are not within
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
    new_points = _one_a_voxel(new_points, voxel)
    new_tree = cKDTree(new_points["xyz"]) if len(new_points["xyz"]) else None
    seen_keys = np.sort(voxel_keys(seen_xyz, voxel))
    N = len(old)
    order = rng.permutation(_draw(N, 2 * n + 1024, rng))  # the first candidates
    rows, labels, relabelled, at = [], [], 0, 0
    while at < N and sum(map(len, rows)) < n:
        need = n - sum(map(len, rows))
        if at >= len(order):  # too few passed: the rest of the rows, in random order
            rest = np.ones(N, bool)
            rest[order] = False
            order = np.concatenate([order, rng.permutation(np.nonzero(rest)[0])])
        cand = order[at : at + 2 * need + 1024]
        at += len(cand)
        # tested in row order (neighbours in space: the tree queries stay in cache, 5x faster
        # than in random order), chosen in random order
        back = np.argsort(cand)
        rows_sorted = cand[back]
        got = old.take(rows_sorted, ["xyz", "label"])
        xyz = got["xyz"]
        ok_s = np.ones(len(cand), bool)
        if carved_tree is not None:
            d, _ = carved_tree.query(xyz, distance_upper_bound=2 * voxel, workers=-1)
            ok_s &= ~np.isfinite(d)
        label_s, moved_s, excluded_s = _relabel(xyz, got["label"], new_points,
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


def _draw(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """``[<= k]`` sorted distinct indices into ``n``: ``k`` draws with replacement, made
    distinct (all of them when ``k >= n``): cheaper than ``rng.choice(replace=False)``, which
    shuffles all ``n`` when ``k`` is not tiny against it (a thousand-frame run's millions)."""
    if k >= n:
        return np.arange(n)
    x = np.sort(rng.integers(0, n, k))
    return x[np.r_[True, x[1:] != x[:-1]]]


def _one_a_voxel(points: dict, voxel: float) -> dict:
    """``{"xyz", "label"}`` of ``points``, one point (the first) for each voxel (edge
    ``voxel``) and label: the places a capture labels, each once (a thousand frames see each
    surface voxel many times; :func:`_relabel` asks only which labels lie near a point)."""
    label = points["label"].astype(np.int64)
    if not len(label):
        return {"xyz": points["xyz"], "label": points["label"]}
    ijk = voxel_coords(points["xyz"], voxel)
    ijk -= ijk.min(axis=0)
    # (voxel, label) packed in one int64 when the capture's extent and labels fit
    dims = (*(ijk.max(axis=0) + 1), int(label.max()) + 1)
    if np.prod(np.asarray(dims, np.float64)) < 2.0**62:
        key = ((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]) * dims[3] + label
        o = np.argsort(key, kind="stable")  # (np.unique's hash path is slower here)
        first = np.sort(o[np.r_[True, key[o[1:]] != key[o[:-1]]]])
    else:  # an absurd extent: sort the pairs
        _, first = np.unique(np.c_[ijk, label], axis=0, return_index=True)
        first.sort()
    return {"xyz": points["xyz"][first], "label": points["label"][first]}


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
    new points), ``seen_keys`` the sorted voxel keys (:func:`clipfields.fusion.voxel_keys`) of
    the seen places.
    """
    label = np.asarray(label).copy()
    none = np.zeros(len(xyz), bool)
    if not len(xyz) or new_tree is None:
        return label, none, none.copy()
    d, j = new_tree.query(xyz, distance_upper_bound=voxel, workers=-1)
    hit = np.nonzero(np.isfinite(d))[0]
    other = hit[new_points["label"][j[hit]] != label[hit]]
    again = _member(voxel_keys(xyz[other], voxel), seen_keys)
    relabelled, excluded = none, none.copy()
    relabelled[other[again]] = True
    excluded[other[~again]] = True
    label[other[again]] = new_points["label"][j[other[again]]]
    return label, relabelled, excluded


class _KnownText:
    """The run's text encoder as :func:`~clipfields.dataset.build_dataset` uses it: a prompt
    the run's dataset has an embedding of is answered from there, and the encoder itself
    (:class:`~clipfields.encoders.TextEncoder` of ``spec``) is loaded only for one it lacks
    (a label the run never had): a new capture of the same place mostly names the same
    things, and loading the encoder is a good part of an update's few seconds."""

    def __init__(self, spec: str | None, old: PointDataset):
        self.spec = spec
        self._info = dict(old.meta.get("text_encoder") or {})
        prompts = list(old.meta.get("text_prompts") or old.vocabulary)
        emb = np.asarray(old.text_embeddings, np.float32)
        self.known = dict(zip(prompts, emb, strict=False))
        self.dim = int(emb.shape[1])
        self.name = self._info.get("name")
        self.encoder = None
        self.seconds = 0.0

    def _real(self):
        if self.encoder is None:
            from clipfields.encoders import TextEncoder

            self.encoder = TextEncoder(self.spec)
            self._info = self.encoder.info()
        return self.encoder

    def info(self) -> dict:
        return dict(self._info) if self._info else self._real().info()

    def encode(self, texts: list[str], batch_size: int = 64) -> np.ndarray:
        """``[n,D] float32``: the known embeddings, the encoder's for the rest."""
        texts = list(texts)
        miss = [t for t in dict.fromkeys(texts) if t not in self.known]
        if miss:
            enc = self._real()
            self.known.update(zip(miss, enc.encode(miss, batch_size=batch_size), strict=True))
            self.seconds = enc.seconds
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self.known[t] for t in texts]).astype(np.float32)


def _encoder_name(info) -> str | None:
    """The spec to build an encoder a dataset recorded (``{"name", "path"}``): the local path
    when it still exists, else the name."""
    if not info:
        return None
    p = info.get("path")
    return p if p and Path(p).is_dir() else info.get("name")
