"""A memory changed under a running ``clipfields serve`` process (issue 28): another run
exported onto it (``export --overwrite``: a new folder swapped in), or another memory's files
copied over it (``cp B/* A/``: files rewritten in place, which gave SIGBUS). The server must
notice, refuse with a clear 503 while it loads the folder again, and then answer from the
new memory whole: every 200 equals a fresh load of the old or of the new memory, never a mix.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from relhelp import build_base
from test_rel_server import AUTH, TOKEN

import clipfields
from benchmarks.server_load import ServerProcess

pytestmark = pytest.mark.slow

TEXTS = ["chair", "lamp"]


def _cli(*args):
    p = subprocess.run([sys.executable, "-m", "clipfields", *map(str, args)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]


def _points(answer: dict) -> np.ndarray:
    return np.array([answer["best"], *[p["xyz"] for p in answer["top_k"]]], dtype=np.float64)


@pytest.fixture(scope="module")
def memories(demo_run_dir, tmp_path_factory):
    """Two exported memories of two different runs (the demo room, the small synthetic
    run), the second's run folder, and each memory's answers to :data:`TEXTS` from a fresh
    load."""
    root = tmp_path_factory.mktemp("served")
    other_run = build_base(root / "base")["run"]
    a, b = root / "a", root / "b"
    _cli("export", demo_run_dir, "-o", a)
    _cli("export", other_run, "-o", b)
    want = {}
    for name, path in (("old", a), ("new", b)):
        m = clipfields.load(path, progress=False)
        want[name] = {t: _points(m.query(t, top_k=5).to_json()) for t in TEXTS}
    for t in TEXTS:  # the two are told apart
        assert not np.allclose(want["old"][t][0], want["new"][t][0], atol=1e-3)
    return a, b, other_run, want


def _which(answer: dict, text: str, want: dict) -> str:
    pts = _points(answer)
    for name in ("old", "new"):
        if pts.shape == want[name][text].shape and np.allclose(pts, want[name][text], atol=1e-4):
            return name
    return "a mix"


def _watch(srv, want, limit_s: float = 120) -> list[str]:
    """Query until the new memory answers (or ``limit_s``): what each answer was."""
    seen = []
    t_end = time.monotonic() + limit_s
    with httpx.Client(base_url=srv.url, headers=AUTH, timeout=60) as c:
        while time.monotonic() < t_end:
            assert srv.proc.poll() is None, (srv.proc.returncode, "".join(srv.stderr_lines[-30:]))
            for text in TEXTS:
                r = c.post("query", json={"text": text, "top_k": 5})
                if r.status_code == 503:
                    assert "changed on disk" in r.json()["detail"], r.text
                    assert r.headers["retry-after"]
                    seen.append("503")
                else:
                    assert r.status_code == 200, r.text
                    seen.append(_which(r.json(), text, want))
            if seen[-len(TEXTS) :] == ["new"] * len(TEXTS):
                return seen
            time.sleep(0.1)
    return seen


def _serve(path):
    return ServerProcess(path, extra_args=["--token", TOKEN, "--workers", "2"],
                         env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})  # fmt: skip


@pytest.mark.parametrize("how", ["export --overwrite", "cp into the folder"])
def test_a_memory_changed_under_the_server_is_reloaded_whole(memories, tmp_path, how):
    a, b, other_run, want = memories
    served = tmp_path / "served"
    shutil.copytree(a, served)
    with _serve(served) as srv:
        import httpx

        r = httpx.post(srv.url + "query", json={"text": "chair", "top_k": 5}, headers=AUTH)
        assert _which(r.json(), "chair", want) == "old"
        if how == "export --overwrite":
            _cli("export", other_run, "-o", served, "--overwrite")
        else:  # the new files' bytes written into the old files, as cp does
            subprocess.run(f"cp {b}/* {served}/", shell=True, check=True)
        seen = _watch(srv, want)
        alive = srv.proc.poll()
    print(f"\n{how}: answers after the change: {seen}")
    assert alive is None, alive  # not killed (SIGBUS is -7)
    if "503" in seen:  # once refused, the old memory never answers again
        assert "old" not in seen[seen.index("503") :], seen
    assert "a mix" not in seen, seen
    assert seen[-len(TEXTS) :] == ["new"] * len(TEXTS), seen
    tracebacks = [ln for ln in srv.stderr_lines if "Traceback" in ln]
    assert not tracebacks, "".join(srv.stderr_lines[-40:])
