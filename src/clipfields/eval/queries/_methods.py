"""The query table's methods: the field (the candidate settings :data:`FIELD_CANDIDATES`,
:func:`field_config`, the scene's dataset and a memory of a field trained on it) and the baselines answering the
same queries (:class:`Baselines`: the voxel map and 2D reprojection), each giving an
:class:`Answer`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.errors import ClipFieldsError
from clipfields.eval.apc import (
    demo_field_config,
)
from clipfields.eval.baselines import Reprojection, VoxelMap
from clipfields.eval.field_method import EVAL_GRID, EVAL_HIDDEN
from clipfields.eval.queries._scenes import QueryScene
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.memory import Memory, load
from clipfields.objects import connected_components
from clipfields.text import normalize_text
from clipfields.train import TrainConfig, fit, train

#: The field settings ``--select`` compares (the demo uses the chosen one).
FIELD_CANDIDATES = {
    "compact-lr1e-3-150": {"grid": "compact", "lr": 1e-3, "steps": 150},
    "compact-lr1e-2-150": {"grid": "compact", "lr": 1e-2, "steps": 150},
    "compact-lr1e-2-300": {"grid": "compact", "lr": 1e-2, "steps": 300},
    "eval-lr1e-2-150": {"grid": "eval", "lr": 1e-2, "steps": 150},
}


def field_config(kind: str, text_dim: int, clip_dim: int | None = None):
    """``"compact"``: :func:`clipfields.eval.apc.demo_field_config`; ``"eval"``: the evaluation's
    field (:data:`clipfields.eval.field_method.EVAL_GRID`, heads of 256)."""

    if kind == "compact":
        return demo_field_config(clip_dim, text_dim)
    if kind == "eval":
        return FieldConfig(grid=HashGridConfig(**EVAL_GRID), hidden=EVAL_HIDDEN,
                           text_dim=text_dim, clip_dim=clip_dim)  # fmt: skip
    raise ClipFieldsError(f"unknown field kind {kind!r}")


def build_dataset_for(scene: QueryScene, out: Path, progress: bool = False,
                      default: bool = False) -> Path:  # fmt: skip
    """The ``gt`` dataset of the scene's label frames (CLIP off), built once into ``out``;
    ``default``: at the voxel :func:`clipfields.dataset.scene_voxel` chooses (what
    ``clipfields build`` does), not the scene's ``voxel_size``."""

    bc = BuildConfig(labels="gt", label_frames=list(scene.label_frames), clip="none",
                     background=scene.background, format=scene.format,
                     voxel_size=None if default else scene.voxel_size)  # fmt: skip
    return build_dataset(scene.capture, out, bc, progress=progress).path


#: ``field_memory`` settings meaning "what ``clipfields build`` does with no training flags".
DEFAULT_TRAIN = {"default": True}


def train_configs(ds, settings: dict) -> tuple[TrainConfig, FieldConfig | None]:
    """The configs of ``settings`` for the dataset ``ds``: ``grid`` (``"compact"``, ``"eval"``
    or a dict of :class:`~clipfields.field.HashGridConfig` fields), ``lr``, ``steps``, and
    optionally ``batch``, ``seed``, ``hidden``, ``preset``; :data:`DEFAULT_TRAIN`:
    ``TrainConfig()`` and no field config (:func:`clipfields.train.auto_field_config`)."""
    if settings.get("default"):
        return TrainConfig(checkpoint_every=0), None
    text_dim = int(ds.text_embeddings.shape[1])
    g = settings["grid"]
    if isinstance(g, dict):
        fc = FieldConfig(grid=HashGridConfig(**g), text_dim=text_dim, clip_dim=None)
    else:
        fc = field_config(g, text_dim)
    if "hidden" in settings:
        fc.hidden = int(settings["hidden"])
    common = {"steps": int(settings["steps"]), "checkpoint_every": 0,
              "seed": int(settings.get("seed", 0))}  # fmt: skip
    if "preset" in settings:  # as `clipfields build --preset P --steps N --seed S`
        extra = {"lr": float(settings["lr"])} if "lr" in settings else {}
        extra |= {"batch_size": int(settings["batch"])} if "batch" in settings else {}
        return TrainConfig.preset(settings["preset"], **common, **extra), fc
    tc = TrainConfig(batch_size=int(settings.get("batch", 2048)), lr=float(settings["lr"]),
                     stop="steps", **common)  # fmt: skip
    return tc, fc


def field_memory(dataset: Path, settings: dict, run: Path | None = None,
                 progress: bool = False) -> Memory:  # fmt: skip
    """A memory of a field trained with ``settings`` (:func:`train_configs`) on the dataset
    folder: fitted in RAM (:func:`~clipfields.train.fit`, :meth:`Memory.from_field`), or,
    with ``run``, a run folder :func:`~clipfields.train.train` writes there (kept, for
    ``--run``), loaded. Both give the same answers."""
    ds = load_dataset(dataset)
    tc, fc = train_configs(ds, settings)
    if run is None:
        return Memory.from_field(fit(ds, tc, fc, progress=progress), ds)
    train(dataset, run, tc, fc, progress=progress, dataset=ds)
    return load(run, progress=False)


def _vocab_ids(capture, vocabulary: list[str], background: str) -> np.ndarray:
    """Lookup ``capture id -> vocabulary index`` (-1: not in the vocabulary)."""
    lut = np.full(len(capture.label_names), -1, np.int32)
    for i, n in enumerate(capture.label_names):
        name = background if i == 0 else n
        if name in vocabulary:
            lut[i] = vocabulary.index(name)
    return lut


@dataclass
class Answer:
    """One method's answer to one query: ``label`` chosen, ``point`` ``[3]`` (3D methods),
    ``found`` and the rule's ``evidence``."""

    label: str | None
    point: np.ndarray | None
    found: bool | None
    evidence: dict | None = None
    extra: dict = field(default_factory=dict)


class Baselines:
    """The voxel map and reprojection fitted on the label frames' ground truth, answering
    queries by the scene label closest in text (see the module docstring)."""

    def __init__(self, scene: QueryScene, capture, mem):

        self.vocab = list(mem.vocabulary)
        self.lut = _vocab_ids(capture, self.vocab, scene.background)
        C = len(self.vocab)
        self.vm = VoxelMap(C)
        self.rp = Reprojection(C)
        for i in scene.label_frames:
            f = capture.read(i)
            lab = self.lut[f.labels["semantic"]]
            self.vm.add_view(f.depth, f.K, f.pose, lab)
            self.rp.add_view(f.depth, f.K, f.pose, lab)
        self.vm.build()
        vlab = np.argmax(self.vm.votes, axis=1)
        self.present = sorted(set(vlab.tolist()))
        self.parts = {}
        cell = 2.5 * self.vm.voxel_size
        for j in self.present:
            c = self.vm.centres[vlab == j]
            comp = connected_components(c, cell)
            big = c[comp == 0]
            self.parts[j] = big[np.argmin(np.linalg.norm(big - big.mean(0), axis=1))]
        self.mem = mem
        # the same references as the field's rule (near a label of the run's vocabulary)
        self.E_ref, self.ref_near = mem._reference()
        self.capture = capture
        self.scene = scene
        self._views = {}

    def choose(self, text: str) -> tuple[int, float, np.ndarray]:
        q = self.mem.query_embedding(text)[0]
        cos = self.mem.label_embeddings[self.present] @ q
        k = int(np.argmax(cos))
        return self.present[k], float(cos[k]), q

    def voxelmap(self, text: str) -> Answer:
        j, c, q = self.choose(text)
        found, ev = self.mem.found_rule.decide(c, self.E_ref @ q, self.ref_near)
        return Answer(self.vocab[j], self.parts[j], found, ev)

    def view(self, i: int):
        if i not in self._views:
            f = self.capture.read(i)
            lab, _ = self.rp.segment(f.depth, f.K, f.pose)
            self._views[i] = (lab, f.labels["semantic"], f.depth > 0)
        return self._views[i]

    def reprojection(self, text: str, expect) -> list[dict]:
        """Per test frame that shows an expected object: ``{"frame", "hit", "object"}``."""
        from scipy import ndimage

        j, _, _ = self.choose(text)
        want = {normalize_text(e) for e in expect}
        names = [self.scene.background if i == 0 else n for i, n in
                 enumerate(self.capture.label_names)]  # fmt: skip
        ids = [i for i, n in enumerate(names) if normalize_text(n) in want]
        out = []
        for i in self.scene.test_frames:
            lab, gt, valid = self.view(i)
            if np.isin(gt[valid], ids).sum() < self.scene.min_view_pixels:
                continue
            m = (lab == j) & valid
            if not m.any():
                out.append({"frame": i, "hit": False, "object": None})
                continue
            cc, n = ndimage.label(m)
            big = cc == (1 + int(np.argmax(np.bincount(cc[m])[1:])))
            ys, xs = np.nonzero(big)
            k = int(np.argmin((ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2))
            g = int(gt[ys[k], xs[k]])
            out.append({"frame": i, "hit": g in ids, "object": names[g]})
        return out
