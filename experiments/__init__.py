"""The evaluation harness and the paper's experiments on the APC shelf scene, beside the package
(not installed with it): ``python -m experiments EXPERIMENT...`` from the repository root
(:mod:`experiments.__main__`). It uses the library as a user would (``clipfields.eval``'s
metrics, baselines and field method); nothing in ``clipfields`` imports it.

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
:mod:`._scoring` (:func:`evaluate`), :mod:`._runs` (the experiments) and :mod:`.report` (their
reports: tables and plots).
"""

# First, before torch loads (the imports below load it, and `python -m experiments` imports this
# package before its __main__): the CLI's threading policy, as the old `clipfields eval` ran with.
from clipfields.cli import exit_on_signals_while_starting, set_threading_policy

set_threading_policy()
# and a signal while the imports below run is one `interrupted:` line (run_script takes over)
exit_on_signals_while_starting("experiments")

from experiments._methods import (  # noqa: E402
    METHODS,
    Fitted,
    MethodOptions,
    fit_fcn,
    fit_field,
    fit_reprojection,
    fit_voxelmap,
)
from experiments._runs import (  # noqa: E402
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
from experiments._scene import (  # noqa: E402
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
from experiments._scoring import (  # noqa: E402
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
