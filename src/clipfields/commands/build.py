"""``clipfields build CAPTURE --labels SOURCE -o RUN_DIR``: label and train in one go.

The dataset goes to ``RUN_DIR/dataset`` (or ``--dataset DIR``); rerunning the same command
resumes whichever stage was interrupted.
"""

from __future__ import annotations

from pathlib import Path

from clipfields.commands import label as _label
from clipfields.commands import stopping
from clipfields.commands import train as _train
from clipfields.dataset import build_dataset
from clipfields.runs import DatasetFolder, RunFolder
from clipfields.train import train

HELP = "label a capture and train a field on it (label + train)"
CONFLICT_HANDLER = "resolve"  # -o is the run folder here, not the dataset folder
#: The library's names for what the options set (:func:`clipfields.cli.translate`); not
#: ``overwrite=True`` nor ``resume=True``: the build always resumes.
FLAGS = {
    k: v
    for k, v in {**_label.FLAGS, **_train.FLAGS}.items()
    if k not in ("overwrite=True", "resume=True")
}


def add_arguments(p):
    _label.add_arguments(p)  # CAPTURE, --labels, --seed, ... and -o (replaced below)
    p.add_argument("-o", "--output", required=True, metavar="RUN_DIR", help="run folder")
    p.add_argument("--dataset", default=None, metavar="DIR",
                   help="where the dataset goes (default RUN_DIR/dataset)")  # fmt: skip
    _train.add_training_options(p)


def folders(args) -> tuple[Path, Path]:
    """``(run folder, dataset folder)`` of the parsed options."""
    run_dir = Path(args.output)
    return run_dir, Path(args.dataset) if args.dataset else RunFolder(run_dir).dataset_dir


def build_and_train(args, progress: bool = True):
    """What ``clipfields build`` does (``clipfields build-many`` does it per capture): label
    ``args.capture`` into the dataset folder (resuming), then train or continue the run,
    printing both summaries; returns ``(BuildResult, TrainResult)``."""
    run_dir, ds_dir = folders(args)
    cfg, fc = _train.configs_from_args(args)
    label_cfg = _label.config_from_args(args)
    rc = _label.ray_config_from_args(args)
    res = build_dataset(args.capture, ds_dir, label_cfg, overwrite=False, ray=rc,
                        progress=progress)  # fmt: skip
    print(_label.format_summary(res.summary))
    print(f"dataset: {res.path}")
    # A run with a checkpoint (or one committed just before a kill): continue it.
    resume = RunFolder(run_dir).has_checkpoint()
    tres = train(res.path, run_dir, cfg, fc, resume=resume, progress=progress)
    print(_train.format_result(tres))
    return res, tres


def run(args) -> int:
    """Label, then train; SIGINT/SIGTERM or a full disk end with what was saved and the same
    command to resume (:mod:`clipfields.commands.stopping`)."""

    run_dir, ds_dir = folders(args)
    _train.configs_from_args(args)  # bad options: the error before anything starts
    _label.config_from_args(args)
    _label.ray_config_from_args(args)

    def body():
        build_and_train(args)
        return 0

    def saved():
        if not DatasetFolder(ds_dir).meta.is_file():
            return stopping.dataset_saved(ds_dir) + "; training has not started"
        return stopping.dataset_saved(ds_dir) + "; " + stopping.run_saved(run_dir)

    return stopping.guarded(body, saved, lambda: stopping.command_line(args))
