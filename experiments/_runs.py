"""The paper's experiments (:data:`EXPERIMENTS`): their settings (:class:`Config`,
:func:`quick_config`), the label-view draws (:func:`choose_views`), the :class:`Runner` that
fits and scores methods (caching fits), and each experiment's rows (:func:`run_experiment`).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from clipfields.errors import ClipFieldsError
from experiments._methods import METHODS, Fitted, MethodOptions
from experiments._scene import LabelSpec, Scene
from experiments._scoring import evaluate

EXPERIMENTS = ("fewshot", "instance", "fcn", "noise")


@dataclass
class Config:
    """What an experiment run does (all recorded in the report).

    Attributes:
        seeds: number of seeds (random view subsets / noise draws / field inits).
        ks: numbers of labelled views.
        noise_levels: flip probabilities of the noise experiment.
        noise_ks: numbers of labelled views of the noise experiment.
        methods: methods to run (``fcn`` is added in the fcn experiment).
        quick: the CI mode (recorded).
    """

    seeds: int = 3
    ks: tuple[int, ...] = (1, 2, 3, 5)
    noise_levels: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
    noise_ks: tuple[int, ...] = (1, 3, 5)
    methods: tuple[str, ...] = ("field", "voxelmap", "reprojection")
    quick: bool = False
    options: MethodOptions = field(default_factory=MethodOptions)


def quick_config(methods=None, seeds: int | None = None) -> Config:
    """The CI mode: fewer seeds, K values, noise levels and field steps."""
    cfg = Config(
        seeds=seeds or 1,
        ks=(1, 3),
        noise_levels=(0.0, 0.3),
        noise_ks=(3,),
        quick=True,
        options=MethodOptions(field_steps=150),
    )
    if methods:
        cfg.methods = tuple(methods)
    return cfg


def choose_views(indices: list[int], k: int, seed: int) -> tuple[int, ...]:
    """A random subset of ``k`` label views (sorted), the same for every method."""
    if not 0 < k < len(indices):
        raise ClipFieldsError(f"cannot pick {k} label views out of {len(indices)}")
    rng = np.random.default_rng([seed, k, 104729])
    return tuple(sorted(int(x) for x in rng.choice(indices, size=k, replace=False)))


class Runner:
    """Fits and scores methods. Scores are cached by (method, labels, test views), so
    experiments sharing a protocol (``fewshot`` and ``instance``) share fits; fitted models are
    dropped after scoring (a field is ~50 MB)."""

    def __init__(self, scene: Scene, cfg: Config, log=print):
        self.scene, self.cfg, self.log = scene, cfg, log
        self._cache: dict = {}

    def fit(self, method: str, spec: LabelSpec) -> Fitted:
        t = time.perf_counter()
        f = METHODS[method](self.scene, spec, self.cfg.options)
        f.fit_seconds = f.fit_seconds or (time.perf_counter() - t)
        return f

    def score(self, method: str, spec: LabelSpec, test_views=None, instances=True) -> dict:
        if test_views is None:
            test_views = [i for i in self.scene.indices if i not in spec.views]
        key = (method, spec, tuple(test_views))
        if key in self._cache and (self._cache[key]["instance_ap"] is not None or not instances):
            return dict(self._cache[key])
        r = evaluate(self.fit(method, spec), self.scene, test_views, instances)
        r.update(method=method, label_views=list(spec.views), source=spec.source)
        r.update(noise=spec.noise, seed=spec.seed)
        self.log(
            f"  {method:13s} views={list(spec.views)} src={spec.source} p={spec.noise:.1f} "
            f"seed={spec.seed}: mIoU={_fmt(r['miou'])} mAP={_fmt(r['map'])} "
            f"instAP={_fmt(r['instance_ap'])} (fit {r['fit_seconds']:.1f}s, "
            f"eval {r['seconds']:.1f}s)"
        )
        self._cache[key] = r
        return dict(r)


def _fmt(x):
    return "  n/a" if x is None else f"{x:.3f}"


def run_fewshot(runner: Runner) -> list[dict]:
    """Experiment 1: K labelled views (random subsets per seed), scored on all other views."""
    rows = []
    for k in runner.cfg.ks:
        for s in range(runner.cfg.seeds):
            spec = LabelSpec(choose_views(runner.scene.indices, k, s), "gt", 0.0, s)
            for m in runner.cfg.methods:
                rows.append(dict(runner.score(m, spec), k=k))
    return rows


def run_instance(runner: Runner) -> list[dict]:
    """Experiment 2: same protocol as fewshot, reported on the instance metrics."""
    return run_fewshot(runner)


def run_fcn(runner: Runner) -> list[dict]:
    """Experiment 3: every view labelled by the FCN (no ground truth); score on all views."""
    rows = []
    allv = tuple(runner.scene.indices)
    methods = [*runner.cfg.methods, "fcn"]
    for s in range(runner.cfg.seeds):
        spec = LabelSpec(allv, "fcn", 0.0, s)
        for m in methods:
            if m != "field" and s > 0:
                continue  # deterministic: one run
            rows.append(dict(runner.score(m, spec, list(allv)), k=len(allv)))
    return rows


def run_noise(runner: Runner) -> list[dict]:
    """Experiment 4: per frame and object flip probability p, for several K."""
    rows = []
    for k in runner.cfg.noise_ks:
        for p in runner.cfg.noise_levels:
            for s in range(runner.cfg.seeds):
                spec = LabelSpec(choose_views(runner.scene.indices, k, s), "gt", float(p), s)
                for m in runner.cfg.methods:
                    rows.append(dict(runner.score(m, spec, instances=False), k=k))
    return rows


RUNNERS = {
    "fewshot": run_fewshot,
    "instance": run_instance,
    "fcn": run_fcn,
    "noise": run_noise,
}


def run_experiment(name: str, scene: Scene, cfg: Config, runner: Runner | None = None, log=print):
    """Run one experiment; returns ``{"experiment", "config", "scene", "rows", "seconds"}``."""
    if name not in RUNNERS:
        raise ClipFieldsError(f"unknown experiment {name!r}; choose from {', '.join(RUNNERS)}")
    runner = runner or Runner(scene, cfg, log)
    t = time.perf_counter()
    log(f"[{name}] methods={list(cfg.methods)} seeds={cfg.seeds}")
    rows = RUNNERS[name](runner)
    return {
        "experiment": name,
        "config": _config_dict(cfg),
        "scene": {"path": scene.path, "classes": scene.class_names, "views": scene.indices},
        "rows": rows,
        "seconds": time.perf_counter() - t,
    }


def _config_dict(cfg: Config) -> dict:
    d = asdict(cfg)
    d["ks"], d["noise_levels"], d["noise_ks"] = (
        list(cfg.ks),
        list(cfg.noise_levels),
        list(cfg.noise_ks),
    )
    d["methods"] = list(cfg.methods)
    return d
