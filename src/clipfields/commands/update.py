"""``clipfields update RUN_DIR CAPTURE --labels SOURCE``: a new capture of the run's place
folded into its memory (:mod:`clipfields.update`): what is gone carved away, what is new
added, the field fine-tuned; ``clipfields query RUN_DIR`` then answers from the update."""

from __future__ import annotations

import argparse
import dataclasses

from clipfields.commands import _flags, stopping
from clipfields.commands.label import add_frame_arguments, frames
from clipfields.dataset import BuildConfig
from clipfields.runs import RunFolder
from clipfields.update import UpdateConfig, update_run

HELP = "add a new capture of the same place to a run: carve what is gone, learn what is new"

#: The :class:`~clipfields.dataset.BuildConfig` fields ``update`` takes (the frame flags of
#: ``clipfields label``: :func:`clipfields.commands.label.add_frame_arguments`); every other
#: field is the run's own build's.
BUILD_FIELDS = ("labels", "format", "stride", "label_frames", "num_labelled", "seed")


def _options(p) -> dict[str, str]:
    """A flag for each :class:`~clipfields.update.UpdateConfig` field; their
    :func:`clipfields.cli.translate` table."""
    d = UpdateConfig()
    return _flags.add_config_flags(
        p,
        UpdateConfig,
        metavar={"tolerance": "M"},
        help={
            "steps": f"fine-tuning steps at most (default {d.steps})",
            "points": f"new labelled points the fine-tuning trains on at most (default "
            f"{d.points:,})",
            "eval_every": "steps between scorings of the news by the fine-tuning's stop "
            f"(default {d.eval_every})",
            "patience": f"stop after this many scorings without a gain (default {d.patience})",
            "replay": f"old labelled points replayed per new one (default {d.replay:g})",
            "tolerance": "depth agreement, metres, plus --relative x depth (default "
            f"{d.tolerance:g})",
            "relative": f"depth agreement growing with distance (default {d.relative:g})",
        },
    )


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = {
    **_options(argparse.ArgumentParser(add_help=False)),
    **{f"BuildConfig.{k}": "--" + k.replace("_", "-") for k in BUILD_FIELDS},
}


def add_arguments(p):
    p.add_argument("run", metavar="RUN_DIR", help="run folder (`clipfields build`)")
    p.add_argument("capture", metavar="CAPTURE", help="the new capture (same place, same world)")
    p.add_argument("--labels", required=True, metavar="SOURCE",
                   help="how the new capture is labelled (as `clipfields label --labels`)")  # fmt: skip
    add_frame_arguments(p)
    _options(p)


def run(args) -> int:
    """Update; SIGINT/SIGTERM or a full disk end with what was saved and the same command to
    resume (:mod:`clipfields.commands.stopping`): the previous memory stays what queries see
    until the update has finished."""
    others = [f.name for f in dataclasses.fields(BuildConfig) if f.name not in BUILD_FIELDS]
    bc = _flags.config_from_args(
        BuildConfig, args, skip=(*others, "label_frames"),
        label_frames=None if args.label_frames is None else frames(args.label_frames),
    )  # fmt: skip
    cfg = _flags.config_from_args(UpdateConfig, args)

    def body() -> int:
        res = update_run(args.run, args.capture, bc, cfg)
        print(f"update {res.update}: {res.seen:,} scene points seen again, {res.carved:,} carved "
              f"away (gone), {res.kept:,} kept, {res.added:,} added; {res.relabelled:,} old "
              f"labelled points take the new labels; new labels: "
              f"{', '.join(res.new_labels) or 'none'}")  # fmt: skip
        steps = res.train.step - res.train.start_step
        why = res.train.stop_reason
        if res.train.step == 0 and res.news_accuracy is not None:
            why = (f"nothing to learn: the field labels the new capture's points at "
                   f"{res.news_accuracy:.3f} already")  # fmt: skip
        print(f"fine-tuned {steps} steps ({why}); {res.seconds:.0f} s in all")
        print(f"run: {res.run_dir} (what `clipfields query {args.run}` answers from now)")
        return 0

    def saved() -> str:
        cur = RunFolder(args.run).current()
        return f"the memory is still the one at {cur.path}"

    return stopping.guarded(body, saved, lambda: stopping.command_line(args))
