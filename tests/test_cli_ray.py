"""``--ray [ADDRESS]`` on ``clipfields label`` and ``clipfields build``: the options map to
:class:`~clipfields.dataset.RayConfig`, no Ray installed is one ``error:`` line (exit 2), and
``clipfields label --ray`` on the APC scene starts a local cluster, labels on it, stops it, and
writes the dataset a local build writes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clipfields.cli import main
from clipfields.dataset import BuildConfig, build_dataset, load_dataset

SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.mark.parametrize("command", ["label", "build"])
def test_ray_without_ray_installed_is_one_error_line(apc_path, tmp_path, command):
    """A ``ray`` module that fails to import (first on PYTHONPATH) stands for no Ray installed."""
    shim = tmp_path / "shim"
    shim.mkdir()
    (shim / "ray.py").write_text("raise ImportError(\"No module named 'ray'\")\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(shim), str(SRC)])}
    out = tmp_path / "out"
    argv = [command, str(apc_path), "--labels", "gt", "--ray", "--clip", "none", "-o", str(out)]
    p = subprocess.run([sys.executable, "-m", "clipfields", *argv], capture_output=True,
                       text=True, env=env)  # fmt: skip
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1, p.stderr
    assert err[0].startswith("error: Ray is not installed") and "Traceback" not in p.stderr
    assert "pip install 'clipfields[ray]'" in err[0]
    assert not out.exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--ray-workers", "3"], "error: --ray-workers needs --ray"),
        (["--ray-num-gpus", "1"], "error: --ray-num-gpus needs --ray"),
        (["--ray", "--ray-workers", "0"], "error: --ray-workers must be an integer >= 1, got 0"),
        (["--ray", "--ray-num-cpus", "0"], "error: --ray-num-cpus must be a number > 0, got 0.0"),
        (["--ray=", "--ray-num-gpus", "-1"], "error: --ray-num-gpus must be a number >= 0"),
    ],
)
def test_ray_options_are_checked_before_any_work(apc_path, tmp_path, capsys, args, message):
    out = tmp_path / "out"
    rc = main(["label", str(apc_path), "--labels", "gt", "--clip", "none", *args, "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(message), err
    assert not out.exists()


def test_the_ray_options_make_the_ray_config():
    from clipfields.cli import build_parser
    from clipfields.commands.label import ray_config_from_args

    def rc(*extra):
        args = build_parser("label").parse_args(["label", "cap", "--labels", "gt", "-o", "o",
                                                 *extra])  # fmt: skip
        return ray_config_from_args(args)

    assert rc() is None
    local = rc("--ray")
    assert local.address is None and (local.workers, local.num_cpus, local.num_gpus) == (2, 1, 0)
    c = rc("--ray", "ray://head:10001", "--ray-workers", "8", "--ray-num-gpus", "0.5")
    assert (c.address, c.workers, c.num_gpus, c.device) == ("ray://head:10001", 8, 0.5, "cuda")
    assert rc("--ray=auto", "--ray-num-cpus", "4").num_cpus == 4.0


@pytest.mark.slow
def test_label_on_a_local_ray_cluster_equals_the_local_build(apc_path, tmp_path, capsys):
    import ray

    assert not ray.is_initialized()
    out = tmp_path / "ray"
    rc = main(["label", str(apc_path), "--ray", "--ray-workers", "2", "--labels", "gt",
               "--label-frames", "0,5,10", "--clip", "none", "--text-encoder", "minilm",
               "--frames-per-shard", "4", "-o", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    assert rc == 0 and "ray: 2 workers, 0 restarted" in text, text
    assert not ray.is_initialized()  # the local cluster it started is stopped
    cfg = BuildConfig(labels="gt", label_frames=[0, 5, 10], clip="none", text_encoder="minilm",
                      frames_per_shard=4)  # fmt: skip
    a = load_dataset(out)
    b = load_dataset(build_dataset(apc_path, tmp_path / "local", cfg, progress=False).path)
    assert a.vocabulary == b.vocabulary and len(a) > 0
    for k in a.points:
        np.testing.assert_array_equal(a.points[k], b.points[k], err_msg=k)
    np.testing.assert_array_equal(a.scene_xyz, b.scene_xyz)
    np.testing.assert_allclose(a.text_embeddings, b.text_embeddings, atol=1e-6)
