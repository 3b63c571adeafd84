"""The evaluation's methods (:data:`METHODS`): each fits on a scene's labels
(:class:`MethodOptions`) and gives a :class:`Fitted` that predicts test views: the field
(:mod:`clipfields.eval.field_method`), the voxel map and reprojection baselines, and the FCN's
own maps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from clipfields.errors import ClipFieldsError
from clipfields.eval.baselines import Reprojection, VoxelMap
from clipfields.eval.field_method import fit_field as _fit
from clipfields.eval.metrics import Prediction
from experiments._scene import LabelSpec, Scene, View, make_labels


class Fitted:
    """A method fitted on one :class:`LabelSpec`; ``predict(view) -> Prediction``."""

    name = "method"
    has_instances = False

    def __init__(self, spec: LabelSpec):
        self.spec = spec
        self.fit_seconds = 0.0

    def predict(self, view: View) -> Prediction:
        raise NotImplementedError


class _BaselineFitted(Fitted):
    def __init__(self, spec, model):
        super().__init__(spec)
        self.model = model

    def predict(self, view: View) -> Prediction:
        labels, scores, margin = self.model.segment(
            view.depth, view.K, view.pose, return_confidence=True
        )
        return Prediction(labels, scores, confidence=margin)


@dataclass
class MethodOptions:
    """Settings of every method (recorded in each report).

    Attributes:
        voxel_size, voxel_max_distance: :class:`~clipfields.eval.baselines.VoxelMap`.
        depth_tolerance, fill_radius: :class:`~clipfields.eval.baselines.Reprojection`.
        field_steps, field_batch, field_lr: training steps, batch size and Adam learning rate
            of the field (1e-2, Instant-NGP's rate: the paper's 1e-4 does not converge in the
            few hundred steps a CPU evaluation can afford).
    """

    voxel_size: float = 0.01
    voxel_max_distance: float = 0.05
    depth_tolerance: float = 0.02
    fill_radius: float = 4.0
    field_steps: int = 300
    field_batch: int = 2048
    field_lr: float = 1e-2
    extra: dict = field(default_factory=dict)


def fit_voxelmap(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The labelled voxel map baseline on the spec's labels."""
    vm = VoxelMap(scene.num_classes, opt.voxel_size, opt.voxel_max_distance)
    for vl in make_labels(scene, spec):
        vm.add_view(vl.view.depth, vl.view.K, vl.view.pose, vl.labels, vl.weights)
    vm.build()
    f = _BaselineFitted(spec, vm)
    f.name = "voxelmap"
    return f


def fit_reprojection(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The 2D reprojection baseline on the spec's labels."""
    rp = Reprojection(scene.num_classes, opt.depth_tolerance, opt.fill_radius)
    for vl in make_labels(scene, spec):
        rp.add_view(vl.view.depth, vl.view.K, vl.view.pose, vl.labels, vl.weights)
    f = _BaselineFitted(spec, rp)
    f.name = "reprojection"
    return f


class _FCNFitted(Fitted):
    name = "fcn"

    def predict(self, view: View) -> Prediction:
        if view.fcn_scores is None:
            raise ClipFieldsError(f"view {view.index} has no FCN maps")
        return Prediction(view.fcn_label, view.fcn_scores)


def fit_fcn(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The FCN's own thresholded maps (uses no labels; valid only with ``source="fcn"``)."""
    if spec.source != "fcn":
        raise ClipFieldsError("the fcn method is only compared in the fcn experiment")
    return _FCNFitted(spec)


def fit_field(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The CLIP-Field trained on the spec's labels (see :mod:`clipfields.eval.field_method`)."""

    return _fit(scene, make_labels(scene, spec), spec, opt)


METHODS = {
    "field": fit_field,
    "voxelmap": fit_voxelmap,
    "reprojection": fit_reprojection,
    "fcn": fit_fcn,
}
