"""``clipfields ingest`` end to end: PLY out, summary, errors as one ``error:`` line, exit 2."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent / "io"))
from iosynth import PLANE_Z, write_r3d, write_replica, write_scannet  # noqa: E402

from clipfields.cli import main  # noqa: E402
from clipfields.fusion import read_ply  # noqa: E402


def run(capsys, *argv):
    rc = main(["ingest", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def assert_user_error(rc, err, *needles):
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip() and "ingest:" not in ln and "%" not in ln]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_ingest_writes_ply_and_summary(tmp_path, capsys):
    root = tmp_path / "room0"
    write_replica(root, n=4)
    out = tmp_path / "cloud.ply"
    rc, stdout, err = run(capsys, root, "-o", out, "--voxel", "0.02")
    assert rc == 0, err
    d = read_ply(out)
    xyz = np.stack([d["x"], d["y"], d["z"]], 1)
    assert len(xyz) > 100 and np.abs(xyz[:, 2] - PLANE_Z).max() < 2e-3
    assert {"red", "green", "blue"} <= set(d)
    assert "frames read: 4, skipped: 0" in stdout
    assert "voxels of 0.02 m" in stdout and f"-> {len(xyz)} voxels" in stdout
    assert "bounds (m)" in stdout and f"{PLANE_Z:.3f}" in stdout
    assert open(out, "rb").read(40).startswith(b"ply\nformat binary_little_endian")


def test_ingest_options(tmp_path, capsys):
    p = tmp_path / "scan.r3d"
    write_r3d(p, n=5)
    out = tmp_path / "c.ply"
    rc, stdout, err = run(
        capsys,
        p,
        "-o",
        out,
        "--format",
        "record3d",
        "--stride",
        "2",
        "--start",
        "1",
        "--confidence-min",
        "2",
        "--depth-max",
        "5",
    )
    assert rc == 0, err
    assert "frames read: 2, skipped: 0" in stdout  # frames 1 and 3


def test_skip_bad_frames_reports_them(tmp_path, capsys):
    root = tmp_path / "scene"
    write_scannet(root, n=3, labels=False)
    np.savetxt(root / "pose" / "1.txt", np.full((4, 4), -np.inf))
    out = tmp_path / "c.ply"
    rc, stdout, err = run(capsys, root, "-o", out)
    assert_user_error(rc, err, str(root / "pose" / "1.txt"), "frame 1", "infinite")
    assert not out.exists()
    rc, stdout, err = run(capsys, root, "-o", out, "--skip-bad-frames")
    assert rc == 0, err
    assert "frames read: 2, skipped: 1" in stdout
    assert "skipped frame 1:" in stdout and "infinite" in stdout
    assert out.exists()


def test_cli_errors(tmp_path, capsys):
    rc, _, err = run(capsys, tmp_path / "missing", "-o", tmp_path / "x.ply")
    assert_user_error(rc, err, str(tmp_path / "missing"), "not found")
    (tmp_path / "junk").mkdir()
    rc, _, err = run(capsys, tmp_path / "junk", "-o", tmp_path / "x.ply")
    assert_user_error(rc, err, "unrecognised capture layout", "(--format)")
    root = tmp_path / "room0"
    write_replica(root, n=2)
    rc, _, err = run(capsys, root, "-o", tmp_path / "x.ply", "--voxel", "0")
    assert_user_error(rc, err, "--voxel must be > 0")
    rc, _, err = run(capsys, root, "-o", tmp_path / "x.ply", "--stride", "0")
    assert_user_error(rc, err, "--stride must be >= 1")
    rc, _, err = run(capsys, root, "-o", tmp_path / "nodir" / "x.ply")
    assert_user_error(rc, err, "does not exist")
    rc, _, err = run(capsys, root, "-o", tmp_path / "x.ply", "--format-option", "fx")
    assert_user_error(rc, err, "KEY=VALUE")
    rc, _, err = run(capsys, root, "-o", tmp_path / "x.ply", "--format-option", "bogus=1")
    assert_user_error(rc, err, "unknown replica format option")
    rc, _, err = run(capsys, root, "-o", tmp_path / "x.ply", "--depth-min", "9")
    assert_user_error(rc, err, "no valid depth")
    # a format that does not fit the path
    rc, _, err = run(capsys, root, "-o", tmp_path / "x.ply", "--format", "tum")
    assert_user_error(rc, err, "rgb.txt", "missing")
