"""The labelling-on-Ray benchmark (``python -m benchmarks.ray_label``): its LabelMe input reads
back, the cluster estimate follows its formula, and (slow) ``--quick`` runs end to end with the
published numbers consistent with each other (no timing thresholds)."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import ray_label as bench
from clipfields.frame import Frame
from clipfields.labels.labelme import LabelMeSource


def test_the_labelme_input_gives_two_halves(tmp_path):
    src = LabelMeSource(bench.write_labelme(tmp_path / "lm", [0, 20]))
    assert src.frames == [0, 20]
    h, w = bench.H, bench.W
    frame = Frame(rgb=np.zeros((h, w, 3), np.uint8), depth=np.ones((h, w), np.float32),
                  K=np.eye(3), pose=np.eye(4), index=20)  # fmt: skip
    insts = src(frame)
    assert [i.label for i in insts] == ["left", "right"]
    left, right = (i.mask.astype(bool) for i in insts)
    assert not (left & right).any() and (left | right).all()


def test_the_estimate_is_amdahl_with_a_serial_builder():
    est = bench.estimate(0.1, 0.05, 0.02, 10, (1, 2, 100))
    # a chunk: 10 frames x 0.1 s + 0.05 s on a worker; the builder writes it in 0.02 s
    assert [e["frames_per_s"] for e in est] == [pytest.approx(10 / 1.05, abs=0.05),
                                                pytest.approx(20 / 1.05, abs=0.05), 500.0]  # fmt: skip
    assert [e["bound"] for e in est] == ["workers", "workers", "builder"]


@pytest.mark.slow
def test_quick_run_is_consistent(capsys):
    assert bench.main(["--quick"]) == 0
    out = capsys.readouterr().out
    import json

    res = json.loads(out[: out.index("\nCPU: ")])
    for k in ("clip_local", "clip_ray2", "near_free_local", "near_free_ray1"):
        r = res[k]
        assert r["frames"] == 20 and r["points"] > 0
        assert r["frames_per_s"] == pytest.approx(r["frames"] / r["label_s"], rel=0.02)
    assert res["clip_local"]["points"] == res["clip_ray2"]["points"]
    assert res["clip_ray2"]["ray"] == {"workers": 2, "restarted_workers": 0}
    assert res["near_free_ray1"]["chunks"] == 10
    a, b = res["near_free_local"], res["near_free_ray1"]
    assert res["overhead_ms_per_chunk"] == pytest.approx(
        1e3 * (b["label_s"] - a["label_s"]) / 10, abs=0.02
    )
    assert "overhead" in out and "estimate (after start-up)" in out
