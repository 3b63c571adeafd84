"""Shared fixtures. Real data comes from $CLIPFIELDS_DATA or ../shared/data; when it is missing
the tests that need it fail with a message saying where it was looked for (never skip)."""

from __future__ import annotations

import os

import pytest

from clipfields.errors import ClipFieldsError
from clipfields.paths import sample_scene


def _scene(name):
    try:
        return sample_scene(name)
    except ClipFieldsError as e:
        pytest.fail(f"real test data missing: {e}", pytrace=False)


@pytest.fixture(scope="session")
def kitchen_path():
    """The 1000-frame 7-Scenes RedKitchen capture."""
    return _scene("7scenes-redkitchen")


@pytest.fixture(scope="session")
def apc_path():
    """The 15-frame APC shelf scene with ground-truth masks and FCN maps."""
    return _scene("apc-shelf-scene-0000")


@pytest.fixture(scope="session")
def demo_run_dir(tmp_path_factory):
    """The small real run the server, viewer and fuzz tests share
    (:func:`benchmarks.server_load.ensure_demo_run`, 100 steps): built once per session,
    for all pytest-xdist workers together (under a lock at the session's root), or once for
    both of ``make test``'s sessions (in ``$CLIPFIELDS_TEST_SHARED``, a folder it makes)."""
    import fcntl
    from pathlib import Path

    from benchmarks.server_load import ensure_demo_run

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("CLIPFIELDS_TEST_SHARED"):
        root = Path(os.environ["CLIPFIELDS_TEST_SHARED"])
    elif os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's, shared by its workers
    with open(root / "clipfields-demo-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        return ensure_demo_run(root / "clipfields-demo-run", steps=100)


@pytest.fixture(scope="session")
def room_first_run(tmp_path_factory):
    """The two-capture room and a run of its first capture (:func:`scenes.room.first_run`):
    ``(root, layout before, layout after)``; built once per session for all pytest-xdist
    workers together (under a lock at the session's root), shared by ``test_update.py`` and
    ``test_server_observe.py``, which update copies of ``root/run``."""
    import fcntl

    from scenes.room import first_run

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's, shared by its workers
    with open(root / "clipfields-room-run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        a, b = first_run(root / "clipfields-room-run")
    return root / "clipfields-room-run", a, b


@pytest.fixture(scope="session")
def bench_quick(tmp_path_factory):
    """``python -m benchmarks.runner --quick -o DIR``, run once for the tests that read its
    output (``tests/bench``: the runner's smoke test, the accuracy part's checks):
    ``(exit code, DIR, stdout)``."""
    import contextlib
    import io

    from benchmarks.runner import main

    out = tmp_path_factory.mktemp("bench-quick")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["--quick", "-o", str(out)])
    return rc, out, buf.getvalue()


@pytest.fixture(scope="session")
def bench_quick_result(bench_quick):
    """``bench.json`` of the shared ``benchmarks.runner --quick`` run: ``{"limits", "parts":
    {part: result}, ...}`` (the parts' tests read their quick results here instead of running
    them again)."""
    import json

    rc, out, stdout = bench_quick
    assert rc == 0, stdout[-3000:]
    return json.loads((out / "bench.json").read_text())


def pytest_terminal_summary(terminalreporter):
    """Which branch the CPU-dependent tests took on this machine: bf16 kernels run, or their
    clear refusal asserted instead (never skipped). Printed even under ``-q``."""
    from clipfields import cpu

    info = cpu.cpu_info()
    how = "run" if info.bf16 else "refused clearly (the tests assert the refusal)"
    terminalreporter.write_line(f"cpu: {info.model} [{' '.join(info.isa)}]; bf16 kernels: {how}")


# --- running in parallel (`make test`: pytest-xdist, -n auto --dist loadgroup --no-loadscope-reorder)

# Modules whose tests, in a serial run on 2 cores, take minutes: they are handed out first so the
# workers do not end on them one after the other. Order only; nothing is skipped or selected.
LONG_FIRST = (
    "tests/bench/",  # the shared `benchmarks.runner --quick` run
    # the shared two-capture room's group (~200 s on one worker), which came near the end
    "tests/test_update.py",
    "tests/test_server_observe.py",
    "tests/reliability/test_rel_signals.py",
    "tests/test_fusion.py",
    "tests/eval/",
    "tests/reliability/test_rel_server.py",
    "tests/test_room_scale.py",
    "tests/test_train",
    "tests/test_ray.py",
    "tests/test_onnx_text.py",
    "tests/reliability/",
    "tests/test_server",
    "tests/test_cli_build_many.py",
    "tests/test_viewer_browser.py",
)


def _rank(nodeid: str) -> int:
    return next((i for i, p in enumerate(LONG_FIRST) if nodeid.startswith(p)), len(LONG_FIRST))


def pytest_configure(config):
    """Under pytest-xdist each worker gets its share of the cores (torch's threads, and
    ``OMP_NUM_THREADS`` for the commands the tests start), so two workers on two cores do not
    fight over them."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        share = str(max(1, (os.cpu_count() or 1) // int(workers)))
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, share)
        import torch

        torch.set_num_threads(int(share))


def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup`` a module's tests stay on one worker (its module fixtures are
    built once), and the tests that read the shared ``bench_quick`` run share one worker with
    it, as do those of the shared two-capture room (``room_first_run``: a worker of their own
    waited ~30 s on its lock); long modules go first (a stable sort: the order within a module is kept)."""
    for item in items:
        group = item.nodeid.split("::")[0]
        fixtures = set(getattr(item, "fixturenames", ()))
        if {"bench_quick", "bench_quick_result"} & fixtures:
            group = "bench_quick"
        elif "room_first_run" in fixtures:  # one worker builds it; no other waits on its lock
            group = "room_first_run"
        item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda it: _rank(it.nodeid))
