"""Shared fixtures. Real data comes from $CLIPFIELDS_DATA or ../shared/data; when it is missing
the tests that need it fail with a message saying where it was looked for (never skip)."""

from __future__ import annotations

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
def bench_quick(tmp_path_factory):
    """``clipfields bench --quick -o DIR``, run once for the tests that read its output
    (``tests/bench``: the runner's smoke test, the accuracy part's checks):
    ``(exit code, DIR, stdout)``."""
    import contextlib
    import io

    from clipfields.cli import main

    out = tmp_path_factory.mktemp("bench-quick")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["bench", "--quick", "-o", str(out)])
    return rc, out, buf.getvalue()


def pytest_terminal_summary(terminalreporter):
    """Which branch the CPU-dependent tests took on this machine: bf16 kernels run, or their
    clear refusal asserted instead (never skipped). Printed even under ``-q``."""
    from clipfields import cpu

    info = cpu.cpu_info()
    how = "run" if info.bf16 else "refused clearly (the tests assert the refusal)"
    terminalreporter.write_line(f"cpu: {info.model} [{' '.join(info.isa)}]; bf16 kernels: {how}")
