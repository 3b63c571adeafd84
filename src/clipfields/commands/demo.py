"""``clipfields demo``: labels, training, held-out segmentation and queries on the APC sample."""

from __future__ import annotations

import argparse
from pathlib import Path

from clipfields.commands import _flags
from clipfields.demo import DEMO_TRAIN, DemoConfig, run_demo

HELP = "Run the whole pipeline on the APC shelf sample scene and write a report."

#: ``DemoConfig`` fields with no generated flag: ``out_dir`` is ``-o/--output``; ``queries``
#: (the demo's query table) is set in Python only.
DEMO_SKIP = ("out_dir", "queries")


def _options(p) -> dict[str, str]:
    """A flag for each :class:`~clipfields.demo.DemoConfig` field but :data:`DEMO_SKIP`;
    their :func:`clipfields.cli.translate` table."""
    steps = f"training steps (default {DEMO_TRAIN['steps']}; 40 with --quick)"
    return _flags.add_config_flags(p, DemoConfig, skip=DEMO_SKIP, help={"steps": steps})


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = {**_options(argparse.ArgumentParser(add_help=False)), "DemoConfig.out_dir": "--output"}


def add_arguments(parser) -> None:
    parser.add_argument(
        "-o", "--output", default="clipfields-demo", help="output folder (default clipfields-demo)"
    )
    _options(parser)


def run(args) -> int:
    cfg = _flags.config_from_args(DemoConfig, args, out_dir=Path(args.output))
    run_demo(cfg)
    return 0
