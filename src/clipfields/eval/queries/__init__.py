"""The query table: natural-language queries over a scene, for the field and the baselines.

``python -m clipfields.eval.queries [--scene apc | --capture DIR --label-frames I,J --test-frames
K,L --queries FILE]`` trains a field on the scene's label frames (the demo's settings,
:data:`clipfields.eval.apc.DEMO_TRAIN`, with the ``gt`` label source and its background class), then
answers every query of a query file (JSON: ``{"queries": [{"text", "kind", "expect",
"split"}]}``; ``expect`` is the capture label, or a list of labels, a correct answer lies on, or
``"absent"``; ``split`` is ``"calibration"`` or ``"test"``) with three methods:

- **field**: :meth:`clipfields.memory.Memory.query` (semantic mode): ``best`` is the best point
  inside the best object, ``found`` the memory's rule (:class:`clipfields.objects.FoundRule`);
- **voxelmap** (:class:`clipfields.eval.baselines.VoxelMap` over the label frames' pixels, the
  same labels as the field, background included): the query picks the scene label whose text
  embedding is closest to it; the answer is the point nearest the centroid of the largest
  voxel-connected part of that label's voxels; ``found`` is the same rule with the text cosine
  to that label as the object score;
- **reprojection** (:class:`clipfields.eval.baselines.Reprojection`, 2D): the same label
  choice, answered in each test frame that shows the expected object (at least
  ``min_view_pixels`` ground-truth pixels): the pixel nearest the centroid of the largest
  connected region given that label. It has no notion of "absent" beyond the voxel map's text
  rule, so it is not scored on absent queries.

A present query is a **hit** when the answer point's nearest ground-truth-labelled 3D point (every
frame's labels back-projected with its depth, background included; :func:`gt_label_cloud`) lies
within ``hit_radius`` (2 cm) and carries an expected label (2D: the ground truth at the answer
pixel is an expected label). An absent query is a hit when ``found`` is false. ``found`` recall
is the fraction of present queries found, its false-positive rate the fraction of absent queries
found.

``--calibrate`` runs the calibration split and chooses the found rule's ``near`` and ``margin``
(the pair maximising recall minus false-positive rate, the margin at the middle of the best
interval) and compares the prompt templates of :data:`clipfields.text.TEMPLATES` (``--template T``:
that one only); ``--calibrate --scenes apc,apartment`` chooses ONE rule for several registered
scenes at once (the smallest per-scene recall - FPR maximised) and prints each scene's recall
and FPR under it (``--run NAME=RUN`` reuses trained runs). ``--default-training`` trains each
field with the default build settings instead of the scene's hand-picked ones. ``--select``
trains the candidate field settings of :data:`FIELD_CANDIDATES` and scores them on the scene's
*validation* frames (neither label nor test frames) and the calibration queries. Neither ever
looks at the test queries or test frames.

Scenes are registered in :data:`SCENES` (``register_scene``): the APC shelf and the synthetic
apartment (layout 0, its capture written beforehand: :func:`~._scenes.apartment_scene`).

The package: :mod:`._scenes` (scenes, query files, the ground-truth judge), :mod:`._methods`
(the field and the baselines), :mod:`._score` (the scoring harness and the table),
:mod:`._tune` (calibration and selection) and :mod:`._cli` (the command line).
"""

from clipfields.eval.queries._cli import main, scene_from_args
from clipfields.eval.queries._methods import (
    FIELD_CANDIDATES,
    Answer,
    Baselines,
    build_dataset_for,
    field_config,
    field_memory,
    train_configs,
)
from clipfields.eval.queries._scenes import (
    KINDS,
    METHOD_NAMES,
    SCENES,
    SPLITS,
    Judge,
    Query,
    QueryScene,
    apc_scene,
    gt_label_cloud,
    load_queries,
    register_scene,
)
from clipfields.eval.queries._score import answer_field, evaluate, summarise, table
from clipfields.eval.queries._tune import (
    calibrate,
    calibrate_found,
    found_inputs,
    select_field,
    validation_frames,
)

__all__ = [
    "FIELD_CANDIDATES",
    "KINDS",
    "METHOD_NAMES",
    "SCENES",
    "SPLITS",
    "Answer",
    "Baselines",
    "Judge",
    "Query",
    "QueryScene",
    "answer_field",
    "apc_scene",
    "build_dataset_for",
    "calibrate",
    "calibrate_found",
    "evaluate",
    "field_config",
    "found_inputs",
    "gt_label_cloud",
    "load_queries",
    "main",
    "register_scene",
    "scene_from_args",
    "select_field",
    "field_memory",
    "train_configs",
    "summarise",
    "table",
    "validation_frames",
]
