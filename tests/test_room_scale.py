"""Room scale, end to end on the generated apartment (tests/scenes/apartment.py): build, train,
load the compact store, ask for every class by its name, export, ask again."""

from __future__ import annotations

import numpy as np
import pytest

import clipfields
from clipfields.dataset import BuildConfig, build_dataset
from clipfields.export import export_memory
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.train import TrainConfig, train
from scenes.apartment import APARTMENT_CLASSES, write_apartment

#: A mid-size field and a short run: enough for 25 classes on 30 labelled views (settings tried
#: on this scene once, 400 steps: every class query landed on its class; not a tuned result).
FIELD = FieldConfig(
    grid=HashGridConfig(levels=12, features=4, log2_table_size=18), hidden=128,
    text_dim=384, clip_dim=None,
)  # fmt: skip


@pytest.mark.slow
def test_every_class_of_the_apartment_is_found_by_name(tmp_path):
    capture = tmp_path / "apartment"
    apt = write_apartment(capture, frames=120, width=192, height=144, seed=0)
    cfg = BuildConfig(labels="gt", label_frames=list(range(0, 120, 4)), text_encoder="minilm",
                      clip="none")  # fmt: skip
    res = build_dataset(capture, tmp_path / "ds", cfg, progress=False)
    s = res.summary
    print(f"apartment: {s['frames']} frames, {s['scene_points']} scene points at "
          f"{cfg.voxel_size} m, {s['points']} labelled points, {len(s['labels'])} labels")  # fmt: skip
    assert set(s["labels"]) == set(APARTMENT_CLASSES[1:])  # every class is labelled
    assert 200_000 < s["scene_points"] < 1_000_000
    train(tmp_path / "ds", tmp_path / "run", TrainConfig.preset("fast", steps=400,
          checkpoint_every=0), FIELD, progress=False)  # fmt: skip
    mem = clipfields.load(tmp_path / "run", progress=False)
    h = mem.store.heads["semantic"]
    assert h.codes.dtype == np.int8 and h.dims < h.dim  # the compact store answers
    misses, answers = [], {}
    for name in APARTMENT_CLASSES[1:]:
        r = mem.query(name)
        got = apt.class_at(r.best[None])[0]
        answers[name] = r
        print(f"{name:16s} -> {APARTMENT_CLASSES[got] if got >= 0 else '-':16s} "
              f"score {r.score:.3f} at {np.round(r.best, 2)}")  # fmt: skip
        if got != APARTMENT_CLASSES.index(name):
            misses.append(name)
    assert not misses, f"queries that missed their class: {misses}"
    # the exported memory answers the same
    export_memory(tmp_path / "run", tmp_path / "mem", progress=False)
    exp = clipfields.load(tmp_path / "mem")
    for name, r in answers.items():
        e = exp.query(name)
        assert e.best_index == r.best_index, name
        np.testing.assert_array_equal(e.scores, r.scores)
