"""``POST /observe``: new frames folded into the served run over HTTP (issue 27).

One copy of the two-capture room's first run (``conftest.room_first_run``, shared with
``test_update.py``) served with a token and tight observe limits; bad uploads (no token, too
large, too many frames, frames too big, malformed frames) change neither the run folder (a
listing with checksums) nor the answers; the room's second capture as one ``.npz`` upload
updates it, after which the moved chair is found at its new place and the plant is seen gone;
a second ``/observe`` while one runs gets 409; an exported memory answers 409.
"""

from __future__ import annotations

import hashlib
import io
import shutil
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clipfields.server import create_app, prepare_memory
from clipfields.update import UpdateConfig

TOKEN = "observe-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: The room's second capture: 24 frames of 128x96.
FRAMES = 24
LIMITS = {"max_observe_frames": 30, "max_pixels": 128 * 96, "max_body_bytes": 4 << 20}


def npz(frames, names, **override) -> bytes:
    """The ``/observe`` upload of ``frames`` (:class:`clipfields.frame.Frame`), arrays
    replaced by ``override`` (None: left out)."""
    arrays = {
        "rgb": np.stack([f.rgb for f in frames]),
        "depth": np.stack([f.depth for f in frames]),
        "K": frames[0].K,
        "pose": np.stack([f.pose for f in frames]),
        "labels": np.stack([f.labels["semantic"] for f in frames]).astype(np.uint16),
        "label_names": np.array(names),
    }
    arrays.update(override)
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: v for k, v in arrays.items() if v is not None})
    return buf.getvalue()


def listing(root) -> dict:
    """``{relative path: sha256}`` of every file under ``root`` (folders as ``"dir"``)."""
    return {str(p.relative_to(root)): ("dir" if p.is_dir() else
                                        hashlib.sha256(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*"))}  # fmt: skip


@pytest.fixture(scope="module")
def served(room_first_run, tmp_path_factory):
    """``(client, app, run folder, frames, label_names, layouts)``: a copy of the first run
    served with :data:`TOKEN` and :data:`LIMITS`."""
    import clipfields
    from clipfields.io import open_capture

    root, a, b = room_first_run
    run = tmp_path_factory.mktemp("observe") / "run"
    shutil.copytree(root / "run", run, ignore=shutil.ignore_patterns("dataset", "optimizer.*"))
    cap = open_capture(root / "cap2", load_labels=True)
    frames, names = list(cap), list(cap.label_names)
    names[0] = names[0] or "everything else"  # id 0: the everything-else class, any name
    app = create_app(prepare_memory(clipfields.load(run, progress=False)), token=TOKEN,
                     **LIMITS)  # fmt: skip
    with TestClient(app) as client:
        yield client, app, run, frames, names, (a, b)


def post(client, body: bytes, headers=AUTH):
    return client.post("/observe", files={"frames": ("frames.npz", body)}, headers=headers)


def answers(client) -> dict:
    return {t: client.post("/query", json={"text": t}, headers=AUTH).json()
            for t in ("chair", "potted plant")}  # fmt: skip


@pytest.mark.slow
def test_bad_uploads_change_nothing(served):
    """Each refused with a 4xx and a message saying what is wrong (naming the frame where one
    is); the run folder and the answers are as they were."""
    client, _, run, frames, names, _ = served
    before, said = listing(run), answers(client)
    good = npz(frames, names)
    r = post(client, good, headers={})
    assert r.status_code == 401 and "token" in r.json()["detail"]
    r = post(client, good, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 401

    def refused(body, status, *words):
        r = post(client, body)
        assert r.status_code == status, (r.status_code, r.text)
        detail = r.json()["detail"]
        assert all(w in detail for w in words), detail

    refused(np.random.default_rng(0).bytes(LIMITS["max_body_bytes"] + 1), 413, "limit")
    refused(npz(frames + frames[:7], names), 413, "31 frames", "max_observe_frames")
    big = [f.__class__(index=f.index, rgb=np.zeros((120, 160, 3), np.uint8),
                       depth=np.ones((120, 160), np.float32), K=f.K, pose=f.pose,
                       labels={"semantic": np.zeros((120, 160), np.int32)}) for f in frames[:2]]  # fmt: skip
    refused(npz(big, names), 413, "160x120", "max_pixels")
    refused(b"not a zip", 422, "frames.npz", "npz")
    refused(npz(frames, names, K=None), 422, "missing arrays ['K']")
    depth = np.stack([f.depth for f in frames])
    depth[5, 10, 10] = np.nan
    refused(npz(frames, names, depth=depth), 422, "frame 5", "NaN")
    pose = np.stack([f.pose for f in frames])
    pose[3, :3, :3] *= 2.0
    refused(npz(frames, names, pose=pose), 422, "frame 3")
    labels = np.stack([f.labels["semantic"] for f in frames]).astype(np.uint16)
    labels[7, 0, 0] = len(names) + 3
    refused(npz(frames, names, labels=labels), 422, "frame 7", "label_names")
    refused(npz(frames, names, rgb=np.stack([f.rgb for f in frames])[:-1]), 422, "rgb")
    assert listing(run) == before
    assert answers(client) == said


@pytest.mark.slow
def test_an_upload_of_the_second_capture_updates_the_served_memory(served):
    """200 with the update's counts; a second /observe while it runs gets 409; then the
    chair is found at its new place and the plant is seen gone; the memory served before
    (what a request in flight holds) still answers from the first run."""
    client, app, run, frames, names, (a, b) = served
    old = app.state.served[0]
    body = npz(frames, names)
    out = {}
    worker = threading.Thread(target=lambda: out.setdefault("r", post(client, body)))
    worker.start()
    t_end = time.monotonic() + 120
    while not app.state.updating and worker.is_alive() and time.monotonic() < t_end:
        time.sleep(0.01)
    second = post(client, body)
    worker.join(600)
    r = out["r"]
    assert r.status_code == 200, r.text
    assert second.status_code == 409 and "already running" in second.json()["detail"]
    res = r.json()
    assert res["update"] == 1 and res["carved"] > 0 and res["added"] > 0
    assert 0 < res["steps"] <= UpdateConfig().steps and res["seconds"] > 0  # it learnt
    assert res["kept"] + res["added"] == res["point_count"]
    assert client.get("/info", headers=AUTH).json()["point_count"] == res["point_count"]
    assert (run / "updates").is_dir()

    chair = client.post("/query", json={"text": "chair"}, headers=AUTH).json()
    assert chair["found"] and b.distance_to_class(np.array([chair["best"]]), "chair")[0] <= 0.05
    plant = client.post("/query", json={"text": "potted plant"}, headers=AUTH).json()
    assert plant["found"] is False and plant["seen_gone"]["label"] == "potted plant"
    assert a.distance_to_class(old.query("chair").best[None], "chair")[0] <= 0.05


@pytest.mark.slow
def test_an_exported_memory_answers_409(room_first_run, tmp_path):
    """A server of an exported memory refuses ``/observe`` before reading the frames."""
    import clipfields
    from clipfields.export import export_memory

    out = tmp_path / "mem"
    export_memory(room_first_run[0] / "run", out, progress=False)
    app = create_app(prepare_memory(clipfields.load(out, progress=False), warm=False))
    with TestClient(app) as client:
        r = post(client, b"anything")
    assert r.status_code == 409 and "cannot be updated" in r.json()["detail"]
