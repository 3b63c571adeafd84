"""``clipfields train DATASET_DIR -o RUN_DIR``: train a CLIP-Field on a labelled point dataset."""

from __future__ import annotations

from clipfields.commands import stopping
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.runs import RunFolder
from clipfields.train import PRESETS, TrainConfig, auto_field_config, train

HELP = "train a CLIP-Field on a labelled point dataset and write a run folder"

_DEFAULTS = TrainConfig()

#: The library's names for what the training options set (:func:`clipfields.cli.translate`).
_TRAIN = (
    "steps minutes batch_size lr weight_decay checkpoint_every precision seed stop eval_every "
    "patience min_delta min_steps val_points instance_alpha label_balance"
)
_GRID = "levels features log2_table_size base_resolution"
FLAGS = {
    **{f"TrainConfig.{k}": "--" + k.replace("_", "-") for k in _TRAIN.split()},
    "TrainConfig.precision='bf16'": "--precision bf16",
    "FieldConfig.hidden": "--hidden",
    "FieldConfig.backend": "--backend",
    **{f"HashGridConfig.{k}": "--grid-" + k.replace("_", "-") for k in _GRID.split()},
    "resume=True": "--resume",
}


def add_arguments(p):
    p.add_argument("dataset", metavar="DATASET_DIR", nargs="?", help="dataset folder "
                   "(`clipfields label`); with --resume, default: the run's own")  # fmt: skip
    p.add_argument("-o", "--output", required=True, metavar="RUN_DIR", help="run folder")
    p.add_argument("--seed", type=int, default=_DEFAULTS.seed)
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR")
    add_training_options(p)


def add_training_options(p):
    """Training options shared by ``clipfields train`` and ``clipfields build``."""
    p.add_argument("--steps", type=int, default=None,
                   help=f"total optimisation steps (default {_DEFAULTS.steps}, or unlimited "
                   "when only --minutes is given)")  # fmt: skip
    p.add_argument("--minutes", type=float, default=None, help="time budget for this invocation")
    p.add_argument("--batch-size", type=int, default=_DEFAULTS.batch_size, help="points per step")
    p.add_argument("--preset", choices=sorted(PRESETS), default="auto",
                   help="auto: a field sized from the dataset, lr 1e-3, stop when held-out "
                   "accuracy stops improving (--steps/--minutes cap it); paper: the paper's "
                   "hyper-parameters and field, fixed steps; fast: paper with lr 1e-3")  # fmt: skip
    p.add_argument("--lr", type=float, default=None,
                   help=f"Adam learning rate (default {_DEFAULTS.lr}; fast preset 1e-3)")  # fmt: skip
    p.add_argument("--weight-decay", type=float, default=_DEFAULTS.weight_decay)
    p.add_argument("--checkpoint-every", type=int, default=_DEFAULTS.checkpoint_every,
                   metavar="N", help="steps between checkpoints (0: only at the end)")  # fmt: skip
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                   help="MLP heads precision (auto: bf16 where the CPU has bf16 units)")  # fmt: skip
    p.add_argument("--backend", choices=["auto", "cpp", "torch"], default="auto",
                   help="hash grid implementation")  # fmt: skip
    p.add_argument("--no-instance", action="store_true", help="no instance head")
    p.add_argument("--instance-alpha", type=float, default=None,
                   help=f"weight of the instance term (default {_DEFAULTS.instance_alpha:g}; "
                   "the paper preset: 100 on the unscaled cross-entropy)")  # fmt: skip
    p.add_argument("--label-balance", type=float, default=None, metavar="B",
                   help="draw a point in proportion to its label's count ** -B: 0 every point "
                   f"once an epoch, 1 every label equally often (default "
                   f"{_DEFAULTS.label_balance:g})")  # fmt: skip
    s = p.add_argument_group("when to stop (default: at a plateau of held-out accuracy)")
    s.add_argument("--stop", choices=["plateau", "steps"], default=None,
                   help="plateau: stop when held-out accuracy stops improving; steps: train to "
                   "--steps/--minutes (default: plateau; the paper preset: steps)")  # fmt: skip
    s.add_argument("--eval-every", type=int, default=_DEFAULTS.eval_every, metavar="N",
                   help="steps between held-out evaluations")  # fmt: skip
    s.add_argument("--patience", type=int, default=_DEFAULTS.patience, metavar="K",
                   help="stop after K evaluations without a gain")  # fmt: skip
    s.add_argument("--min-delta", type=float, default=_DEFAULTS.min_delta,
                   help="the gain in held-out accuracy that counts")  # fmt: skip
    s.add_argument("--min-steps", type=int, default=_DEFAULTS.min_steps,
                   help="never stop at a plateau before this step")  # fmt: skip
    s.add_argument("--val-points", type=int, default=_DEFAULTS.val_points,
                   help="labelled points kept back to score (when no frame is held out)")  # fmt: skip
    g = p.add_argument_group("field shape (default: sized from the dataset; --preset paper: "
                             "the paper's)")  # fmt: skip
    g.add_argument("--grid-levels", type=int, default=None)
    g.add_argument("--grid-features", type=int, default=None)
    g.add_argument("--grid-log2-table-size", type=int, default=None)
    g.add_argument("--grid-base-resolution", type=int, default=None)
    g.add_argument("--hidden", type=int, default=None, help="head hidden width")


def configs_from_args(args):
    """``(TrainConfig, FieldConfig)`` from the parsed training options, checked
    (:meth:`TrainConfig.check`, :meth:`FieldConfig.check`: one clear error naming the field,
    which :data:`FLAGS` turns into the flag)."""

    steps = args.steps
    if steps is None and args.minutes is None:
        steps = TrainConfig.preset(args.preset).steps
    extra = {} if args.lr is None else {"lr": args.lr}
    if args.stop is not None:
        extra["stop"] = args.stop
    if args.instance_alpha is not None:
        extra["instance_alpha"] = args.instance_alpha
    if args.label_balance is not None:
        extra["label_balance"] = args.label_balance
    cfg = TrainConfig.preset(
        args.preset,
        steps=steps,
        minutes=args.minutes,
        batch_size=args.batch_size,
        **extra,
        weight_decay=args.weight_decay,
        seed=args.seed,
        checkpoint_every=args.checkpoint_every,
        precision=args.precision,
        instance_head=not args.no_instance,
        eval_every=args.eval_every,
        patience=args.patience,
        min_delta=args.min_delta,
        min_steps=args.min_steps,
        val_points=args.val_points,
    )
    shape = {n: getattr(args, f"grid_{n}") for n in _GRID.split()}
    shape = {n: v for n, v in shape.items() if v is not None}
    cfg.check()
    if args.preset != "paper":
        # sized from the dataset (auto_field_config), then the shape flags given
        def sized(ds, shape=shape, hidden=args.hidden, backend=args.backend):
            fc = auto_field_config(ds, backend=backend)
            for n, v in shape.items():
                setattr(fc.grid, n, v)
            if hidden is not None:
                fc.hidden = hidden
            return fc

        sized.backend = args.backend  # what a resumed run takes from the flags
        probe = FieldConfig(grid=HashGridConfig(**shape), backend=args.backend)
        if args.hidden is not None:
            probe.hidden = args.hidden
        probe.check()  # the flags' values, before any work
        return cfg, sized
    fc = FieldConfig(grid=HashGridConfig(**shape), backend=args.backend)
    if args.hidden is not None:
        fc.hidden = args.hidden
    fc.check()
    return cfg, fc


def format_result(res) -> str:
    """Human-readable summary of a :class:`clipfields.train.TrainResult`."""
    acc = "" if res.train_accuracy is None else f", train accuracy {res.train_accuracy:.3f}"
    if res.heldout_accuracy is not None:
        acc += f", held-out accuracy {res.heldout_accuracy:.3f}"
    curve = ""
    if res.curve:
        from clipfields.train import Plateau

        p = Plateau(1, 1, 0.0, 0, curve=res.curve)
        curve = f"held-out accuracy by step: {p.format_curve()}\n"
    reason = f"stopped by {res.stop_reason}\n" if res.stop_reason else ""
    return (
        curve + reason + f"trained steps {res.start_step}->{res.step} in {res.seconds:.1f} s "
        f"({res.points_per_s:,.0f} points/s; heads {res.precision}, grid {res.backend}, "
        f"table optimizer {res.table_optimizer})\n"
        f"final loss {res.final_loss:.4f} (last-10 mean {res.smoothed_loss:.4f}: "
        + ", ".join(f"{k} {v:.4f}" for k, v in res.losses.items() if k != "total")
        + f"){acc}\n"
        f"run: {res.run_dir}"
    )


def run(args) -> int:
    """Train; SIGINT/SIGTERM checkpoint and stop, a full disk ends with what was kept
    (:mod:`clipfields.commands.stopping`)."""
    from pathlib import Path

    cfg, fc = configs_from_args(args)
    out = Path(args.output)

    def body():
        res = train(args.dataset, args.output, cfg, fc, resume=args.resume)
        print(format_result(res))
        return 0

    return stopping.guarded(
        body,
        lambda: stopping.run_saved(out),
        # a folder holding a run (or its config, from a start stopped before any checkpoint)
        # is continued with --resume; otherwise the same command starts it again
        lambda: stopping.command_line(args, resume=RunFolder(out).is_run()),
    )
