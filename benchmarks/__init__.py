"""Benchmarks: each part is a module with ``run(quick) -> dict``; ``runner`` runs them all."""

from pathlib import Path


def save_figure(fig, path: str | Path) -> Path:
    """Lay out, write (PNG, creating the folder) and close a matplotlib figure; returns the path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
