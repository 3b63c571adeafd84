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

#: The folder that holds this package (the repository root): what a child interpreter needs on
#: its path to import ``benchmarks``, whatever its working directory.
ROOT = Path(__file__).resolve().parent.parent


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
