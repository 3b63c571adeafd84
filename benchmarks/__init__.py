"""The benchmarks of clipfields, beside the package (not installed with it): each part is a
module with ``run(quick) -> dict``; :mod:`benchmarks.runner` runs them all.

Run from the repository root: ``python -m benchmarks.runner [--quick] [--only PART]``, or one
part alone, ``python -m benchmarks.PART`` (``room``, ``quality``, ``apartment``, ...). They use
the library as a user would (``clipfields``' public modules); nothing in ``clipfields`` imports
them (an import-linter contract in ``pyproject.toml``).
"""

from __future__ import annotations

import os
from pathlib import Path

from clipfields.cli import exit_on_signals_while_starting

# `python -m benchmarks.runner` runs this first: a signal while the runner imports torch and the
# library is one `interrupted:` line (clipfields.cli.run_script takes over when the work starts)
exit_on_signals_while_starting("benchmarks.runner")

#: The folder that holds this package (the repository root): what a child interpreter needs on
#: its path to import ``benchmarks``, whatever its working directory.
ROOT = Path(__file__).resolve().parent.parent

#: Set to ``"1"`` in a ``--quick`` part's environment by :mod:`benchmarks.runner`: the stages a
#: part runs each in a fresh interpreter (:func:`benchmarks.room.run_child`,
#: :func:`benchmarks.dataset.build_in_child`), so that each peak RSS is its own, run in the
#: part's process instead. A quick run checks the plumbing and its numbers mean nothing; the
#: ~2.5 s an interpreter takes to import torch and clipfields was most of its time (15 stages
#: in ``room`` alone). Peak RSS figures are then the part's high-water mark so far.
INLINE_ENV = "CLIPFIELDS_BENCH_INLINE"


def inline_stages() -> bool:
    """Whether stages run in this process (:data:`INLINE_ENV`)."""
    return os.environ.get(INLINE_ENV) == "1"


def eval_stage(expr: str, modules: tuple[str, ...]):
    """Evaluate a stage's call ``expr`` (a Python expression over the ``benchmarks`` modules
    ``modules``) in this process, its value through JSON as a child's comes back."""
    import importlib
    import json

    ns = {m: importlib.import_module(f"benchmarks.{m}") for m in modules}
    return json.loads(json.dumps(eval(expr, ns), default=float))  # noqa: S307 (our own calls)


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a child interpreter that imports ``benchmarks`` (a part run apart, so
    its peak RSS is its own): this one's, with :data:`ROOT` first on ``PYTHONPATH``, and
    ``extra`` on top."""
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), *([path] if path else [])]),
            **extra}  # fmt: skip


def save_figure(fig, path: str | Path) -> Path:
    """Lay out, write (PNG, creating the folder) and close a matplotlib figure; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
