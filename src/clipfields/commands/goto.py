"""``clipfields goto RUN_DIR "TEXT"``: a standing pose for a mobile robot to look at TEXT."""

from __future__ import annotations

import argparse
import dataclasses
import json

from clipfields.commands import _flags
from clipfields.commands.query import parse_vector
from clipfields.errors import ClipFieldsError
from clipfields.memory import load
from clipfields.navigation import LookAtConfig

#: A one-shot command: a feature cache that cannot be written (a full disk) ends it with its
#: error line (clipfields.cli, StoreNotCachedWarning), not an answer computed in RAM.
ONE_SHOT = True

HELP = (
    "Plan where a mobile robot should stand and look to see TEXT (its best object's centroid and "
    "box) or a point --xyz; refuses TEXT the memory says is not in the scene unless --anyway."
)


def _options(p) -> dict[str, str]:
    """A flag for each :class:`~clipfields.navigation.LookAtConfig` field; their
    :func:`clipfields.cli.translate` table."""
    metres = {f.name: "M" for f in dataclasses.fields(LookAtConfig)}
    return _flags.add_config_flags(p, LookAtConfig, metavar=metres)


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = _options(argparse.ArgumentParser(add_help=False))


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("text", metavar="TEXT", nargs="?", help="what to look at")
    parser.add_argument("--xyz", help="look at this point instead, e.g. 0.1,0.2,0.9")
    parser.add_argument("--mode", choices=["semantic", "visual", "both"], default="semantic")
    parser.add_argument("--up", help="up vector of the world frame (default: estimated)")
    _options(parser)
    parser.add_argument(
        "--anyway",
        action="store_true",
        help="plan even when the memory says TEXT is not in the scene (look at the best guess)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    if args.xyz is None and (args.text is None or not args.text.strip()):
        raise ClipFieldsError("the query is empty; give TEXT or --xyz X,Y,Z")
    target = parse_vector(args.xyz, "--xyz") if args.xyz is not None else args.text
    look = _flags.config_from_args(LookAtConfig, args)
    mem = load(args.run_dir)
    goal = mem.look_at(
        target,
        up=parse_vector(args.up),
        mode=args.mode,
        require_found=not args.anyway,
        **dataclasses.asdict(look),
    )
    if args.json:
        print(json.dumps(goal))
        return 0
    t, p = goal["target"], goal["position"]
    if "query" in goal:
        obj = goal.get("object")
        what = f"the {obj['label']} object's centroid" if obj else "target"
        note = "" if goal.get("found") else " (NOT FOUND: the best guess)"
        print(f"{goal['query']!r}: {what} ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) m{note}")
    print(f"stand at ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) m, {goal['distance']:.2f} m away")
    print(f"heading yaw {goal['yaw_deg']:.1f} deg, camera pitch {goal['pitch_deg']:.1f} deg")
    return 0
