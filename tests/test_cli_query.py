"""The query, segment, localize and goto commands on a small trained run (real MiniLM text
encoder, tiny field, synthetic room) and their user errors (exit 2, one line, no traceback)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from clipfields.cli import main
from clipfields.dataset import PointDataset, save_dataset
from clipfields.field import FieldConfig, HashGridConfig

VOCAB = ["floor", "tissue box", "wall"]


def room():
    """Floor 3x2 m (z=0), a box top at 0.75 m (x 0.9-1.3, y 0.8-1.2), a back wall at y=2."""
    fx, fy = np.meshgrid(np.arange(0, 3, 0.04), np.arange(0, 2, 0.04))
    floor = np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], 1)
    bx, by = np.meshgrid(np.arange(0.9, 1.3, 0.02), np.arange(0.8, 1.2, 0.02))
    box = np.stack([bx.ravel(), by.ravel(), np.full(bx.size, 0.75)], 1)
    wx, wz = np.meshgrid(np.arange(0, 3, 0.04), np.arange(0, 2, 0.04))
    wall = np.stack([wx.ravel(), np.full(wx.size, 2.0), wz.ravel()], 1)
    xyz = np.concatenate([floor, box, wall]).astype(np.float32)
    label = np.concatenate([np.zeros(len(floor)), np.ones(len(box)), np.full(len(wall), 2)])
    return xyz, label.astype(np.int32)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from clipfields.encoders import TextEncoder
    from clipfields.train import TrainConfig, train

    tmp = tmp_path_factory.mktemp("cli")
    enc = TextEncoder("minilm")
    xyz, label = room()
    n = len(xyz)
    rgb = np.full((n, 3), 128, np.uint8)
    pts = {
        "xyz": xyz, "label": label, "confidence": np.ones(n, np.float32),
        "instance": np.full(n, -1, np.int32), "frame": np.zeros(n, np.int32),
        "distance": np.ones(n, np.float32), "view": np.full(n, -1, np.int32), "rgb": rgb,
    }  # fmt: skip
    ds = PointDataset(
        points=pts, vocabulary=VOCAB, text_embeddings=enc.encode(VOCAB),
        bounds=np.array([xyz.min(0), xyz.max(0)], np.float64), scene_xyz=xyz, scene_rgb=rgb,
        meta={"text_encoder": enc.info(), "clip": None,
              "visual_disabled_reason": "disabled by the user (--clip none)"},
    )  # fmt: skip
    save_dataset(ds, tmp / "ds")
    fc = FieldConfig(
        grid=HashGridConfig(levels=4, features=2, log2_table_size=12, base_resolution=4),
        hidden=32, text_dim=enc.dim, clip_dim=None, backend="torch",
    )  # fmt: skip
    cfg = TrainConfig(steps=50, batch_size=1024, lr=2e-2, checkpoint_every=0, precision="fp32")
    train(tmp / "ds", tmp / "run", cfg, fc, progress=False)
    return tmp / "run"


def _json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_query_json_and_heatmaps(run_dir, tmp_path, capsys):
    out = _json(capsys, ["query", str(run_dir), "tissue box", "--json", "--top-k", "3",
                         "--heatmap", str(tmp_path / "h.ply"), "--png", str(tmp_path / "h.png"),
                         "--up", "0,0,1"])  # fmt: skip
    assert set(out) >= {"query", "mode", "best", "score", "top_k", "nms_radius"}
    assert set(out) >= {"objects", "found", "found_rule"}
    assert out["found"] is True and out["objects"][0]["label"] == "tissue box"
    assert out["query"] == "tissue box" and out["mode"] == "semantic"
    assert len(out["best"]) == 3 and len(out["top_k"]) == 3
    # 50 steps on 3 labels are enough for the box top to win "tissue box".
    assert abs(out["best"][2] - 0.75) < 0.03
    assert (tmp_path / "h.ply").stat().st_size > 1000
    assert Image.open(tmp_path / "h.png").size[0] == 800


def test_query_text_output(run_dir, capsys):
    assert main(["query", str(run_dir), "floor", "--top-k", "2"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == "'floor' (semantic): found: floor"
    assert lines[1].startswith("  best point (") and lines[2] == "  objects:"
    assert lines[3].startswith("   1. floor  relative ")
    assert "  top-k points:" in lines and len(lines) == lines.index("  top-k points:") + 3
    assert main(["query", str(run_dir), "a red bicycle"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("'a red bicycle' (semantic): NOT FOUND: ") and "best guess" in out


def test_goto_json(run_dir, capsys):
    goal = _json(capsys, ["goto", str(run_dir), "tissue box", "--json", "--up", "0,0,1"])
    assert {"target", "position", "yaw", "pitch", "camera_pose", "query"} <= set(goal)
    assert 0.5 <= goal["distance"] <= 1.5 and goal["line_of_sight"]
    assert goal["found"] and goal["object"]["label"] == "tissue box"
    assert goal["target"] == pytest.approx(goal["object"]["centroid"])
    assert abs(goal["target"][2] - 0.75) < 0.03  # the box top's centroid
    goal = _json(capsys, ["goto", str(run_dir), "--xyz", "1.1,1.0,0.75", "--json",
                          "--up", "0,0,1"])  # fmt: skip
    assert goal["target"] == [1.1, 1.0, 0.75]


def test_goto_refuses_what_is_not_there(run_dir, capsys):
    assert main(["goto", str(run_dir), "a red bicycle", "--up", "0,0,1"]) == 2
    # (the text model's own "Loading weights" bar may precede it on stderr)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("error: 'a red bicycle' is not in this scene: ") and "bicycle" in last
    goal = _json(capsys, ["goto", str(run_dir), "a red bicycle", "--anyway", "--json",
                          "--up", "0,0,1"])  # fmt: skip
    assert goal["found"] is False and goal["line_of_sight"]


def write_capture(folder, xyz):
    """A 2-frame 7-Scenes capture (64x48) of the room, depth rendered from the cloud."""
    from clipfields.navigation import look_at_pose
    from clipfields.render import render_points

    folder.mkdir()
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    np.savetxt(folder / "camera-intrinsics.txt", K)
    for i, cam in enumerate([[1.1, -0.5, 1.3], [0.3, -0.2, 1.2]]):
        pose = look_at_pose(np.array(cam), np.array([1.1, 1.0, 0.6]), np.array([0, 0, 1.0]))
        _, depth = render_points(xyz, np.zeros((len(xyz), 3), np.uint8), pose, K, 64, 48,
                                 point_size=0.06)  # fmt: skip
        mm = np.where(np.isfinite(depth), depth * 1000, 0).astype(np.uint16)
        Image.fromarray(mm).save(folder / f"frame-{i:06d}.depth.png")
        Image.fromarray(np.full((48, 64, 3), 90, np.uint8)).save(
            folder / f"frame-{i:06d}.color.png"
        )
        np.savetxt(folder / f"frame-{i:06d}.pose.txt", pose)
    return folder


def test_segment_writes_png_and_label_ids(run_dir, tmp_path, capsys):
    cap = write_capture(tmp_path / "cap", room()[0])
    out = tmp_path / "seg.png"
    s = _json(capsys, ["segment", str(run_dir), "--capture", str(cap), "--frame", "0",
                       "-o", str(out), "--json"])  # fmt: skip
    ids = np.load(tmp_path / "seg.labels.npy")
    assert ids.shape == (48, 64) and ids.dtype == np.int32 and ids.min() >= -1
    assert s["label_names"] == VOCAB and sum(s["pixels"].values()) == (ids >= 0).sum()
    img = Image.open(out)
    assert img.size[1] == 48 and img.size[0] > 64  # legend beside the view
    assert json.loads((tmp_path / "seg.labels.json").read_text())["label_names"] == VOCAB
    # Open vocabulary from the command line.
    s = _json(capsys, ["segment", str(run_dir), "--capture", str(cap), "--frame", "1",
                       "-o", str(tmp_path / "o.png"), "--labels", "wall,floor", "--json"])  # fmt: skip
    assert s["label_names"] == ["wall", "floor"]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["query", "{run}", "   "], "query is empty"),
        (["query", "{tmp}/nope", "tissue box"], "no such run folder"),
        (["query", "{run}", "red", "--mode", "visual"], "without a visual head"),
        (["query", "{run}", "red", "--mode", "both"], "without a visual head"),
        (["localize", "{run}", "{tmp}/missing.png"], "image not found"),
        (["goto", "{run}", ""], "query is empty"),
        (["goto", "{run}", "--xyz", "1,2"], "three comma-separated"),
        (
            ["segment", "{run}", "--capture", "{tmp}/nocap", "--frame", "0", "-o", "{tmp}/x.png"],
            "not found",
        ),
    ],
)
def test_user_errors_exit_2_with_one_line(run_dir, tmp_path, capsys, argv, message):
    argv = [a.format(run=run_dir, tmp=tmp_path) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert err.count("\n") == 1


def test_localize_on_a_run_without_clip(run_dir, tmp_path, capsys):
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(tmp_path / "i.png")
    assert main(["localize", str(run_dir), str(tmp_path / "i.png")]) == 2
    assert "needs CLIP" in capsys.readouterr().err


def test_incompatible_run_version(run_dir, tmp_path, capsys):
    import shutil

    bad = tmp_path / "old"
    shutil.copytree(run_dir, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["run_version"] = 0
    (bad / "config.json").write_text(json.dumps(cfg))
    assert main(["query", str(bad), "floor"]) == 2
    assert "version" in capsys.readouterr().err
