"""``python -m experiments``: the paper's experiments against training-free baselines.

Run from the repository root: ``python -m experiments EXPERIMENT... [--quick] [-o DIR]``
(``fewshot``, ``instance``, ``fcn``, ``noise`` or ``all``); each writes its report
(``EXPERIMENT.json``, ``.md``, ``.png``) to ``DIR`` and prints its tables. A user error is one
``error:`` line and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
import time

from clipfields.cli import run_script
from clipfields.errors import ClipFieldsError
from clipfields.paths import sample_scene
from experiments import (
    EXPERIMENTS,
    METHODS,
    Config,
    Runner,
    load_scene,
    quick_config,
    run_experiment,
)
from experiments.report import markdown, write_report

HELP = "run an evaluation experiment (fewshot, instance, fcn, noise, all) on the APC scene"


def add_arguments(p):
    p.add_argument(
        "experiment",
        nargs="+",
        choices=[*EXPERIMENTS, "all"],
        help="experiment(s) to run; several share fits (fewshot and instance use the same)",
    )
    p.add_argument("--quick", action="store_true", help="CI mode: fewer seeds, K, steps")
    p.add_argument("--seeds", type=int, default=None, help="number of seeds (default 3; quick 1)")
    p.add_argument(
        "--methods",
        default=None,
        help="comma-separated methods (default field,voxelmap,reprojection; the fcn "
        "experiment adds fcn)",
    )
    p.add_argument("--scene", default=None, help="APC capture folder (default: the sample scene)")
    p.add_argument(
        "--stride",
        type=int,
        default=None,
        help="keep every N-th pixel per direction of every map, for all methods "
        "(default 2; 4 with --quick)",
    )
    p.add_argument("--ks", default=None, help="comma-separated K values (labelled views)")
    p.add_argument(
        "--noise-ks", default=None, help="comma-separated K values of the noise experiment"
    )
    p.add_argument(
        "--noise-levels", default=None, help="comma-separated flip probabilities (noise)"
    )
    p.add_argument("--field-steps", type=int, default=None, help="training steps of the field")
    p.add_argument("-o", "--output", default="eval-out", help="report folder")


def run(args) -> int:
    """Run the experiments ``args`` name (parsed by :func:`add_arguments`); the exit code."""
    methods = None
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        bad = [m for m in methods if m not in METHODS]
        if bad:
            raise ClipFieldsError(f"unknown method(s) {bad}; choose from {', '.join(METHODS)}")
    if args.seeds is not None and args.seeds < 1:
        raise ClipFieldsError("--seeds must be >= 1")
    cfg = quick_config(methods, args.seeds) if args.quick else Config()
    if not args.quick:
        if methods:
            cfg.methods = methods
        if args.seeds:
            cfg.seeds = args.seeds
    try:
        if args.ks:
            cfg.ks = tuple(int(x) for x in args.ks.split(","))
        if args.noise_ks:
            cfg.noise_ks = tuple(int(x) for x in args.noise_ks.split(","))
        if args.noise_levels:
            cfg.noise_levels = tuple(float(x) for x in args.noise_levels.split(","))
    except ValueError as e:
        raise ClipFieldsError(f"bad number list ({e})") from None
    if any(not 0 <= p <= 1 for p in cfg.noise_levels):
        raise ClipFieldsError("noise levels must lie in [0, 1]")
    if args.field_steps is not None:
        cfg.options.field_steps = args.field_steps
    if args.stride is None:
        args.stride = 4 if args.quick else 2
    if args.stride < 1:
        raise ClipFieldsError("--stride must be >= 1")
    scene = load_scene(args.scene or sample_scene("apc-shelf-scene-0000"), stride=args.stride)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    runner = Runner(scene, cfg, log)
    names = list(EXPERIMENTS) if "all" in args.experiment else list(dict.fromkeys(args.experiment))
    t = time.perf_counter()
    for name in names:
        result = run_experiment(name, scene, cfg, runner, log)
        paths = write_report(result, args.output)
        print(markdown(result))
        print(f"wrote {', '.join(str(p) for p in paths)}\n", flush=True)
    print(f"total {time.perf_counter() - t:.0f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments``: parse ``argv`` and :func:`run` it
    (:func:`clipfields.cli.run_script`: a :class:`~clipfields.errors.ClipFieldsError` is one
    ``error:`` line and its exit code, Ctrl-C or SIGTERM one ``interrupted:`` line)."""
    ap = argparse.ArgumentParser(prog="python -m experiments", description=HELP)
    add_arguments(ap)
    args = ap.parse_args(argv)
    return run_script(lambda: run(args))  # one error:/interrupted: line, SIGTERM as Ctrl-C


if __name__ == "__main__":
    sys.exit(main())
