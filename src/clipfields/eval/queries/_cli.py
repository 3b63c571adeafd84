"""The query table: natural-language queries over a scene, for the field and the baselines.

The command line (``python -m clipfields.eval.queries``, :func:`main`): the scene from the
options, then the selection, the calibration or the evaluation of the chosen split.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from clipfields.errors import ClipFieldsError
from clipfields.eval.apc import (
    DEMO_TRAIN,
)
from clipfields.eval.queries._methods import DEFAULT_TRAIN, build_dataset_for, field_memory
from clipfields.eval.queries._scenes import SCENES, SPLITS, QueryScene, load_queries
from clipfields.eval.queries._score import evaluate, summarise, table
from clipfields.eval.queries._tune import calibrate, select_field
from clipfields.memory import load
from clipfields.objects import FoundRule
from clipfields.text import TEMPLATES


def _ints(s: str) -> list[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ClipFieldsError(f"expected comma-separated frame numbers, got {s!r}") from None


def scene_from_args(args) -> QueryScene:
    if args.capture:
        if not (args.label_frames and args.test_frames and args.queries):
            raise ClipFieldsError("--capture needs --label-frames, --test-frames and --queries")
        return QueryScene(name=Path(args.capture).name, capture=Path(args.capture),
                          label_frames=_ints(args.label_frames),
                          test_frames=_ints(args.test_frames), queries=Path(args.queries),
                          background=args.background, format=args.format)  # fmt: skip
    if args.scene not in SCENES:
        raise ClipFieldsError(f"unknown scene {args.scene!r}; choose from {', '.join(SCENES)}")
    scene = SCENES[args.scene]()
    if args.queries:
        scene.queries = Path(args.queries)
    return scene


def main(argv=None, log=print) -> int:
    p = argparse.ArgumentParser(prog="python -m clipfields.eval.queries",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--scene", default="apc", help=f"a registered scene ({', '.join(SCENES)})")
    p.add_argument("--capture", help="any capture with ground truth instead of --scene")
    p.add_argument("--label-frames", help="with --capture: frames that give labels")
    p.add_argument("--test-frames", help="with --capture: held-out frames (2D answers)")
    p.add_argument("--queries", help="query file (default: the scene's)")
    p.add_argument("--background", default="background", help="with --capture: id 0's name")
    p.add_argument("--format", default=None, help="with --capture: capture format")
    p.add_argument("--split", choices=SPLITS, default="test", help="which queries (default test)")
    p.add_argument("--scenes", help="with --calibrate: several registered scenes, comma-separated "
                   "(e.g. apc,apartment): one found rule chosen for all of them at once")  # fmt: skip
    p.add_argument("--run", action="append",
                   help="a trained run of this scene's label frames (default: train); with "
                   "--scenes, NAME=RUN (repeatable)")  # fmt: skip
    p.add_argument("--default-training", action="store_true",
                   help="train each field with the default build settings (TrainConfig(), "
                   "FieldConfig()) instead of the scene's hand-picked ones")  # fmt: skip
    p.add_argument("--calibrate", action="store_true",
                   help="choose the found rule and compare prompt templates (calibration split)")  # fmt: skip
    p.add_argument("--select", action="store_true",
                   help="compare the candidate field settings (validation frames)")  # fmt: skip
    p.add_argument("--template", choices=list(TEMPLATES),
                   help="answer with this query template (default: the memory's); with "
                   "--calibrate, calibrate the found rule for this template only")  # fmt: skip
    p.add_argument("--near", type=float, help="the found rule's near (default: the calibrated)")
    p.add_argument("--margin", type=float,
                   help="the found rule's margin (default: the calibrated)")  # fmt: skip
    p.add_argument("--work-dir", help="keep the datasets and the runs here (default: datasets in "
                   "a temp folder, the fields in memory)")  # fmt: skip
    p.add_argument("-o", "--output", help="write the rows and summary as JSON here")
    args = p.parse_args(argv)
    try:
        return _main(args, log)
    except ClipFieldsError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return e.exit_code


def _train_or_load(scene: QueryScene, run: str | None, work: Path, default: bool, log,
                   keep: bool = False):  # fmt: skip
    """The scene's memory: ``run`` loaded, else a field trained on its dataset (built into
    ``work``), in RAM, or into ``work / "run"`` when ``keep`` (``--work-dir``)."""
    if run:
        return load(Path(run), progress=False)
    settings = DEFAULT_TRAIN if default else (scene.train or DEMO_TRAIN)
    t0 = time.perf_counter()
    ds = build_dataset_for(scene, work / "dataset", default=default)
    mem = field_memory(ds, settings, work / "run" if keep else None)
    what = "the default build settings" if default else settings
    log(f"trained the {scene.name} field ({what}) in {time.perf_counter() - t0:.0f} s")
    return mem


def _work_dir(args):
    """``(folder, temp)``: ``--work-dir`` (made if missing), else a temporary folder that the
    caller cleans up (``temp``, None for ``--work-dir``)."""
    if args.work_dir:
        work = Path(args.work_dir)
        work.mkdir(parents=True, exist_ok=True)
        return work, None
    tmp = tempfile.TemporaryDirectory(prefix="cf-queries-")
    return Path(tmp.name), tmp


def _runs(args) -> dict[str, str]:
    out = {}
    for r in args.run or []:
        if "=" not in r:
            raise ClipFieldsError(f"with --scenes, --run takes NAME=RUN, got {r!r}")
        k, v = r.split("=", 1)
        out[k.strip()] = v
    return out


def _main_scenes(args, log) -> int:
    if not args.calibrate:
        raise ClipFieldsError("--scenes goes with --calibrate (evaluate one scene at a time)")
    names = [n.strip() for n in args.scenes.split(",") if n.strip()]
    bad = [n for n in names if n not in SCENES]
    if bad or len(names) < 1:
        raise ClipFieldsError(f"unknown scene(s) {bad}; choose from {', '.join(SCENES)}")
    runs = _runs(args)
    work, tmp = _work_dir(args)
    try:
        scenes = [SCENES[n]() for n in names]
        mems = []
        for sc in scenes:
            m = _train_or_load(sc, runs.get(sc.name), work / sc.name, args.default_training, log,
                               keep=tmp is None)  # fmt: skip
            if args.template:
                m.prompt_template = args.template
            mems.append(m)
        cal = calibrate(scenes, mems, log, templates=[args.template] if args.template else None)
        result = {"scenes": names, "calibration": cal,
                  "default_training": bool(args.default_training)}  # fmt: skip
        if args.output:
            Path(args.output).write_text(json.dumps(result, indent=1, default=float))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


def _main(args, log) -> int:
    if args.scenes:
        return _main_scenes(args, log)
    if args.run and len(args.run) > 1:
        raise ClipFieldsError("one --run per scene; several go with --scenes NAME=RUN")
    scene = scene_from_args(args)
    work, tmp = _work_dir(args)
    result: dict = {"scene": scene.name, "capture": str(scene.capture),
                    "label_frames": scene.label_frames, "test_frames": scene.test_frames,
                    "queries": str(scene.queries)}  # fmt: skip
    try:
        if args.select:
            log(f"field settings on validation frames of {scene.name} (calibration queries):")
            result["select"] = select_field(scene, work, log, keep=tmp is None)
        else:
            mem = _train_or_load(scene, args.run[0] if args.run else None, work,
                                 args.default_training, log, keep=tmp is None)  # fmt: skip
            if args.template:  # e.g. what --calibrate chose on this scene's calibration queries
                mem.prompt_template = args.template
            if args.near is not None or args.margin is not None:
                mem.found_rule = FoundRule(
                    margin=mem.found_rule.margin if args.margin is None else args.margin,
                    near=mem.found_rule.near if args.near is None else args.near,
                )
            if args.calibrate:
                result["calibration"] = calibrate(
                    scene, mem, log, templates=[args.template] if args.template else None
                )
            else:
                qs = load_queries(scene.queries, args.split)
                rows = evaluate(scene, mem, qs)
                s = summarise(rows)
                result.update(rows=rows, summary=s, split=args.split,
                              found_rule={"margin": mem.found_rule.margin,
                                          "near": mem.found_rule.near},
                              template=mem.prompt_template)  # fmt: skip
                log(f"{len(qs)} {args.split} queries on {scene.name} (label frames "
                    f"{scene.label_frames}, 2D test frames {scene.test_frames}; template "
                    f"{mem.prompt_template!r}, found rule near {mem.found_rule.near:g}, margin "
                    f"{mem.found_rule.margin:+g}):\n")  # fmt: skip
                log(table(rows, s))
        if args.output:
            Path(args.output).write_text(json.dumps(result, indent=1, default=float))
    finally:
        if tmp is not None:
            tmp.cleanup()
