"""``clipfields train DATASET_DIR -o RUN_DIR``: train a CLIP-Field on a labelled point dataset."""

from __future__ import annotations

import argparse

from clipfields.commands import _flags, stopping
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.runs import RunFolder
from clipfields.train import PRESETS, TrainConfig, auto_field_config, train

HELP = "train a CLIP-Field on a labelled point dataset and write a run folder"

_DEFAULTS = TrainConfig()

#: Fields with no training flag, and why: ``seed`` is the command's own (``clipfields train
#: --seed``; ``clipfields build`` takes labelling's ``--seed``); ``betas`` is a pair, set in
#: Python only.
TRAIN_SKIP = ("seed", "betas")
#: The plateau rule's fields, in their own group of the help.
STOP_FIELDS = ("stop", "eval_every", "patience", "min_delta", "min_steps", "val_points")
#: ``FieldConfig`` fields with no flag: the grid has its own (``--grid-*``); the heads' output
#: sizes are set from the dataset (its text encoder's and CLIP's dimensions, its instance ids).
FIELD_SKIP = ("grid", "text_dim", "clip_dim", "num_instances")

#: Help that says more than the field's docstring: what a preset or another flag changes.
_HELP = {
    "steps": f"total optimisation steps (default {_DEFAULTS.steps}, or unlimited when only "
    "--minutes is given)",
    "minutes": "time budget for this invocation, minutes",
    "lr": f"Adam learning rate (default {_DEFAULTS.lr}; the paper preset: 1e-4)",
    "weight_decay": f"Adam's L2 weight decay (default {_DEFAULTS.weight_decay:g})",
    "precision": "MLP heads precision (auto: bf16 where the CPU has bf16 units)",
    "instance_alpha": f"weight of the instance term (default {_DEFAULTS.instance_alpha:g}; "
    "the paper preset: 100 on the unscaled cross-entropy)",
    "instance_normalize": "divide the instance term by log(instances + 1), a uniform guess's "
    "(default on; the paper preset: off)",
    "label_balance": "draw a point in proportion to its label's count ** -B: 0 every point "
    f"once an epoch, 1 every label equally often (default {_DEFAULTS.label_balance:g}; the "
    "paper preset: 0)",
    "decay_normalized_heads": "apply the weight decay to the semantic and visual heads too "
    "(default on, the paper's training)",
    "stop": "plateau: stop when held-out accuracy stops improving; steps: train to "
    "--steps/--minutes (default: plateau; the paper preset: steps)",
}
_METAVAR = {"checkpoint_every": "N", "label_balance": "B", "eval_every": "N", "patience": "K"}


def add_arguments(p):
    p.add_argument("dataset", metavar="DATASET_DIR", nargs="?", help="dataset folder "
                   "(`clipfields label`); with --resume, default: the run's own")  # fmt: skip
    p.add_argument("-o", "--output", required=True, metavar="RUN_DIR", help="run folder")
    _flags.add_config_flags(p, TrainConfig, only=["seed"])
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR")
    add_training_options(p)


def add_training_options(p) -> dict[str, str]:
    """Training options shared by ``clipfields train`` and ``clipfields build``: a flag for
    each field of :class:`TrainConfig` (but :data:`TRAIN_SKIP`), :class:`FieldConfig` (but
    :data:`FIELD_SKIP`) and :class:`HashGridConfig` (``--grid-*``), and ``--preset``; returns
    their :func:`clipfields.cli.translate` table."""
    kw = {"help": _HELP, "metavar": _METAVAR}
    flags = _flags.add_config_flags(p, TrainConfig, only=["steps", "minutes", "batch_size"], **kw)
    p.add_argument("--preset", choices=sorted(PRESETS), default="auto",
                   help="auto: a field sized from the dataset, lr 1e-3, stop when held-out "
                   "accuracy stops improving (--steps/--minutes cap it); paper: the paper's "
                   "hyper-parameters and field, fixed steps; fast: paper with lr 1e-3")  # fmt: skip
    rest = [f for f in _DEFAULTS.__dataclass_fields__
            if f not in (*TRAIN_SKIP, *STOP_FIELDS, "steps", "minutes", "batch_size")]  # fmt: skip
    flags |= _flags.add_config_flags(p, TrainConfig, only=rest, **kw)
    flags |= _flags.add_config_flags(p, FieldConfig, only=["backend"],
                                     help={"backend": "hash grid implementation"})  # fmt: skip
    p.add_argument("--no-instance", action="store_true",
                   help="no instance head (as --no-instance-head)")  # fmt: skip
    s = p.add_argument_group("when to stop (default: at a plateau of held-out accuracy)")
    flags |= _flags.add_config_flags(s, TrainConfig, only=STOP_FIELDS, **kw)
    g = p.add_argument_group("field shape (default: sized from the dataset; --preset paper: "
                             "the paper's)")  # fmt: skip
    flags |= _flags.add_config_flags(g, HashGridConfig, prefix="grid_", show_default=False)
    flags |= _flags.add_config_flags(g, FieldConfig, skip=(*FIELD_SKIP, "backend"),
                                     help={"hidden": "head hidden width"})  # fmt: skip
    return flags


#: The library's names for what the training options set (:func:`clipfields.cli.translate`).
FLAGS = {
    **add_training_options(argparse.ArgumentParser(add_help=False)),
    "TrainConfig.seed": "--seed",
    "TrainConfig.precision='bf16'": "--precision bf16",
    "resume=True": "--resume",
}


def configs_from_args(args):
    """``(TrainConfig, FieldConfig)`` from the parsed training options, checked
    (:meth:`TrainConfig.check`, :meth:`FieldConfig.check`: one clear error naming the field,
    which :data:`FLAGS` turns into the flag): the preset's configuration with the fields whose
    flags were given; the field is sized from the dataset (but the paper preset's) with the
    shape flags given over it."""
    over = {}
    if args.steps is None and args.minutes is not None:
        over["steps"] = None  # only a time budget: no step limit
    if getattr(args, "no_instance", False):
        over["instance_head"] = False
    cfg = _flags.config_from_args(TrainConfig, args, base=TrainConfig.preset(args.preset),
                                  skip=("betas",), **over)  # fmt: skip
    shape = _flags.given(HashGridConfig, args, prefix="grid_")
    field = _flags.given(FieldConfig, args, skip=FIELD_SKIP)
    backend = field.get("backend", FieldConfig().backend)
    cfg.check()
    if args.preset != "paper":
        # sized from the dataset (auto_field_config), then the shape flags given
        def sized(ds, shape=shape, field=field, backend=backend):
            fc = auto_field_config(ds, backend=backend)
            for n, v in shape.items():
                setattr(fc.grid, n, v)
            for n, v in field.items():
                setattr(fc, n, v)
            return fc

        sized.backend = backend  # what a resumed run takes from the flags
        probe = FieldConfig(grid=HashGridConfig(**shape), **field)
        probe.check()  # the flags' values, before any work
        return cfg, sized
    fc = FieldConfig(grid=HashGridConfig(**shape), **field)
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
