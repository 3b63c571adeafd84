"""The evaluation harness and the paper's experiments on the APC shelf scene.

Protocol (every experiment, every method):

- The scene is loaded once (:func:`load_scene`): per view depth, pose, intrinsics, the ground
  truth mapped to the scene's label set (``background`` + the scene's objects, ids ``0..C-1``),
  the capture's instance masks (``Frame.labels["instance"]``; APC captures have none, and
  their ground truth has one mask per object, each object once, so there an object's id is its
  instance id) and the FCN's confidence maps. Pixels without depth are ``IGNORE`` in
  the ground truth and are never scored.
- A :class:`LabelSpec` says which views give labels, from which source (``gt`` ground truth,
  ``gt`` with label noise, or ``fcn`` predictions) and with which seed. Every method is fitted
  on exactly the same per-pixel labels and weights (:func:`make_labels`).
- :func:`evaluate` scores a fitted method on test views and *refuses* any view whose ground
  truth was used for labels (:class:`HeldOutError`), so a labelled view is never scored.

Methods (:data:`METHODS`): ``field`` (the CLIP-Field, see :mod:`clipfields.eval.field_method`),
``voxelmap`` and ``reprojection`` (:mod:`clipfields.eval.baselines`), and ``fcn`` (the FCN's own
thresholded maps; only for the ``fcn`` experiment, where no ground truth is used).

The package: :mod:`._scene` (the scene and the labels), :mod:`._methods` (the methods),
:mod:`._scoring` (:func:`evaluate`) and :mod:`._runs` (the experiments).
"""

from clipfields.eval.experiments._methods import (
    METHODS,
    Fitted,
    MethodOptions,
    fit_fcn,
    fit_field,
    fit_reprojection,
    fit_voxelmap,
)
from clipfields.eval.experiments._runs import (
    EXPERIMENTS,
    RUNNERS,
    Config,
    Runner,
    choose_views,
    quick_config,
    run_experiment,
    run_fcn,
    run_fewshot,
    run_instance,
    run_noise,
)
from clipfields.eval.experiments._scene import (
    LabelSpec,
    Scene,
    View,
    ViewLabels,
    fcn_prediction,
    flip_labels,
    load_scene,
    make_labels,
    subsample_view_arrays,
)
from clipfields.eval.experiments._scoring import (
    HeldOutError,
    evaluate,
    ground_truth_instances,
    instance_detections,
)

__all__ = [
    "EXPERIMENTS",
    "METHODS",
    "RUNNERS",
    "Config",
    "Fitted",
    "HeldOutError",
    "LabelSpec",
    "MethodOptions",
    "Runner",
    "Scene",
    "View",
    "ViewLabels",
    "choose_views",
    "evaluate",
    "fcn_prediction",
    "fit_fcn",
    "fit_field",
    "fit_reprojection",
    "fit_voxelmap",
    "flip_labels",
    "ground_truth_instances",
    "instance_detections",
    "load_scene",
    "make_labels",
    "quick_config",
    "run_experiment",
    "run_fcn",
    "run_fewshot",
    "run_instance",
    "run_noise",
    "subsample_view_arrays",
]
