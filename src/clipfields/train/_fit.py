"""Fitting in memory: the training loop (:func:`fit_loop`: steps of a
:class:`~clipfields.train._trainer.Trainer` until its step target, time budget or a stop
request, reporting by callback) and :func:`fit`, which trains a field on an in-memory dataset
and returns it without touching the disk. :func:`~clipfields.train.train` runs the same loop and
persists by its checkpoint callback.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from clipfields.dataset import PointDataset
from clipfields.field.model import ClipField, FieldConfig
from clipfields.train._auto import auto_field_config
from clipfields.train._config import TrainConfig, TrainResult, deterministic_mode
from clipfields.train._trainer import Trainer


@dataclass
class Plateau:
    """The early stop of ``TrainConfig.stop == "plateau"``: held-out quality scored every
    ``every`` steps (and before the first, for a fine-tuned field); stop once no score has
    risen more than ``min_delta`` above the best for
    ``patience`` evaluations, never before ``min_steps``.

    Attributes:
        curve: ``[[step, score], ...]`` every evaluation so far (score: mean per-label accuracy
            of the held-out points, :meth:`~clipfields.train._trainer.Trainer.label_accuracy`).
        best, best_step: the best score and the step it was reached at.
    """

    every: int
    patience: int
    min_delta: float
    min_steps: int
    curve: list = field(default_factory=list)
    best: float = -math.inf
    best_step: int = 0

    @classmethod
    def from_config(cls, cfg: TrainConfig, state: dict | None = None) -> Plateau:
        """The rule for ``cfg``, continuing a saved :meth:`state` when given."""
        p = cls(cfg.eval_every, cfg.patience, cfg.min_delta, cfg.min_steps)
        for step, score in (state or {}).get("curve", []):
            p.update(int(step), float(score))
        return p

    def update(self, step: int, score: float) -> bool:
        """Record ``score`` at ``step``; True when training should stop there."""
        self.curve.append([int(step), float(score)])
        if score > self.best + self.min_delta or len(self.curve) == 1:
            self.best, self.best_step = float(score), int(step)
        return self.done(step)

    def done(self, step: int) -> bool:
        """Whether the rule has stopped at ``step`` (the last evaluation is ``patience``
        evaluations past the best one, and ``min_steps`` are done)."""
        if not self.curve or step < self.min_steps:
            return False
        return step - self.best_step >= self.patience * self.every

    def state(self) -> dict:
        """JSON-able state (what a checkpoint keeps to resume the rule)."""
        return {"curve": [list(c) for c in self.curve]}

    def reason(self) -> str:
        """The stop in words."""
        return (
            f"plateau: held-out accuracy {self.best:.3f} at step {self.best_step}, no gain over "
            f"{self.min_delta:g} in the {self.curve[-1][0] - self.best_step} steps after"
        )

    def format_curve(self, width: int = 12) -> str:
        """The curve as one line of ``step: score`` pairs (at most ``width`` of them, evenly
        spaced, the last always shown)."""
        c = self.curve
        if len(c) > width:
            keep = sorted(set(np.linspace(0, len(c) - 1, width).round().astype(int).tolist()))
            c = [c[k] for k in keep]
        return ", ".join(f"{s}: {v:.3f}" for s, v in c)


@dataclass
class FitProgress:
    """Where a :func:`fit_loop` stands: what its callbacks receive and what it returns.

    Attributes:
        trainer: the :class:`~clipfields.train._trainer.Trainer`; ``trainer.step`` is the steps
            done in total (counting a resumed run's).
        start_step: ``trainer.step`` when the loop started.
        target: the step target (``TrainConfig.steps``), or ``math.inf`` for none.
        deadline: ``time.monotonic()`` at which the time budget (``TrainConfig.minutes``) ends,
            or ``math.inf``.
        started: ``time.monotonic()`` when the loop started, s.
        step_seconds: wall time of the steps alone (callbacks and the bar left out), s.
        history: total loss of each step of this loop.
        last: the last step's losses (``{objective: float, "total": float}``).
        stopped_by: None while running; then ``"steps"``, ``"time"``, ``"plateau"`` (the
            :class:`Plateau` rule) or ``"stop"`` (the ``should_stop`` callback ended it).
        plateau: the :class:`Plateau` rule's state, or None (``TrainConfig.stop == "steps"``
            or nothing to score).
    """

    trainer: Trainer
    start_step: int
    target: float
    deadline: float
    started: float
    step_seconds: float = 0.0
    history: list = field(default_factory=list)
    last: dict = field(default_factory=lambda: {"total": float("nan")})
    stopped_by: str | None = None
    plateau: Plateau | None = None

    @contextmanager
    def field_as_fitted(self):
        """The trainer's field as :func:`fit` returns it (eval mode, ``bf16`` off) for the
        length of the block, for a look mid-way (e.g. :meth:`clipfields.memory.Memory.
        from_field` in ``on_step``); then back to training as it was. No weight changes."""
        model = self.trainer.model
        bf16, training = model.bf16, model.training
        model.bf16 = False
        model.eval()
        try:
            yield model
        finally:
            model.bf16 = bf16
            model.train(training)

    def result(self, run_dir=None) -> TrainResult:
        """The :class:`~clipfields.train.TrainResult` of a loop that ended by its steps, time or
        plateau (accuracies on the trainer's training and held-out points; ``run_dir`` as
        given: :func:`~clipfields.train.train`'s run folder, None for :func:`fit`)."""
        tr, cfg = self.trainer, self.trainer.cfg
        stopped_by = self.stopped_by if self.stopped_by in ("plateau", "steps") else "time"
        if stopped_by == "plateau":
            reason = self.plateau.reason()
        elif stopped_by == "steps":
            reason = f"steps: reached the step cap {tr.step}"
        else:
            reason = f"time: spent the budget of {cfg.minutes:g} min"
        return TrainResult(
            run_dir=run_dir,
            start_step=self.start_step,
            step=tr.step,
            seconds=time.monotonic() - self.started,
            points_per_s=self.points_per_s,
            final_loss=self.last["total"],
            smoothed_loss=float(np.mean(self.history[-10:])) if self.history else float("nan"),
            losses=self.last,
            precision=tr.precision,
            backend=tr.model.grid.backend,
            table_optimizer=tr.table_optimizer,
            train_accuracy=tr.accuracy(tr.train_idx),
            heldout_accuracy=tr.accuracy(tr.heldout_idx),
            finished=True,
            stopped_by=stopped_by,
            history=self.history,
            stop_reason=reason,
            curve=[] if self.plateau is None else self.plateau.curve,
        )

    @property
    def points_per_s(self) -> float:
        """``batch_size * steps done / step_seconds`` (0 before the first step)."""
        done = self.trainer.step - self.start_step
        bs = self.trainer.cfg.batch_size
        return done * bs / self.step_seconds if self.step_seconds else 0.0


def fit_loop(
    tr: Trainer,
    *,
    on_step: Callable[[FitProgress], None] | None = None,
    on_checkpoint: Callable[[FitProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: bool = True,
    plateau_state: dict | None = None,
    score_first: bool = False,
) -> FitProgress:
    """Run optimisation steps of ``tr`` from ``tr.step`` until ``TrainConfig.steps`` is reached,
    ``TrainConfig.minutes`` is spent (counted from this call), the :class:`Plateau` rule stops
    it (``TrainConfig.stop == "plateau"``, on ``tr.val_idx``) or ``should_stop()`` is true
    (checked before each step).

    Args:
        tr: the trainer (fresh, or with a checkpoint loaded into it).
        on_step: called after every step.
        on_checkpoint: called after each step that is a multiple of
            ``TrainConfig.checkpoint_every`` (never when that is 0), after ``on_step``.
        should_stop: asked before each step; true ends the loop between steps.
        progress: show a tqdm bar on stderr (hidden off a TTY).
        plateau_state: a saved :meth:`Plateau.state` to continue (a resumed run).
        score_first: the :class:`Plateau` rule scores the field before the first step too (a
            fine-tuned field: a gain must beat what it started with, and a field with nothing
            to learn stops ``patience`` evaluations in); not when continuing a saved rule.

    Returns:
        the :class:`FitProgress` at the end (``stopped_by`` set).
    """
    from tqdm import tqdm

    cfg = tr.cfg
    start_step = tr.step
    target = cfg.steps if cfg.steps is not None else math.inf
    deadline = time.monotonic() + cfg.minutes * 60 if cfg.minutes is not None else math.inf
    p = FitProgress(tr, start_step, target, deadline, started=time.monotonic())
    if cfg.stop == "plateau" and len(tr.val_idx):
        p.plateau = Plateau.from_config(cfg, plateau_state)
    bar = tqdm(
        total=None if target == math.inf else int(target),
        initial=start_step,
        unit="step",
        disable=None if progress else True,
        dynamic_ncols=True,
    )
    stopped = False
    if score_first and p.plateau is not None and not p.plateau.curve:
        p.plateau.update(tr.step, tr.label_accuracy(tr.val_idx))
    plateaued = p.plateau is not None and p.plateau.done(tr.step)
    with bar:
        while not plateaued and tr.step < target and time.monotonic() < deadline:
            if should_stop is not None and should_stop():
                stopped = True
                break
            t0 = time.perf_counter()
            p.last = tr.train_step(tr.batch(tr.step))
            p.step_seconds += time.perf_counter() - t0
            tr.step += 1
            p.history.append(p.last["total"])
            done = tr.step - start_step
            pps = done * cfg.batch_size / max(p.step_seconds, 1e-9)
            post = {"loss": f"{p.last['total']:.4f}", "pts/s": f"{pps:,.0f}"}
            if deadline != math.inf:
                post["left"] = f"{max(deadline - time.monotonic(), 0):.0f}s"
            if p.plateau is not None and tr.step % p.plateau.every == 0:
                plateaued = p.plateau.update(tr.step, tr.label_accuracy(tr.val_idx))
            if p.plateau is not None and p.plateau.curve:
                post["held-out"] = f"{p.plateau.curve[-1][1]:.3f}"
            bar.set_postfix(post, refresh=False)
            bar.update(1)
            if on_step is not None:
                on_step(p)
            if on_checkpoint is not None and cfg.checkpoint_every:
                if tr.step % cfg.checkpoint_every == 0:
                    on_checkpoint(p)
    p.stopped_by = (
        "stop" if stopped else "plateau" if plateaued
        else "steps" if tr.step >= target else "time"
    )  # fmt: skip
    return p


def fit(
    dataset: PointDataset,
    config: TrainConfig | None = None,
    field_config: FieldConfig | None = None,
    *,
    on_start: Callable[[Trainer], None] | None = None,
    on_step: Callable[[FitProgress], None] | None = None,
    on_checkpoint: Callable[[FitProgress], None] | None = None,
    on_end: Callable[[FitProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    progress: bool = False,
    plateau_state: dict | None = None,
    score_first: bool = False,
) -> ClipField:
    """Train a field on an in-memory dataset and return it; nothing is read or written.

    The same initialisation, batches and steps as :func:`~clipfields.train.train` with the same
    configs (and the same deterministic mode), so the returned weights equal those that
    ``train`` saves, bit for bit. Callbacks as :func:`fit_loop` (``on_checkpoint``'s
    :class:`FitProgress` holds the trainer: its model, optimisers and sampler, what a
    checkpoint needs).

    Args:
        dataset: the labelled points (see :class:`~clipfields.dataset.PointDataset`).
        config: hyper-parameters (default: the paper's); checked first
            (:meth:`TrainConfig.check`).
        field_config: grid/hidden/backend (default: :func:`~clipfields.train.auto_field_config`
            of the dataset); ``text_dim``, ``clip_dim`` and ``num_instances`` come from the
            dataset.
        on_start: called with the :class:`~clipfields.train._trainer.Trainer` before the first
            step (a resumed run loads its checkpoint into it and moves ``trainer.step``).
        on_end: called with the loop's :class:`FitProgress` when it ends, before the field is
            returned (``train()`` writes its last checkpoint there).
        on_step, on_checkpoint, should_stop, progress, plateau_state, score_first: see
            :func:`fit_loop`.

    Returns:
        the :class:`~clipfields.field.model.ClipField` in eval mode with ``bf16`` False, as
        :func:`~clipfields.train.load_field` returns a saved one (the label embeddings are the
        dataset's ``text_embeddings``).
    """
    cfg = config or TrainConfig()
    fc = field_config or auto_field_config(dataset)
    cfg.check()
    fc.check()
    with deterministic_mode():
        tr = Trainer(dataset, cfg, fc)
        if on_start is not None:
            on_start(tr)
        p = fit_loop(
            tr, on_step=on_step, on_checkpoint=on_checkpoint, should_stop=should_stop,
            progress=progress, plateau_state=plateau_state, score_first=score_first,
        )  # fmt: skip
        if on_end is not None:
            on_end(p)
    model = tr.model
    model.bf16 = False
    return model.eval()
