"""Safety (issue 9): nothing in the package can unpickle (only safetensors and JSON are loaded
from a run, dataset or request), and the server serves no file outside its static folder."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import clipfields
from conftest import count

PACKAGE = Path(clipfields.__file__).parent
SOURCES = sorted(PACKAGE.rglob("*.py"))


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _dotted(node) -> str:
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    if isinstance(node, ast.Name):
        return node.id
    return "?"


def pickle_uses(tree: ast.AST) -> list[tuple[int, str]]:
    """Calls and imports that can unpickle: any ``pickle``/``dill``/``joblib``/``shelve``
    import, ``torch.load`` without ``weights_only=True``, ``np.load(..., allow_pickle=True)``,
    ``pandas.read_pickle``, ``numpy.lib.format.read_array(allow_pickle=True)``."""
    found = []
    banned_modules = {"pickle", "cPickle", "_pickle", "dill", "joblib", "shelve", "cloudpickle"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module]
            for n in names:
                if n and n.split(".")[0] in banned_modules:
                    found.append((node.lineno, f"import {n}"))
        if not isinstance(node, ast.Call):
            continue
        name = _dotted(node.func)
        last = name.rsplit(".", 1)[-1]
        if name.endswith("torch.load") or name.endswith("torch.jit.load"):
            wo = _kw(node, "weights_only")
            if not (isinstance(wo, ast.Constant) and wo.value is True):
                found.append((node.lineno, f"{name} without weights_only=True"))
        if last in ("load", "read_array") and name.split(".")[0] in ("np", "numpy", "format"):
            ap = _kw(node, "allow_pickle")
            if ap is not None and not (isinstance(ap, ast.Constant) and ap.value is False):
                found.append((node.lineno, f"{name}(allow_pickle=...)"))
        if last in ("read_pickle", "loads") and name.split(".")[0] in ("pd", "pandas", "pickle"):
            found.append((node.lineno, name))
    return found


def test_the_scanner_finds_what_it_should():
    bad = """
import pickle
from dill import loads
import torch, numpy as np
torch.load("x")
torch.load("x", weights_only=False)
np.load("x", allow_pickle=True)
numpy.load("x", allow_pickle=flag)
pd.read_pickle("x")
"""
    good = """
torch.load("x", weights_only=True)
np.load("x")
np.load("x", allow_pickle=False)
json.load(f)
"""
    assert len(pickle_uses(ast.parse(bad))) == 7
    assert pickle_uses(ast.parse(good)) == []


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_pickle_in_the_package(path):
    found = pickle_uses(ast.parse(path.read_text(), filename=str(path)))
    assert not found, [f"{path}:{ln}: {what}" for ln, what in found]
    count("package files scanned for pickle")


# --- the server's file serving -----------------------------------------------------------------


@pytest.fixture(scope="module")
def client():
    from test_server import _client, fast_memory

    return _client(fast_memory())


SEGMENTS = st.sampled_from(["..", "%2e%2e", "%2E%2E", ".", "%2f", "%5c", "\\\\", "", "etc",
                            "passwd", "server.py", "__init__.py", "%00", "..%2f", "....//",
                            "viewer.js", "static", "~", "%252e%252e"])  # fmt: skip


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(parts=st.lists(SEGMENTS, min_size=1, max_size=6))
def test_static_paths_never_escape(client, parts):
    """Any path under /viewer/static/ is either a file of the static folder (served as it is)
    or a 404; nothing from the package, the run or the system is ever returned."""
    static = PACKAGE / "viewer" / "static"
    allowed = {p.read_bytes() for p in static.rglob("*") if p.is_file()}
    path = "/viewer/static/" + "/".join(parts)
    r = client.get(path)
    count("fuzzed static paths")
    assert r.status_code < 500, path
    if r.status_code == 200:
        assert r.content in allowed, path
