"""``clipfields build-many MANIFEST``: many captures labelled and trained, one Ray task each.

The manifest (JSON or TOML, docs/formats.md) lists the captures with their options: any
``clipfields build`` option by its name (``label_frames``, ``steps``, ``minutes``, ...), under
``defaults`` for all of them or on one capture. Each capture is built by ``clipfields build``'s
own code (:func:`clipfields.commands.build.build_and_train`) in a Ray task; one progress bar
counts the captures done, one status line is printed as each ends, and one table sums them up
at the end. A capture that fails is a row of the table (its error in one line) and the others
go on; the exit code is 1 when one failed. Every build resumes, so the same command after a
stop goes on where each capture was.

The manifest is read and every capture's options are checked (by ``clipfields build``'s
parser and config checks) before Ray starts: a bad manifest is one ``error:`` line, exit 2.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
import tomllib
import warnings
from dataclasses import dataclass
from pathlib import Path

from clipfields.commands import build as _build
from clipfields.commands import label as _label
from clipfields.commands import train as _train
from clipfields.errors import ClipFieldsError

HELP = "label and train many captures (a JSON/TOML manifest), one Ray task each"

#: Manifest keys that are paths: relative ones are taken from the manifest's folder (the
#: options that name a model, such as ``clip``, only where that path exists).
PATH_KEYS = ("capture", "out", "dataset")
MODEL_KEYS = ("vocab", "clip", "text_encoder", "detector_model", "sam")
#: Options a manifest may not set: where the capture and run go have their own keys, and the
#: labelling of a capture runs inside its task (no Ray workers of its own).
NOT_OPTIONS = ("output", "o", "ray", "ray_workers", "ray_num_cpus", "ray_num_gpus", "help")


@dataclass
class Job:
    """One capture of the manifest: its row name, the ``clipfields build`` command line that
    builds it (``argv``, without the command name) and its folders."""

    name: str
    argv: list[str]
    capture: str
    out: str


class _Parser(argparse.ArgumentParser):
    """``clipfields build``'s parser whose errors are exceptions (a manifest's, not a
    command line's)."""

    def error(self, message):
        raise ClipFieldsError(message)


def build_parser() -> argparse.ArgumentParser:
    """The parser of one capture's ``clipfields build`` options."""
    p = _Parser(prog="clipfields build", conflict_handler="resolve", add_help=False)
    _build.add_arguments(p)
    return p


def add_arguments(p):
    p.add_argument("manifest", metavar="MANIFEST", help="JSON or TOML list of captures")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="a running Ray cluster (auto, HOST:6379, ray://HOST:10001; default: a "
                   "local cluster started for the run and stopped after it)")  # fmt: skip
    p.add_argument("--parallel", type=int, default=None, metavar="N",
                   help="captures built at once on the local cluster (default: as many as its "
                   "CPUs allow, at most the captures)")  # fmt: skip
    p.add_argument("--num-cpus", type=float, default=1.0, metavar="C",
                   help="CPUs each capture's task reserves (default 1)")  # fmt: skip
    p.add_argument("--num-gpus", type=float, default=0.0, metavar="G",
                   help="GPUs each capture's task reserves (default 0)")  # fmt: skip


def _value_args(flag: str, value, where: str, options=frozenset()) -> list[str]:
    """The command-line words of option ``flag`` set to ``value``; ``options``: the parser's
    option strings (``false`` for a ``--x/--no-x`` flag is ``--no-x``, for a plain switch
    nothing)."""
    if isinstance(value, bool):
        off = "--no-" + flag[2:]
        return [flag] if value else [off] if off in options else []
    if isinstance(value, (list, tuple)):
        if not all(isinstance(v, (int, float, str)) and not isinstance(v, bool) for v in value):
            raise ClipFieldsError(f"{where}: a list of numbers or names, got {value!r}")
        return [flag, ",".join(str(v) for v in value)]
    if isinstance(value, (int, float, str)):
        return [flag, str(value)]
    raise ClipFieldsError(f"{where}: a string, number, true/false or list, got {value!r}")


def _resolve(key: str, value, root: Path):
    """``value`` of ``key`` with a relative path taken from the manifest's folder ``root``."""
    if not isinstance(value, str) or not value or Path(value).is_absolute():
        return value
    if key in PATH_KEYS:
        return str(root / value)
    if key in MODEL_KEYS and (root / value).exists():
        return str(root / value)
    if key == "labels" and value.startswith("labelme:"):
        d = value.split(":", 1)[1]
        return value if Path(d).is_absolute() else "labelme:" + str(root / d)
    return value


def read_manifest(path: str | Path) -> list[Job]:
    """The manifest's captures as :class:`Job` s, each one's options checked by ``clipfields
    build``'s parser and config checks; one :class:`ClipFieldsError` naming the manifest, the
    capture and the problem otherwise."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ClipFieldsError(f"{path}: cannot read the manifest ({e.strerror or e})") from None
    try:
        m = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ClipFieldsError(
            f"{path}: not valid {path.suffix.lstrip('.') or 'JSON'}: {e}"
        ) from None
    if not isinstance(m, dict) or set(m) - {"defaults", "captures"}:
        extra = sorted(set(m) - {"defaults", "captures"}) if isinstance(m, dict) else m
        raise ClipFieldsError(f"{path}: a manifest has 'defaults' and 'captures' only, got {extra}")
    defaults, caps = m.get("defaults", {}), m.get("captures")
    if not isinstance(defaults, dict):
        raise ClipFieldsError(f"{path}: 'defaults' must be a table of options")
    if not isinstance(caps, list) or not caps:
        raise ClipFieldsError(f"{path}: 'captures' must be a non-empty list of captures")
    root = path.resolve().parent
    parser = build_parser()
    known = {a.dest for a in parser._actions if a.option_strings}
    options = {o for a in parser._actions for o in a.option_strings}
    exclusive = [{a.dest for a in g._group_actions} for g in parser._mutually_exclusive_groups]
    jobs, names = [], set()
    for k, entry in enumerate(caps):
        where = f"{path}: capture {k}"
        if not isinstance(entry, dict):
            raise ClipFieldsError(f"{where}: a table of options, got {entry!r}")
        # a capture's own option replaces the defaults' that exclude it (label_frames and
        # num_labelled)
        mine = {key.replace("-", "_") for key in entry}
        drop = {d for g in exclusive for d in g if g & mine and d not in mine}
        opts = {**{k: v for k, v in defaults.items() if k.replace("-", "_") not in drop},
                **entry}  # fmt: skip
        for key in ("capture", "out"):
            if not isinstance(opts.get(key), str) or not opts[key]:
                raise ClipFieldsError(f"{where}: '{key}' (a path) is missing")
        opts = {key.replace("-", "_"): _resolve(key.replace("-", "_"), v, root)
                for key, v in opts.items()}  # fmt: skip
        name = str(opts.pop("name", None) or Path(opts["out"]).name)
        where = f"{path}: capture {k} ({name})"
        if name in names:
            raise ClipFieldsError(f"{where}: another capture has this name (set 'name')")
        names.add(name)
        capture, out = opts.pop("capture"), opts.pop("out")
        argv = [capture, "-o", out]
        for key, v in opts.items():
            if key in NOT_OPTIONS or key not in known:
                raise ClipFieldsError(f"{where}: '{key}' is not an option of clipfields build")
            flag = "--" + key.replace("_", "-")
            argv += _value_args(flag, v, f"{where}: '{key}'", options)
        try:
            args = parser.parse_args(argv)
            _train.configs_from_args(args)
            _label.config_from_args(args)
        except ClipFieldsError as e:
            raise ClipFieldsError(f"{where}: {e}") from None
        jobs.append(Job(name, argv, capture, out))
    outs = [Path(j.out).resolve() for j in jobs]
    if len(set(outs)) < len(outs):
        raise ClipFieldsError(f"{path}: two captures have the same 'out' folder")
    return jobs


def build_one(name: str, argv: list[str]) -> dict:
    """Build one capture as ``clipfields build argv`` does (run in a Ray task): its row of the
    table, ``{"capture", "status": "ok" | "failed", "points", "steps", "seconds", "error",
    "warnings", "output"}`` (``output``: what the build printed; ``seconds``: wall time)."""
    t0 = time.perf_counter()
    row = {"capture": name, "status": "failed", "points": None, "steps": None, "seconds": None,
           "error": None, "warnings": [], "output": ""}  # fmt: skip
    buf = io.StringIO()
    try:
        with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(buf):
            warnings.simplefilter("default")
            res, tres = _build.build_and_train(build_parser().parse_args(argv), progress=False)
        row.update(status="ok", points=int(res.summary["points"]), steps=int(tres.step))
        row["warnings"] = [str(w.message) for w in caught]
    except ClipFieldsError as e:
        row["error"] = " ".join(str(e).split())
    except Exception as e:  # a bug or a broken install: reported in the row, others go on
        row["error"] = " ".join(f"{type(e).__name__}: {e}".split())
    row["seconds"] = round(time.perf_counter() - t0, 2)
    row["output"] = buf.getvalue()
    return row


def format_table(rows: list[dict]) -> str:
    """The summary table: capture, status, points, steps, seconds, error."""
    head = ("capture", "status", "points", "steps", "seconds", "error")
    cells = [head] + [
        tuple("" if r[k] is None else str(r[k]) for k in head) for r in rows
    ]  # fmt: skip
    width = [max(len(c[i]) for c in cells) for i in range(len(head) - 1)]
    lines = []
    for c in cells:
        lines.append("  ".join(c[i].ljust(width[i]) if i < 2 else c[i].rjust(width[i])
                               for i in range(len(head) - 1)) + "  " + c[-1])  # fmt: skip
    lines.insert(1, "-" * min(100, max(len(x) for x in lines)))
    return "\n".join(line.rstrip() for line in lines)


def _status_line(k: int, n: int, r: dict) -> str:
    if r["status"] == "ok":
        return (f"[{k}/{n}] {r['capture']}: ok, {r['points']} points, {r['steps']} steps, "
                f"{r['seconds']} s")  # fmt: skip
    return f"[{k}/{n}] {r['capture']}: FAILED after {r['seconds']} s: {r['error']}"


def run(args) -> int:
    from tqdm import tqdm

    from clipfields.dataset import RayConfig
    from clipfields.dataset._ray import connect, disconnect

    if args.parallel is not None and args.parallel < 1:
        raise ClipFieldsError(f"--parallel must be an integer >= 1, got {args.parallel}")
    if not args.num_cpus > 0 or not args.num_gpus >= 0:
        raise ClipFieldsError("--num-cpus must be > 0 and --num-gpus >= 0")
    jobs = read_manifest(args.manifest)
    parallel = args.parallel or max(1, min(len(jobs), (os.cpu_count() or 1) // args.num_cpus))
    rc = RayConfig(address=args.ray, workers=int(parallel), num_cpus=args.num_cpus,
                   num_gpus=args.num_gpus)  # fmt: skip
    rc.check()
    ray, started = connect(rc)
    rows: dict[int, dict] = {}
    try:
        where = "a local Ray cluster" if started and args.ray is None else "the Ray cluster"
        cpus = ray.cluster_resources().get("CPU", 0)
        print(f"building {len(jobs)} captures on {where} ({cpus:g} CPUs, {args.num_cpus:g} "
              f"each)", flush=True)  # fmt: skip
        task = ray.remote(num_cpus=args.num_cpus, num_gpus=args.num_gpus,
                          max_retries=1)(build_one)  # fmt: skip
        refs = {task.remote(j.name, j.argv): i for i, j in enumerate(jobs)}
        bar = tqdm(total=len(jobs), desc="captures", unit="capture", disable=None)
        pending = list(refs)
        while pending:
            (ref,), pending = ray.wait(pending, num_returns=1)
            i = refs[ref]
            try:
                r = ray.get(ref)
            except Exception as e:  # the task's worker died (past its retry)
                first = (str(e).strip().splitlines() or [type(e).__name__])[0]
                r = {"capture": jobs[i].name, "status": "failed", "points": None,
                     "steps": None, "seconds": None, "error": f"Ray: {first}"}  # fmt: skip
            rows[i] = r
            for w in r.get("warnings", []):
                tqdm.write(f"  {r['capture']}: warning: {w}", file=sys.stdout)
            tqdm.write(_status_line(len(rows), len(jobs), r), file=sys.stdout)
            bar.update(1)
        bar.close()
    finally:
        disconnect(ray, started)
    table = [rows[i] for i in range(len(jobs))]
    failed = sum(r["status"] != "ok" for r in table)
    print()
    print(format_table(table))
    print(
        f"{len(jobs) - failed} of {len(jobs)} captures built"
        + (f", {failed} failed" if failed else "")
    )
    return 1 if failed else 0
