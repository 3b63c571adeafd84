"""Labelling on Ray (``clipfields.dataset._ray``): the APC scene labelled on a local Ray cluster
of 2 worker processes equals the build in one process, a worker killed mid-build is restarted
and the build completes to the same dataset, and Ray is imported only when a build asks for it.

The Ray tests share ONE local cluster (2 CPUs: 2 one-CPU workers), started once for the module:
starting Ray takes seconds."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clipfields.dataset import BuildConfig, RayConfig, _build, build_dataset, load_dataset
from clipfields.dataset._ray import NAMESPACE
from clipfields.errors import ClipFieldsError
from labels.tiny_models import tiny_clip

SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray instance with 2 CPUs, this process its driver (``build_dataset(ray=...)``
    uses it and leaves it running)."""
    import ray

    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def apc_setup(apc_path, tmp_path_factory):
    """The APC build both kinds share: ground truth on 4 label frames, a tiny random CLIP (so
    the view and region embeddings are compared too), minilm, 3 frames a chunk (5 chunks); and
    its local build (the reference)."""
    tmp = tmp_path_factory.mktemp("ray")
    clip_dir = tiny_clip(tmp / "tiny-clip")
    cfg = BuildConfig(labels="gt", label_frames=[0, 4, 8, 12], clip=str(clip_dir),
                      text_encoder="minilm", frames_per_shard=3, max_points_per_frame=4000,
                      voxel_size=0.01)  # fmt: skip
    local = build_dataset(apc_path, tmp / "local", cfg, progress=False)
    return cfg, load_dataset(local.path), tmp


def _same(a, b):
    """Same points, labels, instances, views; embeddings equal to float tolerance."""
    assert a.vocabulary == b.vocabulary
    assert set(a.points) == set(b.points)
    for k in a.points:
        np.testing.assert_array_equal(a.points[k], b.points[k], err_msg=k)
    np.testing.assert_allclose(a.text_embeddings, b.text_embeddings, atol=1e-6)
    assert a.view_embeddings is not None and b.view_embeddings is not None
    np.testing.assert_allclose(a.view_embeddings, b.view_embeddings, atol=1e-5)
    np.testing.assert_array_equal(a.view_frame, b.view_frame)
    np.testing.assert_array_equal(a.scene_xyz, b.scene_xyz)
    np.testing.assert_array_equal(a.scene_rgb, b.scene_rgb)
    np.testing.assert_array_equal(a.bounds, b.bounds)
    assert a.meta["label_frames"] == b.meta["label_frames"]
    assert a.meta["fingerprint"] == b.meta["fingerprint"]


@pytest.mark.slow
def test_apc_on_two_ray_workers_equals_the_local_build(ray_cluster, apc_setup, apc_path):
    cfg, local, tmp = apc_setup
    res = build_dataset(apc_path, tmp / "ray", cfg, progress=False, ray=RayConfig(workers=2))
    assert res.summary["ray"] == {"workers": 2, "restarted_workers": 0}
    ds = load_dataset(res.path)
    assert len(ds) > 0 and set(np.unique(ds.points["frame"])) == {0, 4, 8, 12}
    assert (ds.points["view"] >= 0).all()  # every point has its region's CLIP row
    _same(ds, local)
    assert ray_cluster.is_initialized()  # a cluster the build did not start stays up


@pytest.mark.slow
def test_a_worker_killed_mid_build_is_restarted_and_the_dataset_is_the_same(
    ray_cluster, apc_setup, apc_path, monkeypatch
):
    """SIGKILL one worker's process right after the first chunk is written (chunks 4.. not yet
    sent): Ray starts it again, its chunks are retried, the dataset equals the local one."""
    cfg, local, tmp = apc_setup
    killed: list[int] = []
    write = _build._write_progress

    def write_then_kill(*a, **kw):
        write(*a, **kw)
        if not killed:
            names = [
                x["name"]
                for x in ray_cluster.util.list_named_actors(all_namespaces=True)
                if x["namespace"] == NAMESPACE
            ]
            assert len(names) == 2, names
            actor = ray_cluster.get_actor(sorted(names)[0], namespace=NAMESPACE)
            pid = ray_cluster.get(actor.pid.remote())
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    monkeypatch.setattr(_build, "_write_progress", write_then_kill)
    res = build_dataset(apc_path, tmp / "ray-kill", cfg, progress=False,
                        ray=RayConfig(workers=2, max_restarts=2))  # fmt: skip
    assert killed and res.summary["ray"]["restarted_workers"] >= 1
    _same(load_dataset(res.path), local)


@pytest.mark.slow
def test_a_build_stopped_on_ray_resumes_locally_to_the_same_dataset(
    ray_cluster, apc_setup, apc_path, monkeypatch
):
    """A worker that dies past its restarts stops the build (one error, the written chunks
    kept); the same build in one process resumes after them to the same dataset."""
    cfg, local, tmp = apc_setup
    out = tmp / "ray-stop"
    write = _build._write_progress
    calls = []

    def write_then_kill_all(*a, **kw):
        write(*a, **kw)
        calls.append(1)
        if len(calls) == 1:
            for x in ray_cluster.util.list_named_actors(all_namespaces=True):
                if x["namespace"] == NAMESPACE:
                    actor = ray_cluster.get_actor(x["name"], namespace=NAMESPACE)
                    os.kill(ray_cluster.get(actor.pid.remote()), signal.SIGKILL)

    monkeypatch.setattr(_build, "_write_progress", write_then_kill_all)
    with pytest.raises(ClipFieldsError, match=r"RayConfig\.max_restarts 0"):
        build_dataset(apc_path, out, cfg, progress=False, ray=RayConfig(max_restarts=0))
    assert (out / "progress.json").is_file() and not (out / "meta.json").exists()
    monkeypatch.setattr(_build, "_write_progress", write)
    res = build_dataset(apc_path, out, cfg, progress=False)
    assert res.summary["resumed_from_frame"] is not None and res.summary["resumed_from_frame"] > 0
    _same(load_dataset(res.path), local)


# --- fast: no cluster ----------------------------------------------------------------------


def test_without_ray_one_error_names_the_extra(monkeypatch, apc_path, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if not installed
    with pytest.raises(ClipFieldsError) as e:
        build_dataset(apc_path, tmp_path / "ds", BuildConfig(clip="none"), progress=False,
                      ray=RayConfig())  # fmt: skip
    msg = str(e.value)
    assert "pip install 'clipfields[ray]'" in msg and "\n" not in msg
    assert not (tmp_path / "ds").exists()  # nothing was read or written first


def test_ray_builds_take_no_ready_source_or_clip(apc_path, tmp_path):
    with pytest.raises(ClipFieldsError, match="source=None"):
        build_dataset(apc_path, tmp_path / "ds", BuildConfig(clip="none"), source=object(),
                      progress=False, ray=RayConfig())  # fmt: skip


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(workers=0), "RayConfig.workers"),
        (dict(workers=True), "RayConfig.workers"),
        (dict(workers=1.5), "RayConfig.workers"),
        (dict(num_cpus=0), "RayConfig.num_cpus"),
        (dict(num_cpus="1"), "RayConfig.num_cpus"),
        (dict(num_gpus=-1), "RayConfig.num_gpus"),
        (dict(max_restarts=-1), "RayConfig.max_restarts"),
        (dict(start_timeout=0), "RayConfig.start_timeout"),
        (dict(address=""), "RayConfig.address"),
    ],
)
def test_ray_config_errors_name_the_field(kw, field):
    with pytest.raises(ClipFieldsError, match=rf"^{field} must be "):
        RayConfig(**kw).check()
    RayConfig().check()
    assert RayConfig(num_gpus=0.5).device == "cuda" and RayConfig().device == "cpu"


def test_nothing_imports_ray_without_a_ray_build(apc_path, tmp_path):
    """``import clipfields.dataset`` and a local ``clipfields label`` never load Ray."""
    code = (
        "import sys\n"
        "import clipfields.dataset\n"
        "first = 'ray' in sys.modules\n"
        "from clipfields.cli import main\n"
        f"rc = main(['label', {str(apc_path)!r}, '--labels', 'gt', '--label-frames', '0', "
        f"'--clip', 'none', '--text-encoder', 'minilm', '-o', {str(tmp_path / 'ds')!r}])\n"
        "print('RESULT', rc, first, 'ray' in sys.modules)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT")]
    assert line, p.stdout + p.stderr
    assert line[-1].split() == ["RESULT", "0", "False", "False"], p.stderr
    assert (tmp_path / "ds" / "meta.json").is_file()
