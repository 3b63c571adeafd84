"""Issue 28, files and signals, in real processes: deeply nested JSON, a memory without a
regular ``memory.json``, a tampered memory, Ctrl-C/SIGTERM in a command's first instants, and
SIGTERM to ``export``. Each ends with exactly one ``error:`` / ``interrupted:`` line (the last
line of stderr), no traceback, exit 2 / 130 / 143, and no file left behind or written where
it should not be.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from relhelp import build_base, copy

from clipfields.files import sha256_file
from conftest import count, tree_hash

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
DEEP = "[" * 100_000 + "]" * 100_000


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "clipfields", *map(str, args)]


def _run(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(_cli(*args), env=ENV, capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip


def one_line(p: subprocess.CompletedProcess, prefix: str, code: int, *fragments) -> str:
    """The process ended with one ``prefix`` line, the last of stderr, exit ``code``, no
    traceback, and the line holds every fragment."""
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    assert p.returncode == code, (p.returncode, p.stderr[-3000:])
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith(prefix)]
    assert len(lines) == 1 and p.stderr.rstrip().splitlines()[-1] == lines[0], p.stderr[-3000:]
    assert all(f in lines[0] for f in fragments), (lines[0], fragments)
    return lines[0]


def refused(p, *fragments) -> str:
    return one_line(p, "error: ", 2, *fragments)


def resign(mem: Path, name: str) -> None:
    m = json.loads((mem / "memory.json").read_text())
    m["files"][name] = {"bytes": (mem / name).stat().st_size, "sha256": sha256_file(mem / name)}
    (mem / "memory.json").write_text(json.dumps(m))


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from clipfields.export import export_memory

    root = tmp_path_factory.mktemp("files28")
    b = build_base(root)
    export_memory(b["run"], root / "mem", progress=False)
    b["mem"] = root / "mem"
    return b


# --- JSON nested 100k deep ----------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("where, name", [("run", "config.json"), ("run", "state.json"),
                                         ("mem", "memory.json"), ("mem", "config.json")])  # fmt: skip
def test_deeply_nested_json_in_a_query_is_one_error(base, tmp_path, where, name):
    folder = copy(base[where], tmp_path / where)
    (folder / name).write_text(DEEP)
    if where == "mem" and name != "memory.json":
        resign(folder, name)  # past the checksum, to the parser
    before = tree_hash(folder)
    refused(_run("query", folder, "label 1"), str(folder / name), "nested 100000 deep")
    assert tree_hash(folder) == before
    count("issue 28: deep JSON cases")


@pytest.mark.slow
def test_deeply_nested_json_in_train_resume_and_export_is_one_error(base, tmp_path):
    run = copy(base["run"], tmp_path / "run")
    (run / "config.json").write_text(DEEP)
    refused(_run("train", "-o", run, "--resume", "--steps", "6"), str(run / "config.json"),
            "nested")  # fmt: skip
    refused(_run("export", run, "-o", tmp_path / "m1"), str(run / "config.json"), "nested")
    run = copy(base["run"], tmp_path / "run2")
    (run / "state.json").write_text(DEEP)
    refused(_run("export", run, "-o", tmp_path / "m2"), str(run / "state.json"), "nested")
    assert not (tmp_path / "m1").exists() and not (tmp_path / "m2").exists()
    # resume recovers a damaged state.json from the checkpoint it copies (issue 17's rule)
    p = _run("train", "-o", run, "--resume", "--steps", "6")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    json.loads((run / "state.json").read_text())
    count("issue 28: deep JSON cases", 4)


@pytest.mark.slow
def test_a_deep_dataset_meta_json_does_not_stop_a_query(base, tmp_path):
    """The dataset's ``meta.json`` only adds advice to a run's answers (its background class,
    why it has no visual head): a damaged one is passed over."""
    run = copy(base["run"], tmp_path / "run")
    ds = copy(base["ds"], tmp_path / "ds")
    (ds / "meta.json").write_text(DEEP)
    cfg = json.loads((run / "config.json").read_text())
    cfg["dataset"] = str(ds)
    cfg.pop("background", None)
    (run / "config.json").write_text(json.dumps(cfg))
    p = _run("query", run, "label 1", "--json")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    assert "best" in json.loads(p.stdout)


# --- a memory without a regular memory.json -----------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["deleted", "fifo"])
def test_a_memory_without_its_memory_json_is_refused_not_loaded_as_a_run(base, tmp_path, kind):
    mem = copy(base["mem"], tmp_path / "mem")
    (mem / "memory.json").unlink()
    if kind == "fifo":
        os.mkfifo(mem / "memory.json")
    before = tree_hash(mem)
    p = _run("query", mem, "label 1", timeout=120)  # a FIFO opened for reading would block
    refused(p, str(mem / "memory.json"), "missing" if kind == "deleted" else "not a regular")
    assert not (mem / "cache").exists() and tree_hash(mem) == before
    count("issue 28: memory.json cases")


# --- tampered memories --------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["memory.json", "config.json", "model.safetensors",
                                  "scene.safetensors", "features.safetensors"])  # fmt: skip
def test_a_byte_flipped_in_a_memory_is_refused_by_query(base, tmp_path, name):
    mem = copy(base["mem"], tmp_path / "mem")
    data = bytearray((mem / name).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (mem / name).write_bytes(bytes(data))
    p = _run("query", mem, "label 1")
    assert not p.stdout.strip(), p.stdout  # never answered
    refused(p, str(mem / name))
    count("issue 28: tampered memory files")


# --- signals from the first instant -------------------------------------------------------------


def _package_import_s() -> float:
    """Seconds a process takes to import ``clipfields`` (the package, numpy included) here,
    now: the part of a start before ``clipfields.cli`` can handle a signal."""
    t = time.monotonic()
    subprocess.run([sys.executable, "-c", "import clipfields.cli"], env=ENV, check=True)
    return time.monotonic() - t


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_the_work_turns_into_another_error_is_one_line(monkeypatch, capsys, sig):
    """A signal that lands inside a C extension's initialisation comes out of the import as an
    ImportError (onnxruntime's "initialization failed", on a CI run whose SIGTERM landed while
    `clipfields query` first loaded the text encoder): still one ``interrupted:`` line and
    128 + its number. An error with no signal behind it is not one."""
    import clipfields.commands.goto as goto
    from clipfields.cli import main

    def interrupted_import(args):
        try:
            os.kill(os.getpid(), sig)  # the handler raises at the next bytecode
            time.sleep(10)
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None
        return 0

    monkeypatch.setattr(goto, "run", interrupted_import)
    assert main(["goto", "RUN", "a chair"]) == 128 + sig
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"interrupted: {signal.Signals(sig).name}"], err

    def broken(args):
        raise ImportError("a module that is not there")

    monkeypatch.setattr(goto, "run", broken)
    with pytest.raises(ImportError):
        main(["goto", "RUN", "a chair"])


@pytest.mark.slow
@pytest.mark.serial  # the signal lands at a time measured from an import
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_a_command_starts_is_one_line(base, sig):
    """Ctrl-C or SIGTERM while ``clipfields query`` imports its modules (seconds, before any
    work): one ``interrupted:`` line, exit 130 / 143. The signals land from just after the
    package's own import (``import clipfields``: numpy; it runs before any code of the CLI,
    so a signal during it is Python's default) to the end of the start."""
    t0 = _package_import_s()
    for extra in (0.05, 0.2, 0.5, 1.0):
        proc = subprocess.Popen(_cli("query", base["mem"], "label 1"), env=ENV, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
        time.sleep(t0 + extra)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=300)
        p = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
        answered = "top-k points:" in out and not err.strip()
        if p.returncode == 0 or (answered and p.returncode == -sig):
            # it had answered (a fast machine), or the signal came as it exited after the
            # whole answer (the CLI's handler already gone: the default action, no output)
            count("issue 28: start-up signals landing after the answer")
            continue
        one_line(p, "interrupted: ", 128 + sig, signal.Signals(sig).name)
        count("issue 28: start-up signals")


ROOT = Path(__file__).resolve().parents[2]  # the repository: benchmarks/ and experiments/
SCRIPTS = {
    "runner": ["-m", "benchmarks.runner", "--quick", "--only", "ingest", "-o"],
    "experiments": ["-m", "experiments", "fewshot", "--quick", "-o"],
}


@pytest.mark.slow  # (not serial: wherever a signal lands, one line is what is asserted)
@pytest.mark.parametrize("script", sorted(SCRIPTS))
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_while_a_script_starts_is_one_line(tmp_path, script, sig):
    """The same for ``python -m benchmarks.runner`` and ``python -m experiments``, whose imports
    (torch, the library) run before :func:`clipfields.cli.run_script`: one ``interrupted:``
    line, exit 130 / 143, no traceback and no temp file in the output folder, whether the signal
    lands among the imports or in the work after them."""
    t0 = _package_import_s()
    for k, extra in enumerate((0.05, 1.0, 3.0)):
        out = tmp_path / f"out{k}"
        proc = subprocess.Popen([sys.executable, *SCRIPTS[script], str(out)], cwd=ROOT,
                                env=ENV, text=True, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)  # fmt: skip
        time.sleep(t0 + extra)
        proc.send_signal(sig)
        stdout, err = proc.communicate(timeout=300)
        p = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, err)
        one_line(p, "interrupted: ", 128 + sig, signal.Signals(sig).name)
        left = [f for f in out.rglob("*") if ".tmp" in f.name] if out.exists() else []
        assert not left, left
        count("issue 28: start-up signals (scripts)")


# --- SIGTERM to export --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def big_run(tmp_path_factory):
    """A run whose weights take a while to export (a 2**18-entry table: 8 MB in float32), so
    a signal lands while the memory's temp folder is being written."""
    import torch

    from clipfields.dataset import save_dataset
    from clipfields.field import FieldConfig, HashGridConfig
    from clipfields.train import train
    from test_train import _cfg, synthetic_dataset

    root = tmp_path_factory.mktemp("export28")
    d = synthetic_dataset(n=1500, text_dim=384)
    d.meta["text_encoder"] = {"name": "minilm", "dim": 384}
    save_dataset(d, root / "ds")
    grid = HashGridConfig(levels=8, features=2, log2_table_size=18, base_resolution=4)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(root / "ds", root / "run", _cfg(steps=2, checkpoint_every=0),
              FieldConfig(grid=grid, hidden=32, backend="torch"), progress=False)  # fmt: skip
        import clipfields

        clipfields.load(root / "run", progress=False)  # the feature cache
    finally:
        torch.set_num_threads(n)
    return root / "run"


def _temps(folder: Path) -> list[Path]:
    return [p for p in folder.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_mid_export_leaves_no_temp_folder(big_run, tmp_path, sig):
    out = tmp_path / "mem"
    run_before = tree_hash(big_run)
    proc = subprocess.Popen(_cli("export", big_run, "-o", out), env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    t_end = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < t_end and not _temps(tmp_path):
        time.sleep(0.001)
    seen = bool(_temps(tmp_path))
    proc.send_signal(sig)
    out_s, err = proc.communicate(timeout=300)
    p = subprocess.CompletedProcess(proc.args, proc.returncode, out_s, err)
    assert seen, ("the export finished before its temp folder was seen", p.stderr[-2000:])
    if p.returncode == 0 or p.returncode == -sig:  # it had finished (during exit)
        assert (out / "memory.json").is_file()
        count("issue 28: export signals landing after the export")
    else:
        line = one_line(p, "interrupted: ", 128 + sig, signal.Signals(sig).name,
                        "resume with: clipfields export")  # fmt: skip
        assert f"nothing was written to {out}" in line or "written whole" in line, line
        count("issue 28: export signals mid-export")
    assert _temps(tmp_path) == [], _temps(tmp_path)
    assert tree_hash(big_run) == run_before
    shutil.rmtree(out, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["config.json", "state.json", "model.safetensors",
                                  "optimizer.safetensors", "scene.safetensors", "cache"])  # fmt: skip
def test_a_byte_flipped_in_a_run_is_refused_or_changes_nothing(base, tmp_path, name):
    """A changed byte in each file of a run folder: refused by ``query`` (one error line naming
    the file, no answer), or, for a file that does not decide the answer (the optimizer's
    state; the feature cache, derived from verified weights and computed again), the answer of
    the untampered run."""
    run = copy(base["run"], tmp_path / "run")
    ref = _run("query", base["run"], "label 1", "--json")
    assert ref.returncode == 0, ref.stderr[-2000:]
    path = run / name if name != "cache" else next((run / "cache").glob("points-*.safetensors"))
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    p = _run("query", run, "label 1", "--json")
    if name in ("optimizer.safetensors", "cache"):
        assert p.returncode == 0, p.stderr[-2000:]
        if name == "cache":  # computed again: as a copy without its cache computes it
            fresh = copy(base["run"], tmp_path / "fresh")
            shutil.rmtree(fresh / "cache")
            ref = _run("query", fresh, "label 1", "--json")
            assert ref.returncode == 0 and path.read_bytes() != bytes(data), ref.stderr[-2000:]
        assert json.loads(p.stdout) == json.loads(ref.stdout)
    else:
        assert not p.stdout.strip(), p.stdout  # never answered
        refused(p, str(path))
    count("issue 28: tampered run files")
