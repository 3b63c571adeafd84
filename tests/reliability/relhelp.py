"""Builders for the reliability suite: a small capture, LabelMe folder, dataset and run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

SMALL_GRID_ARGS = ["--grid-levels", "4", "--grid-log2-table-size", "10", "--grid-features", "2",
                   "--grid-base-resolution", "4", "--hidden", "32"]  # fmt: skip
POLY = [[23, 15], [39, 15], [39, 32], [23, 32]]  # inside the synthetic box


def labelme_folder(root: Path, frames=(1, 3), label="box", poly=POLY) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for i in frames:
        (root / f"frame-{i:06d}.json").write_text(json.dumps({
            "imageWidth": 64, "imageHeight": 48,
            "shapes": [{"label": label, "points": poly, "shape_type": "polygon"}],
        }))  # fmt: skip
    return root


def build_base(root: Path) -> dict[str, Path]:
    """The healthy inputs every case starts from (copied, then broken, per case)."""
    import torch

    from clipfields.dataset import save_dataset
    from clipfields.train import train
    from labels.synth import write_capture
    from test_train import SMALL_FIELD, _cfg, synthetic_dataset

    cap = write_capture(root / "cap", n=5)
    lm = labelme_folder(root / "lm")
    ds = root / "ds"
    d = synthetic_dataset(n=1500, text_dim=384)  # queries embed text with MiniLM (384-d)
    d.meta["text_encoder"] = {"name": "minilm", "dim": 384}
    save_dataset(d, ds)
    run = root / "run"
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(ds, run, _cfg(steps=4, checkpoint_every=2), SMALL_FIELD, progress=False)
        import clipfields

        clipfields.load(run, progress=False)  # the feature cache: later loads only read it
    finally:
        torch.set_num_threads(n)
    return {"cap": cap, "lm": lm, "ds": ds, "run": run}


def copy(src: Path, dst: Path) -> Path:
    if src.is_dir():
        shutil.copytree(src, dst)
    else:
        shutil.copyfile(src, dst)
    return dst


def truncate(p: Path, keep: float = 0.5) -> None:
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * keep)])


def edit_json(p: Path, fn) -> None:
    d = json.loads(p.read_text())
    fn(d)
    p.write_text(json.dumps(d))


def nan_matrix(p: Path, value=np.nan, at=(0, 0)) -> None:
    m = np.loadtxt(p)
    m[at] = value
    np.savetxt(p, m)
