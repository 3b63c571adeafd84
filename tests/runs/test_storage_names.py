"""Only :mod:`clipfields.runs` spells the run, memory and dataset file names: every other module
of the package uses its constants and folder objects (issue 26). The scan reads string
literals (f-string pieces included) and skips docstrings and comments."""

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
)
#: (module, literal): files of other folders that share a name, with the reason.
ALLOWED = {
    ("encoders.py", "model.safetensors"): "a sentence-transformers model folder's weights",
    ("onnx_text.py", "config.json"): "a sentence-transformers model's pooling config",
    ("onnx_text.py", "meta.json"): "the ONNX text-model cache's own record",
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
