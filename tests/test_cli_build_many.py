"""``clipfields build-many MANIFEST``: two small generated captures and one missing one, each
built (label + train) in a Ray task on a local cluster; the missing one is a failed row of the
table and the others are built; the manifest's problems are one ``error:`` line before Ray."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from clipfields.cli import main
from clipfields.commands.build_many import format_table, read_manifest
from clipfields.runs import RunFolder
from clipfields.train import load_field
from scenes.room import two_captures

SMALL = dict(grid_levels=6, grid_log2_table_size=14, hidden=64, batch_size=1024,
             checkpoint_every=0, stop="steps")  # fmt: skip


def _manifest(tmp_path, captures, defaults=None, name="builds.json"):
    path = tmp_path / name
    m = {"defaults": defaults or {}, "captures": captures}
    path.write_text(json.dumps(m))
    return path


@pytest.mark.slow
def test_two_captures_and_a_bad_one(tmp_path, capsys):
    two_captures(tmp_path / "caps", width=64, height=48)
    defaults = dict(labels="gt", clip="none", text_encoder="minilm", num_labelled=4, steps=6,
                    **SMALL)  # fmt: skip
    m = _manifest(tmp_path, [
        {"capture": "caps/cap1", "out": "runs/one"},
        {"capture": "caps/missing", "out": "runs/bad"},
        {"capture": "caps/cap2", "out": "runs/two", "steps": 4, "label_frames": [0, 3, 6]},
    ], defaults)  # fmt: skip
    rc = main(["build-many", str(m), "--parallel", "2"])
    out = capsys.readouterr().out
    print(out)
    assert rc == 1  # one capture failed
    assert "building 3 captures on a local Ray cluster (2 CPUs, 1 each)" in out
    assert len(re.findall(r"^\[\d/3\] ", out, re.M)) == 3  # one status line per capture
    table = out[out.index("capture  status") :]
    rows = {line.split()[0]: line for line in table.splitlines()[2:5]}
    assert set(rows) == {"one", "bad", "two"}
    assert rows["bad"].split()[1] == "failed" and "caps/missing" in rows["bad"]
    for name, steps in (("one", 6), ("two", 4)):
        cells = rows[name].split()
        assert cells[1] == "ok" and int(cells[2]) > 0 and int(cells[3]) == steps, rows[name]
        run = tmp_path / "runs" / name
        assert load_field(run, backend="torch")[1]["step"] == steps
        assert RunFolder(run).dataset_dir.joinpath("meta.json").is_file()
    assert "2 of 3 captures built, 1 failed" in out
    assert not (tmp_path / "runs" / "bad" / "model.safetensors").exists()
    import ray

    assert not ray.is_initialized()


def test_the_manifest_becomes_build_command_lines(tmp_path):
    (tmp_path / "vocab.txt").write_text("chair\n")
    m = tmp_path / "builds.toml"
    m.write_text(
        '[defaults]\nlabels = "gt"\nclip = "none"\nsteps = 20\nno_instance = true\n'
        'vocab = "vocab.txt"\n\n'
        '[[captures]]\ncapture = "a"\nout = "runs/a"\nlabel-frames = [0, 5]\n\n'
        '[[captures]]\nname = "second"\ncapture = "/data/b"\nout = "runs/b"\nminutes = 2.5\n'
        "no_instance = false\n"
    )
    a, b = read_manifest(m)
    assert (a.name, b.name) == ("a", "second")
    assert a.argv == [str(tmp_path / "a"), "-o", str(tmp_path / "runs/a"), "--labels", "gt",
                      "--clip", "none", "--steps", "20", "--no-instance", "--vocab",
                      str(tmp_path / "vocab.txt"), "--label-frames", "0,5"]  # fmt: skip
    assert b.capture == "/data/b" and "--no-instance" not in b.argv
    assert b.argv[-2:] == ["--minutes", "2.5"]


@pytest.mark.parametrize(
    "captures, defaults, message",
    [
        ([{"capture": "a", "out": "r"}], {"stepz": 3}, "capture 0 (r): 'stepz' is not an option"),
        ([{"out": "r"}], {}, "capture 0: 'capture' (a path) is missing"),
        (
            [{"capture": "a", "out": "r", "steps": "many"}],
            {},
            "capture 0 (r): argument --steps: invalid int value: 'many'",
        ),
        (
            [{"capture": "a", "out": "r", "steps": -1}],
            {"labels": "gt"},
            "capture 0 (r): TrainConfig.steps must be",
        ),
        ([{"capture": "a", "out": "r", "ray": True}], {}, "'ray' is not an option"),
        (
            [{"capture": "a", "out": "r"}, {"capture": "b", "out": "r"}],
            {"labels": "gt"},
            "capture 1 (r): another capture has this name",
        ),
        ([], {}, "'captures' must be a non-empty list"),
    ],
)
def test_manifest_problems_are_one_error_before_ray(tmp_path, capsys, captures, defaults,
                                                    message):  # fmt: skip
    defaults = {"labels": "gt", **defaults}
    m = _manifest(tmp_path, captures, defaults)
    rc = main(["build-many", str(m)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(f"error: {m}: "), err
    assert message in err[0], err
    import sys

    assert "ray" not in sys.modules or not sys.modules["ray"].is_initialized()


def test_a_manifest_that_is_not_json_is_one_error(tmp_path, capsys):
    m = tmp_path / "b.json"
    m.write_text("{captures: ")
    assert main(["build-many", str(m)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {m}: not valid json")


def test_the_table_has_a_row_per_capture():
    rows = [
        {"capture": "kitchen", "status": "ok", "points": 1200, "steps": 50, "seconds": 3.5,
         "error": None},
        {"capture": "b", "status": "failed", "points": None, "steps": None, "seconds": 0.1,
         "error": "/x: no such capture"},
    ]  # fmt: skip
    lines = format_table(rows).splitlines()
    assert lines[0].split() == ["capture", "status", "points", "steps", "seconds", "error"]
    assert lines[2].split() == ["kitchen", "ok", "1200", "50", "3.5"]
    assert lines[3].split() == ["b", "failed", "0.1", "/x:", "no", "such", "capture"]


def test_the_docs_manifest_example_is_read(tmp_path):
    """docs/formats.md's build-many example (TOML) reads as its two captures with the defaults
    applied and each capture's own options."""
    import re

    from clipfields.commands.build_many import read_manifest

    text = (Path(__file__).parents[1] / "docs" / "formats.md").read_text()
    (body,) = [b for b in re.findall(r"```toml\n(.*?)```", text, re.S) if "[[captures]]" in b]
    (tmp_path / "builds.toml").write_text(body)
    jobs = read_manifest(tmp_path / "builds.toml")
    assert [j.name for j in jobs] == ["kitchen", "office-2"]
    kitchen, office = (" ".join(j.argv) for j in jobs)
    assert "--labels gt" in kitchen and "--steps 300" in kitchen and "--label-frames" in kitchen
    assert "--minutes 5" in office and "--no-instance" in office and "--num-labelled 40" in office


def test_false_turns_an_on_by_default_switch_off(tmp_path):
    """``instance_head = false`` in a manifest is ``--no-instance-head`` (it was dropped, and
    the head stayed on); ``false`` for a plain switch is its default: no word."""
    from clipfields.commands.build_many import read_manifest

    (tmp_path / "m.toml").write_text('[[captures]]\ncapture = "c"\nout = "r"\n'
                                     "labels = \"gt\"\ninstance_head = false\noverwrite = false\n")  # fmt: skip
    (job,) = read_manifest(tmp_path / "m.toml")
    assert "--no-instance-head" in job.argv and "--overwrite" not in job.argv
