"""Only :mod:`clipfields.runs` spells the run, memory and dataset file names: every other module
of the package uses its constants and folder objects (issue 26). The scan reads string
literals (f-string pieces included) and skips docstrings and comments. The folder names
(``cache``, ``dataset``, ``updates`` and an update's ``frames``, ``new``, ``dataset``,
``dataset.partial``, ``run``) are common words, so for them the scan looks at paths: a literal
joined onto a path (``p / "new"``, ``p.joinpath("run")``, ``os.path.join(p, "updates")``) or
one holding ``updates/``, ``dataset.partial``."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

import clipfields
from clipfields.runs import _folders as names

PACKAGE = Path(clipfields.__file__).resolve().parent
FILE_NAMES = (
    names.MODEL_FILE, names.OPTIM_FILE, names.STATE_FILE, names.CONFIG_FILE, names.SCENE_FILE,
    names.MEMORY_FILE, names.FEATURES_FILE, names.META_FILE, names.PROGRESS_FILE,
    names.EMBEDDINGS_FILE,
)  # fmt: skip
#: The names themselves, and the numbered or keyed files' patterns (``points/shard-00001``,
#: ``parts/views-``, ``cache/points-<key>``): a piece like ``points-`` or ``shard-`` that is
#: not part of a longer word (``--max-points-per-frame``, ``apc-shelf-scene-0000``).
PATTERN = re.compile(
    "|".join(re.escape(n) for n in FILE_NAMES)
    + r"|(?<![\w-])(?:points|shard|scene|views)-"
    + r"|\b(?:points|parts)/(?:shard|scene|views)"
    + rf"|{re.escape(names.UPDATE_PARTIAL_DIR)}|\b{re.escape(names.UPDATES_DIR)}/"
)
#: Folder names inside a run (its cache, its dataset, its updates and what an update holds).
FOLDER_NAMES = frozenset({
    names.CACHE_DIR, names.DATASET_DIR, names.UPDATES_DIR, names.UPDATE_FRAMES_DIR,
    names.UPDATE_NEW_DIR, names.UPDATE_DATASET_DIR, names.UPDATE_PARTIAL_DIR,
    names.UPDATE_RUN_DIR, names.POINTS_DIR, names.PARTS_DIR,
})  # fmt: skip
#: (module, literal): files of other folders that share a name, with the reason.
ALLOWED = {
    ("encoders.py", "model.safetensors"): "a sentence-transformers model folder's weights",
    ("onnx_text.py", "config.json"): "a sentence-transformers model's pooling config",
    ("onnx_text.py", "meta.json"): "the ONNX text-model cache's own record",
}
_WORK = "its own work folder: a dataset and a run side by side, not a run's insides"
#: (module, folder name) joined onto a path outside a run folder, with the reason. A module
#: that is gone (moved out of the package) takes its entries with it.
ALLOWED_JOINS = {
    ("demo.py", "dataset"): "the demo's output folder: " + _WORK,
    ("demo.py", "run"): "the demo's output folder: " + _WORK,
    ("eval/queries/_tune.py", "dataset"): _WORK,
    ("eval/queries/_cli.py", "dataset"): _WORK,
    ("eval/queries/_cli.py", "run"): _WORK,
    ("bench/accuracy.py", "dataset"): _WORK,
    ("bench/server_load.py", "run"): _WORK,
}


def _docstrings(tree: ast.AST) -> set[int]:
    kinds = (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)
    return {
        id(n.body[0].value)
        for n in ast.walk(tree)
        if isinstance(n, kinds)
        and n.body
        and isinstance(n.body[0], ast.Expr)
        and isinstance(n.body[0].value, ast.Constant)
    }


def find_names(source: str) -> list[tuple[int, str]]:
    """``(line, name)`` of every run/memory/dataset file name spelled in ``source``'s string
    literals (not its docstrings or comments)."""
    tree = ast.parse(source)
    skip = _docstrings(tree)
    found = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in skip:
            found.update((n.lineno, m.group(0)) for m in PATTERN.finditer(n.value))
    return sorted(found)


def _folder(node) -> str | None:
    """The run folder name a literal joined onto a path spells (its first path piece)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        first = node.value.split("/")[0]
        return first if first in FOLDER_NAMES else None
    return None


def find_folder_joins(source: str) -> list[tuple[int, str]]:
    """``(line, name)`` of every run folder name (:data:`FOLDER_NAMES`) joined onto a path in
    ``source``: ``p / "name"``, ``"name" / p``, ``p.joinpath("name")``, ``os.path.join(p,
    "name")``, ``Path(p, "name")``."""
    found = set()
    for n in ast.walk(ast.parse(source)):
        parts = []
        if isinstance(n, ast.BinOp) and isinstance(n.op, ast.Div):
            parts = [n.left, n.right]
        elif isinstance(n, ast.Call):
            f = n.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if name in ("joinpath", "join", "Path", "PurePath"):
                parts = n.args[1:] if name in ("join", "Path", "PurePath") else n.args
        found.update((n.lineno, x) for x in map(_folder, parts) if x)
    return sorted(found)


@pytest.mark.parametrize(
    "code, hits",
    [
        ('p = run / "model.safetensors"', ["model.safetensors"]),
        ('x = f"{run}/state.json"', ["state.json"]),
        ('rel = f"parts/views-{k:05d}.safetensors"', ["parts/views"]),
        ('g = d.glob("points-*.safetensors")', ["points-"]),
        ('m = "no meta.json here"', ["meta.json"]),
        ('"""Reads config.json and model.safetensors."""\n# state.json\nx = 1', []),
        ('def f():\n    """The scene.safetensors."""\n    return "--max-points-per-frame"', []),
        ('s = " points/s"; t = "apc-shelf-scene-0000"; u = MODEL_FILE', []),
    ],
)
def test_the_scan_finds_spelled_names_and_only_them(code, hits):
    assert [h for _, h in find_names(code)] == sorted(hits)


@pytest.mark.parametrize(
    "code, hits",
    [
        ('p = run / "updates" / "001" / "new"', ["new", "updates"]),
        ('p = work.joinpath("dataset.partial")', ["dataset.partial"]),
        ('p = os.path.join(run, "cache")', ["cache"]),
        ('p = Path(run, "run/model")', ["run"]),
        ('x = cfg["dataset"]; y = "new capture"; z = a / b; w = "-".join(["new", "run"])', []),
    ],
)
def test_the_folder_scan_finds_joined_names_and_only_them(code, hits):
    assert [h for _, h in find_folder_joins(code)] == sorted(hits)


def test_no_module_outside_runs_joins_a_run_folder_name():
    bad, seen = [], set()
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] == "runs":
            continue
        for line, name in find_folder_joins(path.read_text()):
            if (rel.as_posix(), name) in ALLOWED_JOINS:
                seen.add((rel.as_posix(), name))
            else:
                bad.append(f"src/clipfields/{rel.as_posix()}:{line}: {name!r}")
    assert not bad, "run folder names joined outside clipfields.runs (use RunFolder, " + (
        "UpdateFolder):\n" + "\n".join(bad)
    )
    stale = {k for k in set(ALLOWED_JOINS) - seen if (PACKAGE / k[0]).is_file()}
    assert not stale, f"stale allowlist entries: {stale}"


def test_no_module_outside_runs_spells_a_storage_file_name():
    bad, allowed_seen = [], set()
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if rel.parts[0] == "runs":
            continue
        for line, name in find_names(path.read_text()):
            if (rel.as_posix(), name) in ALLOWED:
                allowed_seen.add((rel.as_posix(), name))
            else:
                bad.append(f"src/clipfields/{rel.as_posix()}:{line}: {name!r}")
    assert not bad, "file names spelled outside clipfields.runs (use its constants):\n" + "\n".join(
        bad
    )
    assert allowed_seen == set(ALLOWED), f"stale allowlist entries: {set(ALLOWED) - allowed_seen}"
