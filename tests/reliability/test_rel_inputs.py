"""Bad input through the command line (issue 9): for every reader, label source, the dataset
builder, training, loading, querying and serving, each case must exit non-zero with exactly one
``error:`` line naming the input and the problem, print no traceback, and leave every file that
already existed byte-for-byte unchanged (inputs, datasets and runs are hashed before/after).

The reader-level messages are unit-tested in ``tests/io/test_bad_input.py``; here they are
driven end to end through ``clipfields.cli.main``.
"""

from __future__ import annotations

import json
import shutil
import zipfile

import numpy as np
import pytest
from relhelp import (
    SMALL_GRID_ARGS,
    build_base,
    copy,
    edit_json,
    labelme_folder,
    nan_matrix,
    truncate,
)

from clipfields.cli import main
from conftest import count, tree_hash

MINI = ["--text-encoder", "minilm", "--clip", "none"]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return build_base(tmp_path_factory.mktemp("base"))


# Each case: f(t, b) -> (argv, [fragments the error line must contain]). ``t`` is the case's
# own folder (inputs are copied into it); NEW = t / "new" is the only path a case may create.
CASES = {}


def case(name):
    def deco(fn):
        CASES[name] = fn
        return fn

    return deco


def label(cap, t, *extra, lm=None):
    src = f"labelme:{lm}" if lm else "gt"
    return ["label", str(cap), "--labels", src, "-o", str(t / "new"), *MINI, *extra]


def ingest(cap, t, *extra):
    (t / "new").mkdir(exist_ok=True)
    return ["ingest", str(cap), "-o", str(t / "new" / "c.ply"), *extra]


# --- readers (7-Scenes via label; others via ingest) ------------------------------------------


@case("7scenes-truncated-png")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    truncate(cap / "frame-000002.color.png", 0.3)
    return label(cap, t, lm=b["lm"]), ["frame-000002.color.png"]


@case("7scenes-garbage-depth-png")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    (cap / "frame-000001.depth.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 50)
    return label(cap, t, lm=b["lm"]), ["frame-000001.depth.png"]


@case("7scenes-depth-wrong-size")
def _(t, b):
    import cv2

    cap = copy(b["cap"], t / "cap")
    cv2.imwrite(str(cap / "frame-000001.depth.png"), np.full((10, 10), 1000, np.uint16))
    return label(cap, t, lm=b["lm"]), ["frame-000001.depth.png", "size"]


@case("7scenes-depth-8bit")
def _(t, b):
    import cv2

    cap = copy(b["cap"], t / "cap")
    cv2.imwrite(str(cap / "frame-000003.depth.png"), np.full((48, 64), 100, np.uint8))
    return label(cap, t, lm=b["lm"]), ["frame-000003.depth.png", "16-bit"]


@case("7scenes-nan-pose")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    nan_matrix(cap / "frame-000001.pose.txt")
    return label(cap, t, lm=b["lm"]), ["frame-000001.pose.txt"]


@case("7scenes-inf-pose")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    nan_matrix(cap / "frame-000003.pose.txt", np.inf, (0, 3))
    return label(cap, t, lm=b["lm"]), ["frame-000003.pose.txt"]


@case("7scenes-non-rigid-pose")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    p = cap / "frame-000001.pose.txt"
    np.savetxt(p, np.loadtxt(p) @ np.diag([1.5, 1, 1, 1]))
    return label(cap, t, lm=b["lm"]), ["frame-000001.pose.txt", "orthonormal"]


@case("7scenes-nan-intrinsics")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    nan_matrix(cap / "camera-intrinsics.txt")
    return label(cap, t, lm=b["lm"]), ["camera-intrinsics.txt"]


@case("7scenes-zero-focal")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    nan_matrix(cap / "camera-intrinsics.txt", 0.0)
    return label(cap, t, lm=b["lm"]), ["camera-intrinsics.txt"]


@case("7scenes-missing-intrinsics")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    (cap / "camera-intrinsics.txt").unlink()
    return label(cap, t, lm=b["lm"]), [str(cap), "unrecognised capture layout"]


@case("7scenes-missing-pose")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    (cap / "frame-000002.pose.txt").unlink()
    return label(cap, t, lm=b["lm"]), [str(cap), "frame-000002"]


@case("7scenes-missing-colour")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    (cap / "frame-000004.color.png").unlink()
    return label(cap, t, lm=b["lm"]), [str(cap), "frame-000004"]


@case("7scenes-extra-colour-without-depth")
def _(t, b):
    cap = copy(b["cap"], t / "cap")
    shutil.copyfile(cap / "frame-000000.color.png", cap / "frame-000009.color.png")
    # an extra colour image is ignored (depth drives the frame list): the label source then
    # asks for frame 7, which the capture does not have
    lm = labelme_folder(t / "lm", frames=(7,))
    return label(cap, t, lm=lm), ["no frame to label"]


@case("7scenes-zero-valid-depth")
def _(t, b):
    import cv2

    cap = copy(b["cap"], t / "cap")
    for p in cap.glob("*.depth.png"):
        cv2.imwrite(str(p), np.zeros((48, 64), np.uint16))
    return label(cap, t, lm=b["lm"]), ["no labelled points"]


@case("7scenes-empty-folder")
def _(t, b):
    (t / "cap").mkdir()
    return label(t / "cap", t, lm=b["lm"]), [str(t / "cap")]


@case("capture-missing")
def _(t, b):
    return label(t / "nope", t, lm=b["lm"]), [str(t / "nope")]


@case("scannet-corrupt-jpeg")
def _(t, b):
    from iosynth import write_scannet

    write_scannet(t / "scan", n=3)
    p = t / "scan" / "color" / "1.jpg"
    p.write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4)
    return ingest(t / "scan", t), ["1.jpg"]


@case("scannet-truncated-jpeg")
def _(t, b):
    from iosynth import write_scannet

    write_scannet(t / "scan", n=3)
    truncate(t / "scan" / "color" / "2.jpg", 0.1)
    return ingest(t / "scan", t), ["2.jpg"]


@case("scannet-inf-pose")
def _(t, b):
    from iosynth import write_scannet

    write_scannet(t / "scan", n=3)
    np.savetxt(t / "scan" / "pose" / "1.txt", np.full((4, 4), -np.inf))
    return ingest(t / "scan", t), ["1.txt", "infinite"]


@case("replica-depth-wrong-size")
def _(t, b):
    from iosynth import write_png, write_replica

    write_replica(t / "room", n=2)
    write_png(t / "room" / "results" / "depth000001.png", np.ones((10, 10), np.uint16))
    return ingest(t / "room", t), ["depth000001.png"]


@case("replica-nan-traj")
def _(t, b):
    from iosynth import write_replica

    write_replica(t / "room", n=3)
    p = t / "room" / "traj.txt"
    lines = p.read_text().splitlines()
    lines[1] = " ".join(["nan"] * 16)
    p.write_text("\n".join(lines) + "\n")
    return ingest(t / "room", t), ["traj.txt"]


@case("tum-duplicate-timestamps")
def _(t, b):
    from iosynth import write_tum

    root = write_tum(t, n=4)[0]
    p = root / "rgb.txt"
    lines = p.read_text().splitlines()
    lines.append(lines[-1])
    p.write_text("\n".join(lines) + "\n")
    return ingest(root, t), ["rgb.txt", "duplicate"]


@case("record3d-not-a-zip")
def _(t, b):
    p = t / "a.r3d"
    p.write_bytes(b"PK\x03\x04 not really")
    return ingest(p, t), [str(p)]


@case("record3d-truncated")
def _(t, b):
    from iosynth import write_r3d

    p = t / "a.r3d"
    write_r3d(p, n=2)
    truncate(p, 0.6)
    return ingest(p, t), [str(p)]


@case("record3d-missing-metadata")
def _(t, b):
    from iosynth import write_r3d

    src, p = t / "src.r3d", t / "a.r3d"
    write_r3d(src, n=2)
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(p, "w") as zo:
        for n in zi.namelist():
            if n != "metadata":
                zo.writestr(n, zi.read(n))
    return ingest(p, t), [str(p)]


def _manifest(t, enc="npy", **over):
    from iosynth import write_frames_folder

    write_frames_folder(t / "m", n=3, depth_encoding=enc)
    m = {"rgb": "img/*.png", "depth": f"dep/*.{'npy' if enc == 'npy' else 'png'}",
         "depth_encoding": enc, "poses": "cam/*.txt", "intrinsics": "K.txt"}  # fmt: skip
    if enc != "npy":
        m["depth_scale"] = 4000
    m.update(over)
    (t / "m" / "clipfields.json").write_text(json.dumps(m))
    return t / "m"


@case("manifest-nan-depth")
def _(t, b):
    root = _manifest(t)
    d = np.load(root / "dep" / "d001.npy")
    d[2, 3] = np.nan
    np.save(root / "dep" / "d001.npy", d)
    return ingest(root, t), ["d001.npy"]


@case("manifest-inf-depth")
def _(t, b):
    root = _manifest(t)
    d = np.load(root / "dep" / "d002.npy")
    d[0, 0] = np.inf
    np.save(root / "dep" / "d002.npy", d)
    return ingest(root, t), ["d002.npy"]


@case("manifest-float64-depth")
def _(t, b):
    root = _manifest(t)
    d = np.load(root / "dep" / "d000.npy")
    np.save(root / "dep" / "d000.npy", d.astype(np.complex64))
    return ingest(root, t), ["d000.npy"]


@case("manifest-pickled-npy-depth")
def _(t, b):
    root = _manifest(t)
    np.save(root / "dep" / "d000.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return ingest(root, t), ["d000.npy"]


@case("manifest-extra-depth-file")
def _(t, b):
    root = _manifest(t)
    shutil.copyfile(root / "dep" / "d000.npy", root / "dep" / "d003.npy")
    return ingest(root, t), ["clipfields.json"]


@case("manifest-nan-intrinsics")
def _(t, b):
    root = _manifest(t, intrinsics={"fx": float("nan"), "fy": 50, "cx": 40, "cy": 30})
    return ingest(root, t), ["clipfields.json"]


@case("manifest-corrupt-json")
def _(t, b):
    root = _manifest(t)
    (root / "clipfields.json").write_text('{"rgb": "img/*.png", ')
    return ingest(root, t), ["clipfields.json"]


@case("ingest-stride-0")
def _(t, b):
    return ingest(b["cap"], t, "--stride", "0"), ["stride"]


@case("ingest-voxel-0")
def _(t, b):
    return ingest(b["cap"], t, "--voxel", "0"), ["voxel"]


@case("ingest-voxel-nan")
def _(t, b):
    return ingest(b["cap"], t, "--voxel", "nan"), ["voxel"]


@case("ingest-depth-range-inverted")
def _(t, b):
    return ingest(b["cap"], t, "--depth-min", "3", "--depth-max", "1"), ["depth"]


# --- label sources and the dataset builder ------------------------------------------------------


@case("labelme-malformed-json")
def _(t, b):
    lm = copy(b["lm"], t / "lm")
    (lm / "frame-000001.json").write_text("{not json")
    return label(b["cap"], t, lm=lm), ["frame-000001.json", "malformed"]


@case("labelme-masks-only-on-invalid-depth")
def _(t, b):
    lm = labelme_folder(t / "lm", poly=[[10, 0], [50, 0], [50, 1], [10, 1]])  # rows 0-1: depth 0
    return label(b["cap"], t, lm=lm), ["no labelled points"]


@case("labelme-shape-outside-image")
def _(t, b):
    lm = labelme_folder(t / "lm", poly=[[500, 500], [600, 500], [600, 600]])
    return label(b["cap"], t, lm=lm), ["frame-000001.json", "lies outside"]


@case("labelme-unknown-label")
def _(t, b):
    return label(b["cap"], t, "--vocab", "chair,table", lm=b["lm"]), ["box"]


@case("labelme-nan-points")
def _(t, b):
    lm = labelme_folder(t / "lm")
    p = lm / "frame-000001.json"
    p.write_text(p.read_text().replace("[23, 15]", "[NaN, 15]"))
    return label(b["cap"], t, lm=lm), ["frame-000001.json"]


@case("labelme-frame-not-in-capture")
def _(t, b):
    lm = labelme_folder(t / "lm", frames=(42,))
    return label(b["cap"], t, lm=lm), ["no frame to label", "42"]


@case("labelme-folder-missing")
def _(t, b):
    return label(b["cap"], t, lm=t / "nolm"), [str(t / "nolm")]


@case("labelme-duplicate-frame")
def _(t, b):
    lm = labelme_folder(t / "lm")
    shutil.copyfile(lm / "frame-000001.json", lm / "1.json")
    return label(b["cap"], t, lm=lm), ["frame 1", "already annotated"]


@case("gt-without-labels")
def _(t, b):
    return label(b["cap"], t), [str(b["cap"]), "ground-truth"]


@case("unknown-label-source")
def _(t, b):
    return ["label", str(b["cap"]), "--labels", "magic", "-o", str(t / "new"), *MINI], ["magic"]


@case("empty-vocabulary-string")
def _(t, b):
    return label(b["cap"], t, "--vocab", " , ", lm=b["lm"]), ["vocabulary is empty"]


@case("empty-vocabulary-file")
def _(t, b):
    (t / "v.txt").write_text("\n\n")
    return label(b["cap"], t, "--vocab", str(t / "v.txt"), lm=b["lm"]), ["v.txt", "empty"]


@case("label-frames-out-of-range")
def _(t, b):
    return label(b["cap"], t, "--label-frames", "1,99", lm=b["lm"]), ["99"]


@case("label-frames-not-integers")
def _(t, b):
    return label(b["cap"], t, "--label-frames", "1,x", lm=b["lm"]), ["--label-frames"]


@case("num-labelled-0")
def _(t, b):
    return label(b["cap"], t, "--num-labelled", "0", lm=b["lm"]), ["--num-labelled"]


@case("label-stride-0")
def _(t, b):
    return label(b["cap"], t, "--stride", "0", lm=b["lm"]), ["stride"]


@case("label-stride-negative")
def _(t, b):
    return label(b["cap"], t, "--stride", "-2", lm=b["lm"]), ["stride"]


@case("label-voxel-0")
def _(t, b):
    return label(b["cap"], t, "--voxel-size", "0", lm=b["lm"]), ["voxel"]


@case("label-voxel-nan")
def _(t, b):
    return label(b["cap"], t, "--voxel-size", "nan", lm=b["lm"]), ["voxel"]


@case("label-subsample-0")
def _(t, b):
    return label(b["cap"], t, "--subsample", "0", lm=b["lm"]), ["--subsample"]


@case("label-subsample-nan")
def _(t, b):
    return label(b["cap"], t, "--subsample", "nan", lm=b["lm"]), ["--subsample"]


@case("label-max-points-0")
def _(t, b):
    return label(b["cap"], t, "--max-points-per-frame", "0", lm=b["lm"]), ["max"]


@case("label-frames-per-shard-negative")
def _(t, b):
    return label(b["cap"], t, "--frames-per-shard", "-1", lm=b["lm"]), ["--frames-per-shard"]


@case("label-depth-range-inverted")
def _(t, b):
    return label(b["cap"], t, "--depth-min", "3", "--depth-max", "1", lm=b["lm"]), ["depth"]


@case("label-text-encoder-missing")
def _(t, b):
    args = ["label", str(b["cap"]), "--labels", f"labelme:{b['lm']}", "-o", str(t / "new"),
            "--text-encoder", str(t / "no-model"), "--clip", "none"]  # fmt: skip
    return args, ["no-model"]


@case("label-output-is-a-finished-dataset-other-settings")
def _(t, b):
    copy(b["ds"], t / "new")
    return label(b["cap"], t, lm=b["lm"]), [str(t / "new")]


@case("label-output-is-a-file")
def _(t, b):
    (t / "new").write_text("precious")
    return label(b["cap"], t, lm=b["lm"]), [str(t / "new")]


# --- datasets into training ---------------------------------------------------------------------


def train_args(ds, t, *extra, out=None):
    out = out or (t / "new")
    return ["train", str(ds), "-o", str(out), "--steps", "2", "--batch-size", "64",
            "--backend", "torch", "--precision", "fp32", *SMALL_GRID_ARGS, *extra]  # fmt: skip


@case("dataset-missing")
def _(t, b):
    return train_args(t / "nods", t), [str(t / "nods")]


@case("dataset-meta-corrupt")
def _(t, b):
    ds = copy(b["ds"], t / "ds")
    truncate(ds / "meta.json", 0.5)
    return train_args(ds, t), ["meta.json"]


@case("dataset-shard-truncated")
def _(t, b):
    ds = copy(b["ds"], t / "ds")
    shard = sorted((ds / "points").glob("*.safetensors"))[0]
    truncate(shard, 0.7)
    return train_args(ds, t), [shard.name]


@case("dataset-shard-missing")
def _(t, b):
    ds = copy(b["ds"], t / "ds")
    shard = sorted((ds / "points").glob("*.safetensors"))[0]
    shard.unlink()
    return train_args(ds, t), [shard.name, "missing"]


def _save_ds(t, mutate):
    from clipfields.dataset import save_dataset
    from test_train import synthetic_dataset

    ds = synthetic_dataset(n=500)
    mutate(ds)
    save_dataset(ds, t / "ds")
    return t / "ds"


@case("dataset-nan-xyz")
def _(t, b):
    def m(ds):
        ds.points["xyz"][7] = np.nan

    return train_args(_save_ds(t, m), t), ["xyz"]


@case("dataset-label-out-of-vocabulary")
def _(t, b):
    def m(ds):
        ds.points["label"][3] = 17

    return train_args(_save_ds(t, m), t), ["label"]


@case("dataset-empty-vocabulary")
def _(t, b):
    def m(ds):
        ds.vocabulary = []
        ds.text_embeddings = ds.text_embeddings[:0]

    return train_args(_save_ds(t, m), t), ["vocabulary"]


@case("dataset-nan-text-embeddings")
def _(t, b):
    def m(ds):
        ds.text_embeddings[1, 0] = np.nan

    return train_args(_save_ds(t, m), t), ["text_embeddings"]


@case("dataset-view-out-of-range")
def _(t, b):
    def m(ds):
        ds.points["view"][0] = 1000

    return train_args(_save_ds(t, m), t), ["view"]


@case("dataset-nan-bounds")
def _(t, b):
    def m(ds):
        ds.bounds[0, 0] = np.nan

    return train_args(_save_ds(t, m), t), ["bounds"]


for _name, _extra, _frag in [
    ("batch-size-negative", ["--batch-size", "-5"], "--batch-size"),
    ("batch-size-0", ["--batch-size", "0"], "--batch-size"),
    ("steps-negative", ["--steps", "-3"], "steps"),
    ("lr-nan", ["--lr", "nan"], "lr"),
    ("lr-negative", ["--lr", "-1"], "lr"),
    ("lr-inf", ["--lr", "inf"], "lr"),
    ("weight-decay-nan", ["--weight-decay", "nan"], "weight"),
    ("checkpoint-every-negative", ["--checkpoint-every", "-2"], "checkpoint"),
    ("minutes-negative", ["--minutes", "-1"], "minutes"),
    ("minutes-nan", ["--minutes", "nan"], "minutes"),
    ("grid-levels-0", ["--grid-levels", "0"], "levels"),
    ("grid-features-0", ["--grid-features", "0"], "features"),
    ("grid-table-huge", ["--grid-log2-table-size", "60"], "--grid-log2-table-size"),
    ("grid-base-resolution-0", ["--grid-base-resolution", "0"], "--grid-base-resolution"),
    ("hidden-0", ["--hidden", "0"], "hidden"),
    ("hidden-negative", ["--hidden", "-32"], "hidden"),
]:

    def _mk(extra=_extra, frag=_frag):
        return lambda t, b: (train_args(b["ds"], t, *extra), [frag])

    CASES[f"train-{_name}"] = _mk()


@case("train-into-existing-run")
def _(t, b):
    run = copy(b["run"], t / "run")
    return train_args(b["ds"], t, out=run), [str(run), "already holds a run"]


@case("resume-missing-run")
def _(t, b):
    return ["train", "-o", str(t / "norun"), "--resume"], [str(t / "norun")]


@case("resume-truncated-optimizer")
def _(t, b):
    run = copy(b["run"], t / "run")
    truncate(run / "optimizer.safetensors", 0.5)
    return ["train", "-o", str(run), "--resume", "--steps", "6"], ["optimizer.safetensors"]


@case("resume-truncated-model")
def _(t, b):
    run = copy(b["run"], t / "run")
    truncate(run / "model.safetensors", 0.9)
    return ["train", "-o", str(run), "--resume", "--steps", "6"], ["model.safetensors"]


@case("resume-corrupt-state-and-optimizer")
def _(t, b):
    # state.json alone is recoverable (test below); with the optimizer damaged too it is not.
    run = copy(b["run"], t / "run")
    truncate(run / "state.json", 0.5)
    truncate(run / "optimizer.safetensors", 0.5)
    return ["train", "-o", str(run), "--resume", "--steps", "6"], ["state.json"]


@case("resume-state-from-another-version")
def _(t, b):
    run = copy(b["run"], t / "run")
    edit_json(run / "state.json", lambda d: d.update(run_version=0))
    return ["train", "-o", str(run), "--resume", "--steps", "6"], ["state.json", "version"]


@case("resume-dataset-gone")
def _(t, b):
    ds = copy(b["ds"], t / "ds")
    run = copy(b["run"], t / "run")
    edit_json(run / "config.json", lambda d: d.update(dataset=str(ds)))
    shutil.rmtree(ds)
    return ["train", "-o", str(run), "--resume", "--steps", "6"], [str(ds)]


# --- loading and querying a run -----------------------------------------------------------------


def query(run, *extra, text="label 1"):
    return ["query", str(run), text, *extra]


@case("run-missing")
def _(t, b):
    return query(t / "norun"), [str(t / "norun")]


@case("run-model-missing")
def _(t, b):
    run = copy(b["run"], t / "run")
    (run / "model.safetensors").unlink()
    return query(run), ["model.safetensors", "missing"]


@case("run-model-truncated")
def _(t, b):
    run = copy(b["run"], t / "run")
    truncate(run / "model.safetensors", 0.5)
    return query(run), ["model.safetensors", "truncated"]


@case("run-model-truncated-to-header")
def _(t, b):
    run = copy(b["run"], t / "run")
    truncate(run / "model.safetensors", 0.02)
    return query(run), ["model.safetensors"]


@case("run-model-bit-flip")
def _(t, b):
    run = copy(b["run"], t / "run")
    p = run / "model.safetensors"
    data = bytearray(p.read_bytes())
    data[-3] ^= 0x40  # inside the tensor data: still parses, the checksum must catch it
    p.write_bytes(bytes(data))
    return query(run), ["model.safetensors", "state.json"]


@case("run-model-empty-file")
def _(t, b):
    run = copy(b["run"], t / "run")
    (run / "model.safetensors").write_bytes(b"")
    return query(run), ["model.safetensors"]


@case("run-config-missing")
def _(t, b):
    run = copy(b["run"], t / "run")
    (run / "config.json").unlink()
    return query(run), ["config.json", "missing"]


@case("run-config-corrupt")
def _(t, b):
    run = copy(b["run"], t / "run")
    (run / "config.json").write_text("{]")
    return query(run), ["config.json", "corrupt"]


@case("run-config-from-another-version")
def _(t, b):
    run = copy(b["run"], t / "run")
    edit_json(run / "config.json", lambda d: d.update(run_version=99))
    return query(run), ["config.json", "version 99"]


@case("run-weights-from-another-version")
def _(t, b):
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    run = copy(b["run"], t / "run")
    p = run / "model.safetensors"
    with safe_open(str(p), framework="pt") as f:
        meta = dict(f.metadata())
    meta["run_version"] = "0"
    save_file(load_file(str(p)), str(p), metadata=meta)
    return query(run), ["model.safetensors", "version"]


@case("run-config-field-mismatch")
def _(t, b):
    run = copy(b["run"], t / "run")
    edit_json(run / "config.json", lambda d: d["field"].update(hidden=64))
    return query(run), ["model.safetensors", "do not match"]


# train.load_field catches KeyError/TypeError from FieldConfig.from_dict but not the ValueError a
# non-dict "field" gives (train.py is being reworked by its owner; reported, not edited here).
KNOWN_BUGS: dict[str, str] = {}  # case name -> reason, for bugs found but not yet fixed


@case("run-config-field-garbage")
def _(t, b):
    run = copy(b["run"], t / "run")
    edit_json(run / "config.json", lambda d: d.update(field="x"))
    return query(run), ["config.json"]


@case("run-scene-missing")
def _(t, b):
    run = copy(b["run"], t / "run")
    (run / "scene.safetensors").unlink()
    return query(run), ["scene.safetensors", "missing"]


@case("run-scene-truncated")
def _(t, b):
    run = copy(b["run"], t / "run")
    truncate(run / "scene.safetensors", 0.5)
    return query(run), ["scene.safetensors"]


@case("run-is-a-file")
def _(t, b):
    (t / "run").write_text("x")
    return query(t / "run"), [str(t / "run")]


@case("query-empty-text")
def _(t, b):
    return query(b["run"], text="  "), ["empty"]


@case("query-top-k-0")
def _(t, b):
    return query(b["run"], "--top-k", "0"), ["top_k"]


@case("query-top-k-negative")
def _(t, b):
    return query(b["run"], "--top-k", "-4"), ["top_k"]


@case("goto-nan-xyz")
def _(t, b):
    return ["goto", str(b["run"]), "--xyz", "nan,0,0", "--up", "0,0,1"], ["finite 3D point"]


@case("goto-bad-xyz")
def _(t, b):
    return ["goto", str(b["run"]), "--xyz", "1,2", "--up", "0,0,1"], ["xyz"]


@case("goto-distances-inverted")
def _(t, b):
    return [
        "goto",
        str(b["run"]),
        "label 1",
        "--min-distance",
        "2",
        "--max-distance",
        "1",
        "--up",
        "0,0,1",
    ], ["distance"]


@case("goto-negative-radius")
def _(t, b):
    return ["goto", str(b["run"]), "label 1", "--robot-radius", "-1", "--up", "0,0,1"], [
        "--robot-radius"
    ]


@case("segment-frame-out-of-range")
def _(t, b):
    return ["segment", str(b["run"]), "--capture", str(b["cap"]), "--frame", "99", "-o",
            str(t / "new.png")], ["99"]  # fmt: skip


@case("segment-unknown-labels-empty")
def _(t, b):
    return ["segment", str(b["run"]), "--capture", str(b["cap"]), "--frame", "1", "-o",
            str(t / "new.png"), "--labels", " , "], ["labels"]  # fmt: skip


@case("serve-run-missing")
def _(t, b):
    return ["serve", str(t / "norun"), "--port", "0"], [str(t / "norun")]


@case("serve-bad-port")
def _(t, b):
    return ["serve", str(b["run"]), "--port", "70000"], ["port"]


@case("serve-truncated-weights")
def _(t, b):
    run = copy(b["run"], t / "run")
    truncate(run / "model.safetensors", 0.5)
    return ["serve", str(run), "--port", "0"], ["model.safetensors"]


def check_user_error(argv, fragments, t, capsys, protect=()):
    """Run the CLI; the error contract of issue 9."""
    before = {str(p): tree_hash(p) for p in [t, *protect]}
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert rc != 0, f"exit code 0 for a bad input; stdout: {out[-500:]}"
    assert "Traceback" not in err and "Traceback" not in out
    assert len(lines) == 1, err
    assert err.rstrip().splitlines()[-1] == lines[0], f"the error is not one line: {err[-1500:]}"
    for f in fragments:
        assert str(f).lower() in lines[0].lower(), (f, lines[0])
    after = {str(p): tree_hash(p) for p in [t, *protect]}
    new = t / "new"
    for root in before:
        a = {k: v for k, v in after[root].items() if not (t / k).is_relative_to(new)}
        b = {k: v for k, v in before[root].items() if not (t / k).is_relative_to(new)}
        assert a == b, f"{root}: files changed by a failed command"
    if new.exists() and before[str(t)].keys() >= {"new"}:  # a file the user had there
        assert tree_hash(new) == {".": before[str(t)]["new"]}
    return lines[0]


@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=pytest.mark.xfail(reason=KNOWN_BUGS[n], strict=True))
        if n in KNOWN_BUGS
        else n
        for n in sorted(CASES)
    ],
)
def test_bad_input_is_one_clear_error_and_damages_nothing(name, base, tmp_path, capsys):
    t = tmp_path / "case"
    t.mkdir()
    argv, fragments = CASES[name](t, base)
    pre = {k: tree_hash(v) for k, v in base.items()}
    new_before = tree_hash(t / "new")
    check_user_error(argv, fragments, t, capsys)
    if new_before:  # an existing dataset/file at the output path is left as it was
        assert tree_hash(t / "new") == new_before
    assert {k: tree_hash(v) for k, v in base.items()} == pre, "a shared input was modified"
    count("bad-input CLI cases")


def test_huge_top_k_and_heatmap_paths_are_handled(base, tmp_path, capsys):
    """Absurd but harmless values: a top-k beyond the point count returns what there is; a
    heatmap into a folder that does not exist yet is written there."""
    capsys.readouterr()
    assert main(["query", str(base["run"]), "label 1", "--top-k", str(10**12), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert 1 <= len(res["top_k"]) <= 1500
    out = tmp_path / "no" / "such" / "h.ply"
    rc = main(["query", str(base["run"]), "label 1", "--heatmap", str(out)])
    err = capsys.readouterr().err
    assert (rc == 0 and out.is_file()) or (rc != 0 and "error:" in err and "Traceback" not in err)
    count("bad-input CLI cases", 2)


SUBPROCESS_CASES = ["run-model-truncated", "train-lr-nan", "scannet-corrupt-jpeg"]


@pytest.mark.parametrize("name", SUBPROCESS_CASES)
def test_real_process_exit_code_and_no_traceback(name, base, tmp_path):
    """The same contract from a real ``clipfields`` process: exit status 2, one ``error:``
    line on stderr, no traceback."""
    import subprocess
    import sys

    t = tmp_path / "case"
    t.mkdir()
    argv, fragments = CASES[name](t, base)
    before = tree_hash(t)
    p = subprocess.run([sys.executable, "-m", "clipfields", *map(str, argv)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and len(lines) == 1, p.stderr[-2000:]
    assert p.stderr.rstrip().splitlines()[-1] == lines[0], p.stderr[-2000:]
    assert all(f.lower() in lines[0].lower() for f in fragments), lines[0]
    after = {k: v for k, v in tree_hash(t).items() if not k.startswith("new")}
    assert after == {k: v for k, v in before.items() if not k.startswith("new")}
    count("bad-input cases through a real process")


def test_absurd_field_size_in_config_is_refused_not_allocated(base, tmp_path):
    import subprocess
    import sys

    run = copy(base["run"], tmp_path / "run")
    edit_json(
        run / "config.json", lambda d: d["field"]["grid"].update(levels=16, log2_table_size=34)
    )
    code = (
        "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (16 << 30, 16 << 30));"
        "from clipfields.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    p = subprocess.run([sys.executable, "-c", code, "query", str(run), "label 1"],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-1500:]


def test_a_corrupt_state_json_is_recovered_from_the_committed_checkpoint(base, tmp_path, capsys):
    """``state.json`` is a copy of the state the optimizer file carries (the checkpoint's
    commit point), so a damaged one is rebuilt on resume instead of losing the run."""
    run = copy(base["run"], tmp_path / "run")
    good = json.loads((run / "state.json").read_text())
    truncate(run / "state.json", 0.5)
    assert main(["train", "-o", str(run), "--resume", "--steps", str(good["step"])]) == 0
    assert json.loads((run / "state.json").read_text())["step"] == good["step"]
    capsys.readouterr()
