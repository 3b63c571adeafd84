"""Absurd sizes in run configs, datasets and CLI options are refused before anything is
allocated (issue 17): one error naming the config field, exit 2, no traceback, and the process
never grows (each case runs under a 4 GiB address-space limit: allocating first would fail
with a raw ``DefaultCPUAllocator`` error instead)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
from relhelp import SMALL_GRID_ARGS, build_base, copy, edit_json

from clipfields.dataset import load_dataset, save_dataset
from clipfields.errors import ClipFieldsError
from clipfields.field import FieldConfig
from clipfields.field.model import available_memory
from conftest import count

SLOW = pytest.mark.slow
LIMITED = (
    "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30));"
    "from clipfields.cli import main; sys.exit(main(sys.argv[1:]))"
)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return build_base(tmp_path_factory.mktemp("cfgbase"))


def run_limited(*argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", LIMITED, *map(str, argv)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def one_error(p: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and "DefaultCPUAllocator" not in p.stderr, p.stderr[-2000:]
    assert len(lines) == 1 and p.stderr.rstrip().splitlines()[-1] == lines[0], p.stderr[-2000:]
    return lines[0]


@pytest.mark.parametrize(
    "key, value, fragment",
    [
        ("hidden", 1e7, "FieldConfig.hidden"),
        pytest.param("hidden", 10_000_000, "FieldConfig.hidden", marks=SLOW),
        pytest.param("text_dim", 1e9, "FieldConfig.text_dim", marks=SLOW),
        pytest.param("text_dim", 1_000_000_000, "FieldConfig.text_dim", marks=SLOW),
        pytest.param("num_instances", 1_000_000_000, "FieldConfig.num_instances", marks=SLOW),
        pytest.param("clip_dim", -5, "FieldConfig.clip_dim", marks=SLOW),
        pytest.param("hidden", "600", "FieldConfig.hidden", marks=SLOW),
        # each within its range, together ~ 16 GiB of heads: the memory check names the biggest
        ("num_instances_and_hidden", (65536, 16384), "FieldConfig.num_instances=65536"),
    ],
)
def test_absurd_field_sizes_in_a_run_config(base, tmp_path, key, value, fragment):
    run = copy(base["run"], tmp_path / "run")
    if key == "num_instances_and_hidden":
        edit_json(run / "config.json",
                  lambda d: d["field"].update(num_instances=value[0], hidden=value[1]))  # fmt: skip
    else:
        edit_json(run / "config.json", lambda d: d["field"].update({key: value}))
    for argv in (["query", run, "label 1"], ["train", "-o", run, "--resume", "--steps", "8"]):
        line = one_error(run_limited(*argv))
        assert fragment in line, line
        assert "config.json" in line or argv[0] == "train", line
        count("absurd config sizes refused (real process, 4 GiB limit)")


def test_absurd_instance_ids_in_a_dataset(base, tmp_path):
    """``num_instances`` comes from the dataset's largest instance id: 1e9 must be refused
    before a 1e9-class head is built."""
    ds = load_dataset(base["ds"])
    ds.points["instance"] = ds.points["instance"].copy()
    ds.points["instance"][0] = 1_000_000_000
    save_dataset(ds, tmp_path / "ds")
    line = one_error(run_limited("train", tmp_path / "ds", "-o", tmp_path / "run",
                                 "--steps", "2", *SMALL_GRID_ARGS))  # fmt: skip
    assert "FieldConfig.num_instances" in line and "instance id" in line, line
    assert not (tmp_path / "run" / "model.safetensors").exists()
    count("absurd config sizes refused (real process, 4 GiB limit)")


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--hidden", "10000000"], "error: --hidden must be an integer"),
        pytest.param(["--batch-size", str(1 << 26)], "--batch-size", marks=SLOW),
        pytest.param(["--grid-levels", "64", "--grid-log2-table-size", "26", "--grid-features",
                      "64"], "FieldConfig.grid", marks=SLOW),
    ],
)  # fmt: skip
def test_absurd_cli_options(base, tmp_path, args, fragment):
    small = list(SMALL_GRID_ARGS)
    for a in args[::2]:  # an option given here replaces the small grid's
        if a in small:
            j = small.index(a)
            del small[j : j + 2]
    line = one_error(run_limited("train", base["ds"], "-o", tmp_path / "run", "--steps", "2",
                                 *small, *args))  # fmt: skip
    assert fragment in line, line
    assert not (tmp_path / "run" / "model.safetensors").exists()
    count("absurd config sizes refused (real process, 4 GiB limit)")


def test_field_config_check_names_fields_and_memory():
    fc = FieldConfig()
    fc.check()  # the paper's field: ~0.5 GiB
    with pytest.raises(ClipFieldsError, match=r"^FieldConfig\.hidden must be an integer"):
        dataclasses.replace(fc, hidden=10_000_000).check()
    with pytest.raises(ClipFieldsError, match=r"^FieldConfig\.hidden must be an integer"):
        dataclasses.replace(fc, hidden=0).check()
    # the memory it would take, against a given budget (deterministic)
    need = fc.memory_bytes()
    assert need == 4 * sum(fc.parameter_counts().values())
    fc.check(memory_bytes=need)
    with pytest.raises(ClipFieldsError, match=r"more than the .* GiB of memory available; most "
                       r"of it .* from FieldConfig.grid"):  # fmt: skip
        fc.check(memory_bytes=need - 1)
    grid16 = dataclasses.replace(fc.grid, log2_table_size=16)
    big = dataclasses.replace(fc, grid=grid16, num_instances=60_000)  # a 36 M parameter head
    with pytest.raises(ClipFieldsError, match="FieldConfig.num_instances=60000 x hidden=600"):
        big.check(memory_bytes=64 << 20)
    assert fc.memory_bytes(training=True) == 4 * need
    with pytest.raises(ClipFieldsError, match="TrainConfig.batch_size"):
        fc.check(training=True, batch_size=1 << 26, memory_bytes=64 << 30)
    assert available_memory() is None or available_memory() > 0
    # the counts are the parameters a built field has
    from clipfields.field import ClipField, HashGridConfig

    small = FieldConfig(grid=HashGridConfig(levels=4, features=2, log2_table_size=10,
                                            base_resolution=4), hidden=16, text_dim=6,
                        clip_dim=5, num_instances=3, backend="torch")  # fmt: skip
    n_built = sum(p.numel() for p in ClipField(small).parameters())
    n_scales = 2  # the learned temperatures of the two contrastive heads
    assert sum(small.parameter_counts().values()) == n_built - n_scales
    count("absurd config sizes refused (unit)", 5)


def test_the_dataset_dims_that_reach_a_field_are_checked(base, tmp_path):
    """Through the Python API: a dataset whose instance ids ask for a huge head is a
    DatasetError naming the field before anything is built."""
    from clipfields.errors import DatasetError
    from clipfields.train import train
    from test_train import SMALL_FIELD, _cfg

    ds = load_dataset(base["ds"])
    ds.points["instance"] = np.where(ds.points["instance"] >= 0, 70_000, -1).astype(np.int32)
    ds.points["instance"][0] = 70_000
    with pytest.raises(DatasetError, match="FieldConfig.num_instances must be an integer"):
        train(None, tmp_path / "run", _cfg(steps=2), SMALL_FIELD, progress=False, dataset=ds)
    meta = json.loads((base["ds"] / "meta.json").read_text())
    assert meta["version"] == 1  # the dataset on disk was not touched
