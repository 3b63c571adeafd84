"""`clipfields build` = label + train, on the real APC scene with a small field."""

import json
import os
import stat

from clipfields.cli import main
from clipfields.train import load_field

SMALL = ["--grid-levels", "6", "--grid-log2-table-size", "14", "--hidden", "64"]


def test_build_apc_then_continue(apc_path, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["build", str(apc_path), "--labels", "gt", "--label-frames", "0,5,10"]
    args += ["--text-encoder", "minilm", "--clip", "none", "--batch-size", "2048", *SMALL]
    assert main([*args, "--steps", "15", "--checkpoint-every", "5", "-o", str(run)]) == 0
    out = capsys.readouterr().out
    assert "kleenex_tissue_box" in out and "trained steps 0->15" in out
    meta = json.loads((run / "dataset" / "meta.json").read_text())
    assert meta["complete"] and set(meta["vocabulary"]) >= {"kleenex_tissue_box"}
    # Run and dataset files get the mode a plain open() gives (not mkstemp's private 0600).
    mask = os.umask(0)
    os.umask(mask)
    for f in ("model.safetensors", "optimizer.safetensors", "scene.safetensors", "state.json"):
        assert stat.S_IMODE((run / f).stat().st_mode) == 0o666 & ~mask, f
    field, cfg = load_field(run, backend="torch")
    assert cfg["step"] == 15 and cfg["vocabulary"] == meta["vocabulary"]
    # The same command with more steps reuses the dataset and continues the run.
    assert main([*args, "--steps", "25", "--checkpoint-every", "5", "-o", str(run)]) == 0
    out = capsys.readouterr().out
    assert "trained steps 15->25" in out
    assert load_field(run, backend="torch")[1]["step"] == 25


def test_build_bad_capture_is_one_error(tmp_path, capsys):
    rc = main(["build", str(tmp_path / "nope"), "--labels", "gt", "-o", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error:") and "nope" in err and "Traceback" not in err
