"""Training hyper-parameters (:class:`TrainConfig`, the named :data:`PRESETS`), what a
:func:`~clipfields.train.train` call reports (:class:`TrainResult`), the heads' precision
(:func:`resolve_precision`) and the deterministic mode training runs under. No file I/O here.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch

from clipfields import cpu
from clipfields.errors import ClipFieldsError, bad_option, check_int


@dataclass
class TrainConfig:
    """Training hyper-parameters. The defaults are chosen for a CPU and the minutes a user
    waits (issue 25): Adam lr 1e-3, the paper's batch (12,544 points) and weight decay (3e-3),
    the instance term on the contrastive terms' scale, and a stop when held-out quality stops
    improving (``stop="plateau"``), with ``steps`` as a cap. The paper's own training (lr 1e-4,
    3000 steps, instance weight 100) is the ``paper`` preset (:data:`PRESETS`).

    Attributes:
        steps: optimisation steps to reach (total, counting resumed ones), or None for no limit
            (then ``minutes`` must be set, or ``stop`` be ``"plateau"``).
        minutes: wall-clock budget of this invocation in minutes, or None; training stops at the
            first of ``steps`` / ``minutes`` / the plateau.
        batch_size: points per step.
        lr: Adam's learning rate.
        weight_decay: Adam's L2 weight decay (as torch Adam; not applied to the learned
            temperatures; ``decay_normalized_heads``: nor to the semantic and visual heads).
        betas: Adam's moment decays.
        eps: Adam's epsilon.
        seed: seeds the initialisation, the batch sampler and the validation slice.
        checkpoint_every: steps between checkpoints (one is always written at the end).
        precision: ``"auto"`` (bf16 autocast for the heads when the CPU has AMX-BF16 or
            AVX512-BF16), ``"bf16"`` or ``"fp32"``. The hash grid is float32. In bf16 the
            heads run fused (:meth:`ClipField.decode_train`) and the losses take their bf16
            outputs; the ``[B, U]`` logits and all after them are float32. ``"fp32"`` is
            float32 throughout; there the semantic and visual heads are fused with their losses
            (:mod:`clipfields.field.fused`: an exact rewrite that never forms the ``[B, D]``
            outputs, ~1.6x less work for the paper's semantic head; the plain autograd path is
            ``Trainer.fused_heads = False``, equal to float tolerance, tested).
        instance_alpha: weight of the instance cross-entropy (paper: 100, without
            ``instance_normalize``).
        instance_normalize: divide the instance cross-entropy by ``log(I+1)``, a uniform
            guess's, so the term starts at ``instance_alpha`` for any number of instances
            (:func:`clipfields.field.losses.instance_loss`). Runs saved without this field
            were trained without it and resume so.
        instance_head: train an instance head when the dataset has instance ids.
        label_balance: how batches weigh the labels: a point is drawn with probability in
            proportion to ``(training points of its label) ** -label_balance``; 0 (the paper's
            sampling, and runs saved without this field) takes every point once an epoch, so a
            label is seen as often as it has points; 1 draws every label equally often. The
            default 0.5 was chosen on the calibration homes (layouts 1-3, the ``quality``
            bench run with each value): the same queries located as 0, mean
            held-out mIoU 0.975 against 0.959 (1: 0.90), the plateau reached in 34 s of
            training against 57 s.
        decay_normalized_heads: apply ``weight_decay`` to the semantic and visual heads too
            (default True, the paper's training). Their losses see only the direction of their
            outputs, so nothing resists the decay: it shrinks those heads, which makes Adam's
            steps on their direction ever larger, until a late loss spike. With the paper's
            field on the room benchmark's apartment (lr 1e-3, 400 steps), 5 of 6 runs with the
            decay spiked between steps 310 and 390 and 3 ended with classes lost (9 of 25 in
            one); 4 of 4 runs without it had no spike. But the room-scale test's smaller field
            (``tests/test_room_scale.py``) lost a class without it (1 run), so the paper's
            setting stays the default until a wider study; the room benchmark sets False.
        stop: ``"plateau"``: every ``eval_every`` steps score the held-out points (the
            dataset's held-out frames, else ``val_points`` labelled points kept back from
            training, drawn with ``seed``) by their mean per-label accuracy, and stop once it
            has not improved by ``min_delta`` for ``patience`` evaluations (never before
            ``min_steps``); ``"steps"``: train to ``steps`` / ``minutes`` only. Runs saved
            without this field resume with ``"steps"``.
        eval_every: steps between held-out evaluations.
        patience: stop after this many evaluations without a gain.
        min_delta: the gain in held-out accuracy that counts.
        min_steps: never stop at a plateau before this step.
        val_points: labelled points kept back to score when no frame is held out.
    """

    steps: int | None = 3000
    minutes: float | None = None
    batch_size: int = 12544
    lr: float = 1e-3
    weight_decay: float = 3e-3
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    seed: int = 0
    checkpoint_every: int = 500
    precision: Literal["auto", "bf16", "fp32"] = "auto"
    instance_alpha: float = 1.0
    instance_normalize: bool = True
    instance_head: bool = True
    label_balance: float = 0.5
    decay_normalized_heads: bool = True
    stop: Literal["plateau", "steps"] = "plateau"
    eval_every: int = 25
    patience: int = 6
    min_delta: float = 0.003
    min_steps: int = 100
    val_points: int = 8192

    def to_dict(self) -> dict:
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d

    def check(self) -> None:
        """Refuse absurd values with one :class:`~clipfields.errors.ClipFieldsError` naming the
        option (its field, ``TrainConfig.steps``); :func:`train` calls it before writing
        anything."""

        def real(v) -> bool:
            return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)

        if self.stop not in ("plateau", "steps"):
            bad_option("TrainConfig.stop", self.stop, "plateau or steps")
        if self.steps is None and self.minutes is None and self.stop == "steps":
            raise ClipFieldsError("give a step count, a time budget in minutes, or both")
        check_int("TrainConfig.batch_size", self.batch_size, 1, 1 << 26)
        if self.steps is not None:
            check_int("TrainConfig.steps", self.steps, 0, 1 << 40)
        if self.minutes is not None and not (real(self.minutes) and self.minutes > 0):
            bad_option("TrainConfig.minutes", self.minutes, "a positive number of minutes")
        if not (real(self.lr) and self.lr > 0):
            bad_option("TrainConfig.lr", self.lr, "a positive finite number")
        if not (real(self.weight_decay) and self.weight_decay >= 0):
            bad_option("TrainConfig.weight_decay", self.weight_decay, "a finite number >= 0")
        b = self.betas
        if not (len(b) == 2 and all(real(x) and 0 <= x < 1 for x in b)):
            bad_option("TrainConfig.betas", b, "two numbers in [0, 1)")
        if not (real(self.eps) and self.eps > 0):
            bad_option("TrainConfig.eps", self.eps, "a positive finite number")
        check_int("TrainConfig.checkpoint_every", self.checkpoint_every, 0, 1 << 40)
        if self.precision not in ("auto", "bf16", "fp32"):
            bad_option("TrainConfig.precision", self.precision, "one of auto, bf16, fp32")
        if self.precision == "bf16":
            cpu.require_bf16("TrainConfig.precision='bf16'")
        if not (real(self.instance_alpha) and self.instance_alpha >= 0):
            bad_option("TrainConfig.instance_alpha", self.instance_alpha, "a finite number >= 0")
        if not (real(self.label_balance) and 0 <= self.label_balance <= 1):
            bad_option("TrainConfig.label_balance", self.label_balance, "a number in [0, 1]")
        check_int("TrainConfig.eval_every", self.eval_every, 1, 1 << 40)
        check_int("TrainConfig.patience", self.patience, 1, 1 << 40)
        check_int("TrainConfig.min_steps", self.min_steps, 0, 1 << 40)
        check_int("TrainConfig.val_points", self.val_points, 1, 1 << 30)
        if not (real(self.min_delta) and self.min_delta >= 0):
            bad_option("TrainConfig.min_delta", self.min_delta, "a finite number >= 0")

    @classmethod
    def preset(cls, name: str, **overrides) -> TrainConfig:
        """A :data:`PRESETS` configuration (``"auto"``, ``"paper"`` or ``"fast"``) with
        ``overrides``."""
        if name not in PRESETS:
            raise ClipFieldsError(f"unknown preset {name!r} ({', '.join(PRESETS)})")
        return cls(**{**PRESETS[name], **overrides})

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        # fields a run saved before them did not have: it trained (and resumes) without them
        d.setdefault("instance_normalize", False)
        d.setdefault("stop", "steps")
        d.setdefault("label_balance", 0.0)
        if "betas" in d:
            d["betas"] = tuple(d["betas"])
        return cls(**d)


#: Named configurations. ``auto``: the defaults (see :class:`TrainConfig`; the field is sized
#: from the dataset by :func:`clipfields.train.auto_field_config`). ``paper``: the paper's
#: hyper-parameters (Adam lr 1e-4, 3000 steps, instance weight 100 on the plain
#: cross-entropy, no early stop, every point once an epoch; with the paper's field). ``fast``:
#: ``paper`` with lr 1e-3.
#: Measured on the APC shelf scene (3 ground-truth views trained, 2 held out, paper field and
#: batch, bf16 heads, seed 0; ``tests/test_train.py::test_apc_three_views_converges`` runs it):
#: held-out point accuracy after 25/50/75/100 steps was 0.14/0.47/0.98/0.98 with lr 1e-4 and
#: 0.49/0.99/0.99/0.99 with lr 1e-3, i.e. lr 1e-3 reaches the paper lr's final accuracy in
#: about 2/3 of the steps and does not end worse (hence the default lr).
_PAPER = {"lr": 1e-4, "instance_alpha": 100.0, "instance_normalize": False, "stop": "steps",
          "label_balance": 0.0}  # fmt: skip
PRESETS: dict[str, dict] = {"auto": {}, "paper": _PAPER, "fast": {**_PAPER, "lr": 1e-3}}


@dataclass
class TrainResult:
    """What a :func:`train` call did.

    Attributes:
        run_dir: the run folder (None: a :func:`~clipfields.train.fit`, nothing written).
        start_step, step: first and last step of this invocation (``step`` = total so far).
        seconds: wall time of the training loop (checkpoints included), s.
        points_per_s: ``batch_size * steps done / seconds`` of the steps alone (no checkpoints).
        final_loss: total loss of the last step (mean of the last 10 steps in ``smoothed_loss``).
        losses: last step's per-objective losses.
        precision: ``"bf16"`` or ``"fp32"`` (heads).
        backend: hash grid backend used.
        table_optimizer: ``"TableAdam"`` or ``"torch.optim.Adam"``.
        train_accuracy: label accuracy (argmax over the vocabulary) on up to 20,000 training
            points, or None.
        heldout_accuracy: same on the held-out points (``meta["heldout_frames"]``), or None.
        finished: whether the loop ended normally (``steps`` reached, time budget spent or
            the plateau).
        stopped_by: ``"steps"``, ``"time"`` or ``"plateau"``.
        stop_reason: the stop in words (e.g. ``"plateau: held-out accuracy 0.912 at step
            300, no gain >= 0.003 in the 150 steps after"``).
        curve: ``[[step, held-out mean per-label accuracy], ...]`` of the plateau rule's
            evaluations (this invocation's and, resumed, the earlier ones), or empty.
    """

    run_dir: Path | None
    start_step: int
    step: int
    seconds: float
    points_per_s: float
    final_loss: float
    smoothed_loss: float
    losses: dict
    precision: str
    backend: str
    table_optimizer: str
    train_accuracy: float | None = None
    heldout_accuracy: float | None = None
    finished: bool = False
    stopped_by: str = "steps"
    history: list = field(default_factory=list)
    stop_reason: str = ""
    curve: list = field(default_factory=list)


def resolve_precision(precision: str) -> str:
    """``"auto"`` -> ``"bf16"`` where :func:`clipfields.cpu.has_bf16`, else ``"fp32"``;
    ``"bf16"`` on a CPU that cannot run it raises :class:`ClipFieldsError` naming
    ``TrainConfig.precision``.

    Measured on this project's 2-core Xeon (AMX): the paper's heads (semantic 768 + visual 512)
    fwd+bwd at batch 12,544 take ~440-580 ms in fp32 and ~150-250 ms under bf16 autocast; on
    a CPU without bf16 units bf16 is emulated (~1.5 GFLOP/s) or refused by oneDNN.
    """
    if precision not in ("auto", "bf16", "fp32"):
        raise ClipFieldsError(f"unknown precision {precision!r} (auto, bf16, fp32)")
    if precision == "auto":
        return "bf16" if cpu.has_bf16() else "fp32"
    if precision == "bf16":
        cpu.require_bf16("TrainConfig.precision='bf16'")
    return precision


@contextmanager
def deterministic_mode():
    """``torch.use_deterministic_algorithms(True, warn_only=True)`` for the block, without
    torch's NaN-filling of every uninitialised allocation (which that mode turns on and which
    costs ~0.5 s per paper-config step here; our code never reads uninitialised memory)."""
    import torch.utils.deterministic as tud

    prev = (
        torch.are_deterministic_algorithms_enabled(),
        torch.is_deterministic_algorithms_warn_only_enabled(),
        tud.fill_uninitialized_memory,
    )
    _set_deterministic(True, warn_only=True)
    tud.fill_uninitialized_memory = False
    try:
        yield
    finally:
        _set_deterministic(prev[0], warn_only=prev[1])
        tud.fill_uninitialized_memory = prev[2]


def _set_deterministic(mode: bool, *, warn_only: bool) -> None:
    """``torch.use_deterministic_algorithms(mode, warn_only=warn_only)``, without importing
    ``torch._inductor`` only to set its ``deterministic`` flag (most of a fine-tune's start-up
    on the 2-core EPYC, by cProfile; nothing here compiles) when it is not imported yet: then the
    flag is torch's own (``torch._C._set_deterministic_algorithms``), what the public call sets
    beside the inductor's."""
    import sys

    setter = getattr(torch._C, "_set_deterministic_algorithms", None)
    if "torch._inductor.config" in sys.modules or setter is None:
        torch.use_deterministic_algorithms(mode, warn_only=warn_only)
    else:
        setter(mode, warn_only=warn_only)
