"""``Memory.segment`` (the library, not the server) on views that see nothing or whose
geometry is absurd (issue 17): an all-unknown answer, or one ClipFieldsError naming the
problem, never an IndexError or a KD-tree's "must be finite"."""

from __future__ import annotations

import numpy as np
import pytest

from clipfields.errors import ClipFieldsError
from conftest import count
from test_server import POSE, K, fast_memory


@pytest.fixture(scope="module")
def mem():
    return fast_memory()


@pytest.mark.parametrize("method", ["auto", "nearest", "field"])
def test_a_view_that_sees_nothing_is_all_unknown(mem, method):
    if method == "field":
        from clipfields.field import ClipField, FieldConfig, HashGridConfig

        grid = HashGridConfig(levels=2, features=2, log2_table_size=8, base_resolution=4)
        mem.field = ClipField(FieldConfig(grid=grid, hidden=8, text_dim=32, clip_dim=None,
                                          backend="torch"))  # fmt: skip
    for depth in (np.zeros((24, 32)), np.full((24, 32), np.nan), np.full((24, 32), -1.0)):
        r = mem.segment(depth, np.array(POSE), np.array(K), method=method)
        assert r.labels.shape == (24, 32) and (r.labels == -1).all()
        assert np.isnan(r.scores).all() and r.field_pixels == 0
        count("library: empty views")


TINY_F = [[1e-300, 0, 15.5], [0, 1e-300, 11.5], [0, 0, 1]]


@pytest.mark.parametrize(
    "depth, pose, K_, fragment",
    [
        (2.0, POSE, TINY_F, "fx=1e-300 pixels is implausibly small"),
        (2.0, [[1, 0, 0, 1e308], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], K, "implausibly far"),
        (2.0, [[1, 0, 0, np.nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], K, "NaN"),
        (2.0, POSE, [[np.inf, 0, 15.5], [0, 100, 11.5], [0, 0, 1]], "NaN or infinite"),
        (3e38, POSE, K, "back-project to points over"),
        (2e6, POSE, K, "back-project to points over"),
    ],
)
def test_absurd_geometry_is_a_user_error(mem, depth, pose, K_, fragment):
    with pytest.raises(ClipFieldsError, match=fragment):
        mem.segment(np.full((24, 32), depth, np.float32), np.array(pose), np.array(K_))
    count("library: absurd views")
