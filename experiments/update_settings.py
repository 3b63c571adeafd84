"""``python -m experiments.update_settings``: how should an update fine-tune (issue 27)?

:class:`clipfields.update.UpdateConfig` decides how long an update fine-tunes (the plateau rule
on the news: ``eval_every``, ``patience``; at most ``steps``) and on how many of the new
capture's points (``points``, with as many replayed). This experiment chooses them on homes
that change between two captures, none of which reports a result:

on each *calibration* home (:mod:`benchmarks.apartment`, layouts 1-3; never a test layout),
a first capture of ``--base`` views along its walk (seed 0) at 160x120 is built as ``clipfields
build --labels gt`` builds it (``TrainConfig()``); then the home is rearranged
(:func:`benchmarks.apartment.rearranged`: one object moved, one gone, one new) and a second
capture of ``--more`` views (seed 1) is added to a copy of that run with each setting. Each
updated memory is judged as the issue's Must-show asks:

- **moved**, **gone**, **new**: :func:`benchmarks.update.judge_changes` (an object of the
  moved one's label at its new place, its centre within 5 cm of the new box, and none at the
  old; none of the gone one's label at its place, and, when it was the last of its class, its
  answer ``found: false`` and seen gone; one of the new one's label at its place);
- **located**: the home's query bank (:func:`benchmarks.apartment.home_queries` of the home
  after, :class:`benchmarks.quality.HomeJudge`) as ``benchmarks.update`` scores it;

and timed (the update's wall seconds, its fine-tuning steps). Prints one table a home;
``--json PATH`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.apartment import (
    CALIBRATION_LAYOUTS,
    build_apartment,
    calibration_only,
    rearranged,
    trajectory,
    write_apartment,
    write_home_queries,
)

#: The settings tried: ``UpdateConfig`` fields (the rest default).
SETTINGS = (
    {"eval_every": 10, "patience": 2, "points": 100_000},
    {"eval_every": 10, "patience": 3, "points": 100_000},
    {"eval_every": 5, "patience": 2, "points": 100_000},
    {"eval_every": 10, "patience": 2, "points": 50_000},
    {"eval_every": 10, "patience": 2, "points": 250_000},
)


def run_home(layout: int, base: int, more: int, settings, work: Path) -> dict:
    """Build one calibration home's first capture, then update a copy of its run with the
    rearranged home's second capture once per setting."""
    from benchmarks.update import judge_changes
    from clipfields.dataset import BuildConfig, build_dataset
    from clipfields.memory import load
    from clipfields.train import TrainConfig, train
    from clipfields.update import UpdateConfig, update_run
    from experiments.dense_plateau import _score

    apt = build_apartment(layout)
    after, changes = rearranged(apt, seed=0)
    write_apartment(work / "cap1", width=160, height=120, apt=apt,
                    poses=trajectory(base, 0, apt), color_format="png")  # fmt: skip
    write_apartment(work / "cap2", width=160, height=120, apt=after,
                    poses=trajectory(more, 1, after), color_format="png")  # fmt: skip
    write_home_queries(work / "queries.json", after)
    bc = BuildConfig(labels="gt", clip="none")
    t0 = time.perf_counter()
    ds = build_dataset(work / "cap1", work / "run" / "dataset", bc, progress=False)
    train(ds.path, work / "run", TrainConfig(), None, progress=False)
    out = {"layout": layout, "base": base, "more": more, "build_s": round(time.perf_counter()
           - t0, 1), "changes": {k: v["class"] for k, v in changes.items()}, "rows": []}  # fmt: skip
    for s in settings:
        run = work / "updated"
        shutil.rmtree(run, ignore_errors=True)
        shutil.copytree(work / "run", run, ignore=shutil.ignore_patterns("dataset", "cache"))
        t0 = time.perf_counter()
        res = update_run(run, work / "cap2", bc, UpdateConfig(**s), progress=False)
        secs = time.perf_counter() - t0
        mem = load(run, progress=False)
        row = dict(s) | {"seconds": round(secs, 2), "steps": int(res.train.step),
                         "carved": res.carved, "added": res.added}  # fmt: skip
        row |= judge_changes(mem, changes, after)
        row |= _score(mem, work / "queries.json", work / "cap2", after, layout)
        out["rows"].append(row)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.update_settings", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--layouts", type=int, nargs="+", default=list(CALIBRATION_LAYOUTS),
                    help="calibration layouts")  # fmt: skip
    ap.add_argument("--base", type=int, default=300, help="views of the first capture")
    ap.add_argument("--more", type=int, default=100, help="views of the second capture")
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the numbers")
    a = ap.parse_args(argv)
    calibration_only(a.layouts)
    results = []
    for layout in a.layouts:
        with tempfile.TemporaryDirectory(prefix=f"cf-upd-{layout}-") as tmp:
            r = run_home(layout, a.base, a.more, SETTINGS, Path(tmp))
        results.append(r)
        ch = r["changes"]
        print(
            f"home {layout}: {r['base']} + {r['more']} views at 160x120, first build "
            f"{r['build_s']} s; moved {ch['moved']}, gone {ch['gone']}, new {ch['new']}"
        )
        print("| eval_every | patience | points | steps | update s | moved | old place empty "
              "| gone | new | located |")  # fmt: skip
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for w in r["rows"]:
            print(f"| {w['eval_every']} | {w['patience']} | {w['points']:,} | {w['steps']} | "
                  f"{w['seconds']} | {w['moved']} | {w['moved_old']} | {w['gone']} | "
                  f"{w['new']} | {w['located']}/{w['present']} |", flush=True)  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    from clipfields.cli import run_script

    sys.exit(run_script(main))
