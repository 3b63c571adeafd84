"""The CLIP-Field as an evaluation method: fitted on the harness's per-pixel labels.

The field sees exactly what the baselines see: the labelled views' pixels with depth become a
:class:`~clipfields.dataset.PointDataset` (world xyz, label, confidence = the label's weight,
instance id = the id of the capture's instance mask at the pixel, as
:func:`clipfields.dataset.build_dataset` takes it from the ``gt`` source; -1 = no instance where
that id is 0 and everywhere for labels without instance masks, e.g. the FCN's; the class id is
never taken for an instance id, so two objects of one class stay two instances), the vocabulary
is the scene's label set as text (``"background"``, ``"creativity chenille stems"``...) embedded
by Sentence-BERT (:class:`clipfields.encoders.TextEncoder`), and the field is trained by
:func:`clipfields.train.train` into a run folder and read back by
:func:`clipfields.train.load_field`, so the evaluation exercises the real run format.

Segmentation of a test view: every pixel with depth is unprojected and queried; class scores are
``softmax(logit_scale * cos(semantic(x), label_embedding))`` over the label set (the trained
temperature), the label is their argmax. The instance head, trained only when the labels carry
instance ids, gives ``argmax`` classes (0 = none, ``k`` = instance id ``k - 1``) and their
softmax probability as the instance score; without it the field's instance masks come from its
label map, as the baselines'. The CLIP visual head is off (no view embeddings): the evaluation
measures the label-supervised semantic and instance heads.

The scene bounds come from all views' depth (geometry only, no labels), as the dataset builder
derives them from the whole capture's cloud.
"""

from __future__ import annotations

import time

import numpy as np

from clipfields.dataset import PointDataset
from clipfields.encoders import TextEncoder
from clipfields.eval.metrics import Prediction
from clipfields.field.hashgrid import HashGridConfig
from clipfields.field.model import FieldConfig
from clipfields.geometry import transform_points, unproject
from clipfields.train import TrainConfig, fit

_TEXT: dict = {}

#: The field's shape for the APC bin (a ~0.6 m scene): 8 levels from 16 to 2048 cells per
#: axis (~0.3 mm finest at this extent), 8 features each, at most 2**18 rows per level, heads
#: of 256 (the paper's 18 levels x 2**20 rows are sized for rooms, not a shelf bin).
EVAL_GRID = {"levels": 8, "features": 8, "log2_table_size": 18, "base_resolution": 16}
EVAL_HIDDEN = 256


def text_encoder(spec: str = "mpnet"):
    """A cached :class:`clipfields.encoders.TextEncoder`."""
    if spec not in _TEXT:
        _TEXT[spec] = TextEncoder(spec)
    return _TEXT[spec]


def label_texts(class_names: list[str]) -> list[str]:
    """Label names as text for the encoder (underscores to spaces)."""
    return [n.replace("_", " ") for n in class_names]


def scene_bounds(scene, padding: float = 0.02) -> np.ndarray:
    """``[2,3]`` bounds of every view's depth points (metres, padded)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for v in scene.views:
        xyz, _ = unproject(v.depth, v.K, v.pose)
        if len(xyz):
            lo, hi = np.minimum(lo, xyz.min(0)), np.maximum(hi, xyz.max(0))
    return np.stack([lo - padding, hi + padding])


def build_point_dataset(scene, view_labels, text_spec: str = "mpnet"):
    """The :class:`~clipfields.dataset.PointDataset` of the harness's labels."""

    parts = {k: [] for k in ("xyz", "label", "confidence", "instance", "frame", "distance")}
    for vl in view_labels:
        v = vl.view
        xyz_c, idx = unproject(v.depth, v.K, None, mask=vl.labels >= 0)
        lab = vl.labels.ravel()[idx].astype(np.int32)
        parts["xyz"].append(transform_points(v.pose, xyz_c))
        parts["label"].append(lab)
        parts["confidence"].append(np.clip(vl.weights.ravel()[idx], 0, 1).astype(np.float32))
        if vl.instances is None:
            parts["instance"].append(np.full(len(idx), -1, np.int32))
        else:
            ins = vl.instances.ravel()[idx]
            parts["instance"].append(np.where(ins > 0, ins, -1).astype(np.int32))
        parts["frame"].append(np.full(len(idx), v.index, np.int32))
        parts["distance"].append(np.linalg.norm(xyz_c, axis=1).astype(np.float32))
    pts = {k: np.concatenate(a) for k, a in parts.items()}
    n = len(pts["xyz"])
    pts["view"] = np.full(n, -1, np.int32)
    pts["rgb"] = np.zeros((n, 3), np.uint8)
    enc = text_encoder(text_spec)
    emb = enc.encode(label_texts(scene.class_names))
    return PointDataset(
        points=pts,
        vocabulary=list(scene.class_names),
        text_embeddings=emb,
        bounds=scene_bounds(scene),
        meta={"text_encoder": enc.info(), "clip": None, "source": "clipfields.eval"},
    )


class FieldFitted:
    """A trained field answering :class:`~clipfields.eval.metrics.Prediction` per view."""

    name = "field"
    has_instances = True

    def __init__(self, spec, model, label_embeddings):
        """``model``: the fitted :class:`~clipfields.field.model.ClipField`;
        ``label_embeddings``: ``[L,Dt] float32``, its labels' text embeddings."""
        import torch

        self.spec = spec
        self.model = model
        self.fit_seconds = 0.0
        self.has_instances = "instance" in model.head_names
        emb = torch.as_tensor(label_embeddings, dtype=torch.float32)
        self.bank = torch.nn.functional.normalize(emb, dim=-1)

    def predict(self, view):
        import torch

        h, w = view.depth.shape
        C = self.bank.shape[0]
        labels = np.zeros(h * w, np.int32)
        scores = np.full((C, h * w), 1.0 / C, np.float32)
        inst = np.zeros(h * w, np.int32)
        isc = np.zeros(h * w, np.float32)
        xyz, idx = unproject(view.depth, view.K, view.pose)
        heads = ["semantic"] + (["instance"] if self.has_instances else [])
        scale = float(self.model.logit_scale("semantic").detach())
        out = self.model.predict(xyz, heads=heads, chunk=65536)  # semantic L2-normalised
        with torch.no_grad():
            for s in range(0, len(idx), 65536):
                sem = out["semantic"][s : s + 65536]
                p = torch.softmax(scale * sem @ self.bank.T, dim=-1).numpy()
                j = idx[s : s + 65536]
                scores[:, j] = p.T
                labels[j] = p.argmax(1)
                if self.has_instances:
                    q = torch.softmax(out["instance"][s : s + 65536], dim=-1)
                    pi, ii = q.max(-1)
                    inst[j] = ii.numpy()
                    isc[j] = pi.numpy()
        pred = Prediction(labels.reshape(h, w), scores.reshape(C, h, w))
        if self.has_instances:
            pred.instances = inst.reshape(h, w)
            pred.instance_scores = isc.reshape(h, w)
        return pred


def fit_field(scene, view_labels, spec, opt) -> FieldFitted:
    """Fit a field on the labels, in memory (:func:`~clipfields.train.fit`)."""

    t = time.perf_counter()
    ds = build_point_dataset(scene, view_labels, opt.extra.get("text_encoder", "mpnet"))
    grid = HashGridConfig(**{**EVAL_GRID, **opt.extra.get("grid", {})})
    fc = FieldConfig(grid=grid, hidden=opt.extra.get("hidden", EVAL_HIDDEN), clip_dim=None)
    tc = TrainConfig(
        steps=opt.field_steps,
        batch_size=opt.field_batch,
        seed=spec.seed,
        checkpoint_every=0,
        instance_head=True,
        lr=opt.field_lr,
        stop="steps",  # the protocol's fixed step count
    )
    f = FieldFitted(spec, fit(ds, tc, fc), ds.text_embeddings)
    f.fit_seconds = time.perf_counter() - t
    return f
