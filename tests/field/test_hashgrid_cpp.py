"""The C++ hash grid kernel against the PyTorch reference, and its reused gradient buffer."""

from __future__ import annotations

import pytest
import torch

from clipfields.field import cpp
from clipfields.field.hashgrid import HashGrid, HashGridConfig, hash_encode_reference

# 2 dense levels (R=1, 2: 8 and 27 rows <= 64) and 2 hashed ones (R=4, 8: 125, 729 > 64)
SMALL = HashGridConfig(levels=4, features=2, log2_table_size=6, base_resolution=1)


@pytest.fixture(scope="module")
def ext():
    return cpp.load_extension()


def _boundary_points(cfg: HashGridConfig, dtype) -> torch.Tensor:
    """Points at 0, 1, outside [0,1], and exactly on cell boundaries of every level."""
    g = torch.Generator().manual_seed(1)
    pts = [torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.0, 0.5], [-0.2, 1.3, 0.5]])]
    for r in cfg.resolutions():
        k = torch.randint(0, r + 1, (6, 3), generator=g).to(torch.float64) / r
        pts.append(k)
    pts.append(torch.rand(20, 3, generator=g, dtype=torch.float64))
    return torch.cat(pts).to(dtype)


def test_layout_has_dense_and_hashed_levels():
    _, _, dense = SMALL.level_layout()
    assert dense == [True, True, False, False]


def test_gradcheck_float64(ext):
    torch.manual_seed(0)
    offsets, _, _ = SMALL.level_layout()
    table = (torch.rand(offsets[-1], SMALL.features, dtype=torch.float64) - 0.5).requires_grad_()
    x = _boundary_points(SMALL, torch.float64)
    assert torch.autograd.gradcheck(lambda t: cpp.hash_encode(x, t, SMALL), (table,))


def test_float64_matches_reference_on_boundaries(ext):
    torch.manual_seed(0)
    offsets, _, _ = SMALL.level_layout()
    table = torch.randn(offsets[-1], SMALL.features, dtype=torch.float64, requires_grad=True)
    x = _boundary_points(SMALL, torch.float64)
    out = cpp.hash_encode(x, table, SMALL)
    ref = hash_encode_reference(x, table, SMALL)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    go = torch.randn_like(out)
    (g_ref,) = torch.autograd.grad(ref, table, go)
    out.backward(go)
    torch.testing.assert_close(table.grad, g_ref, rtol=1e-12, atol=1e-12)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm()).item()


def _check_float32_against_reference(cfg: HashGridConfig):
    torch.manual_seed(0)
    grid = HashGrid(cfg, backend="cpp")
    x = torch.rand(12544, 3)
    out = grid(x)
    ref = hash_encode_reference(x, grid.table, cfg)
    assert out.shape == (12544, cfg.out_dim) and out.dtype == torch.float32
    assert _rel(out, ref) < 1e-6
    assert (out - ref).abs().max().item() <= 1e-6 * ref.abs().max().item()
    go = torch.randn_like(out)
    (g_ref,) = torch.autograd.grad(ref, grid.table, go)
    out.backward(go)
    assert _rel(grid.table.grad, g_ref) < 1e-6
    # the touched-row list is exactly the rows with a non-zero gradient, ascending
    rows = cpp.touched_rows(grid.table)
    nz = (g_ref != 0).any(dim=1).nonzero().squeeze(1)
    assert torch.equal(rows, nz)


@pytest.mark.slow
def test_paper_config_float32_matches_reference(ext):
    """Batch 12,544 on the paper layout (3 dense + 15 hashed levels, 490 MiB table)."""
    assert HashGridConfig().level_layout()[2] == [True] * 3 + [False] * 15
    _check_float32_against_reference(HashGridConfig())


def test_float32_matches_reference_at_batch_12544(ext):
    """The paper's batch on a smaller table (2 dense + 6 hashed levels, 2**16 rows each)."""
    cfg = HashGridConfig(levels=8, log2_table_size=16)
    assert cfg.level_layout()[2] == [True] * 2 + [False] * 6
    _check_float32_against_reference(cfg)


def test_positions_get_no_gradient(ext):
    offsets, _, _ = SMALL.level_layout()
    table = torch.randn(offsets[-1], 2, requires_grad=True)
    x = torch.rand(5, 3, requires_grad=True)
    out = cpp.hash_encode(x, table, SMALL)
    with pytest.raises(RuntimeError, match="no gradient with respect to positions"):
        out.sum().backward()


def _grid_pair():
    torch.manual_seed(3)
    g = HashGrid(SMALL, backend="cpp")
    ref = HashGrid(SMALL, backend="torch")
    ref.table.data.copy_(g.table.data)
    return g, ref


def _close(a, b):
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-7)


def test_buffer_reuse_over_steps_is_exact(ext):
    """Reset path: table.grad is the kernel's buffer, and stale rows of the previous step are
    zeroed (batches of different sizes and places)."""
    g, ref = _grid_pair()
    st = None
    for step, n in enumerate([50, 7, 300, 1]):
        x = torch.rand(n, 3) * (0.3 if step % 2 else 1.0)
        go = torch.randn(n, SMALL.out_dim)
        g.table.grad = None
        ref.table.grad = None
        g(x).backward(go)
        ref(x).backward(go)
        _close(g.table.grad, ref.table.grad)
        st = cpp.grad_state(g.table)
        assert st.is_buffer(g.table.grad)  # no copy: autograd kept the buffer view
    assert st is not None


def test_gradient_accumulation_and_two_uses_in_one_graph(ext):
    g, ref = _grid_pair()
    x1, x2, x3 = torch.rand(40, 3), torch.rand(30, 3), torch.rand(20, 3)
    # two forwards in one graph, then a second backward accumulating on top
    (g(x1).sum() + 2 * g(x2).sum()).backward()
    (ref(x1).sum() + 2 * ref(x2).sum()).backward()
    _close(g.table.grad, ref.table.grad)
    g(x3).pow(2).sum().backward()
    ref(x3).pow(2).sum().backward()
    _close(g.table.grad, ref.table.grad)
    rows = cpp.touched_rows(g.table)
    nz = (ref.table.grad != 0).any(dim=1).nonzero().squeeze(1)
    assert torch.equal(rows, nz)


def test_in_place_edits_of_grad_are_respected(ext):
    """zero_grad(set_to_none=False) and an in-place scale: the next backward stays exact."""
    g, ref = _grid_pair()
    x = torch.rand(60, 3)
    g(x).sum().backward()
    ref(x).sum().backward()
    g.table.grad.mul_(0.5)  # e.g. gradient clipping
    ref.table.grad.mul_(0.5)
    assert cpp.touched_rows(g.table) is None  # version counter moved: rows no longer trusted
    y = torch.rand(10, 3)
    g(y).sum().backward()  # accumulates onto the scaled gradient
    ref(y).sum().backward()
    _close(g.table.grad, ref.table.grad)
    g.table.grad.zero_()
    ref.table.grad.zero_()
    z = torch.rand(5, 3) * 0.1
    g(z).sum().backward()
    ref(z).sum().backward()
    _close(g.table.grad, ref.table.grad)
    g.table.grad = None
    ref.table.grad = None
    g(y).sum().backward()  # reset after untrusted rows: full re-zero
    ref(y).sum().backward()
    _close(g.table.grad, ref.table.grad)


def test_autograd_grad_returns_fresh_tensors(ext):
    g, ref = _grid_pair()
    x1, x2 = torch.rand(40, 3), torch.rand(40, 3)
    (a,) = torch.autograd.grad(g(x1).sum(), g.table)
    (b,) = torch.autograd.grad(g(x2).sum(), g.table)
    (ra,) = torch.autograd.grad(ref(x1).sum(), ref.table)
    (rb,) = torch.autograd.grad(ref(x2).sum(), ref.table)
    _close(a, ra)
    _close(b, rb)


def test_nan_and_out_of_range_positions_stay_in_table(ext):
    offsets, _, _ = SMALL.level_layout()
    table = torch.randn(offsets[-1], 2)
    x = torch.tensor([[float("nan"), 0.5, 2.0], [-5.0, 0.5, 1.0]])
    out = cpp.hash_encode(x, table, SMALL)
    ref = hash_encode_reference(torch.tensor([[0.0, 0.5, 1.0], [0.0, 0.5, 1.0]]), table, SMALL)
    torch.testing.assert_close(out, ref)


def test_runtime_feature_count(ext):
    """F outside the specialised set (1, 2, 4, 8, 16) goes through the generic kernel."""
    cfg = HashGridConfig(levels=3, features=3, log2_table_size=9, base_resolution=4)
    offsets, _, _ = cfg.level_layout()
    table = torch.randn(offsets[-1], 3, dtype=torch.float64, requires_grad=True)
    x = torch.rand(100, 3, dtype=torch.float64)
    out = cpp.hash_encode(x, table, cfg)
    ref = hash_encode_reference(x, table, cfg)
    torch.testing.assert_close(out, ref)
    go = torch.randn_like(out)
    (gr,) = torch.autograd.grad(ref, table, go)
    out.backward(go)
    torch.testing.assert_close(table.grad, gr)


def test_build_dir_is_keyed_by_source(ext):
    d = cpp.build_dir()
    assert d.parent.name == "torch_extensions" and len(d.name) == 16
    assert (d / "clipfields_hashgrid.so").exists()


def test_a_built_module_loads_without_torchs_loader(ext):
    """Once built, the module is imported from its folder as it is: torch's loader, whose build
    file names the building venv's include paths and so rebuilt for every new venv (~30 s of
    each clean-clone CI), is not asked again; the kernel it gives computes the same encoding."""
    import subprocess
    import sys

    d = cpp.build_dir()
    assert (d / cpp.BUILT_MARK).is_file()
    code = (
        "import torch, torch.utils.cpp_extension as ce\n"
        "def refuse(*a, **k): raise SystemExit('torch load called')\n"
        "ce.load = refuse\n"
        "from clipfields.field import HashGrid, HashGridConfig, cpp\n"
        "from clipfields.field.hashgrid import hash_encode_reference\n"
        "cfg = HashGridConfig(levels=4, log2_table_size=10)\n"
        "g = HashGrid(cfg, backend='cpp'); x = torch.rand(64, 3)\n"
        "torch.testing.assert_close(g(x), hash_encode_reference(x, g.table, cfg))\n"
        "print('loaded', cpp.load_extension().__file__)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr[-2000:]
    assert p.stdout.split() == ["loaded", str(d / "clipfields_hashgrid.so")], p.stdout


def test_a_damaged_built_module_is_built_again(tmp_path):
    """A marked module that no longer imports (a truncated file) is not taken: the mark goes
    and torch's loader builds it again."""
    (tmp_path / "clipfields_hashgrid.so").write_bytes(b"\x7fELF truncated")
    (tmp_path / cpp.BUILT_MARK).write_text("{}")
    assert cpp._load_built(tmp_path) is None
    assert not (tmp_path / cpp.BUILT_MARK).exists()
    assert cpp._load_built(tmp_path) is None  # unmarked: not taken either


def test_a_baton_left_by_a_killed_build_does_not_hang_the_next_load(ext):
    """A process killed while torch built or checked the extension leaves torch's ``lock``
    file in the build folder; torch alone would make every later start wait on it forever (a
    cancelled CI run did). The next load removes it, under the flock a dead holder cannot keep."""
    import fcntl
    import subprocess
    import sys

    d = cpp.build_dir()
    with open(d / ".clipfields-build.lock", "a") as f:  # as a builder holding it would, then dies
        fcntl.flock(f, fcntl.LOCK_EX)
        (d / cpp.TORCH_BATON).touch()
    code = "from clipfields.field import cpp; cpp.load_extension(); print('loaded')"
    # (the timeout only turns a hang into a failure)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0 and p.stdout.strip() == "loaded", p.stderr[-2000:]
    assert not (d / cpp.TORCH_BATON).exists()


def test_auto_backend_picks_cpp(ext):
    assert HashGrid(SMALL, backend="auto").backend == "cpp"


def test_missing_compiler_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(cpp, "_ext", None)
    monkeypatch.setattr(cpp, "_ext_error", None)
    monkeypatch.setenv("CXX", "no-such-compiler-for-clipfields")
    with pytest.raises(cpp.ExtensionBuildError, match=r"no C\+\+ compiler"):
        cpp.load_extension()
    with pytest.raises(cpp.ExtensionBuildError):  # remembered, not retried
        cpp.load_extension()


def test_use_hugepages_keeps_values_and_identity(ext):
    grid = HashGrid(SMALL, backend="cpp")
    before = grid.table.detach().clone()
    param = grid.table
    cpp.use_hugepages_(grid.table)  # True or False depending on the kernel's THP mode
    assert grid.table is param and torch.equal(grid.table.detach(), before)
    x = torch.rand(10, 3)
    torch.testing.assert_close(grid(x), hash_encode_reference(x, grid.table, SMALL))


@pytest.mark.parametrize("features", [8, 3])
def test_gather_rows_is_the_sum_of_the_gathered_rows(ext, features):
    import numpy as np

    rng = np.random.default_rng(0)
    table = torch.from_numpy(rng.standard_normal((1000, features), dtype=np.float32))
    idx = torch.from_numpy(rng.integers(0, 1000, 5000))
    want = table.numpy().astype(np.float64)[idx.numpy()].sum(axis=0)
    for d in (0, 64):  # with and without software prefetch
        got = cpp.gather_rows(table, idx, d)
        assert got.dtype == torch.float64 and got.shape == (features,)
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-9)
    assert torch.equal(cpp.gather_rows(table, idx[:0]), torch.zeros(features, dtype=torch.float64))


def test_gather_rows_rejects_bad_inputs_clearly(ext):
    table = torch.rand(10, 8)
    with pytest.raises(RuntimeError, match="index 10 at position 2 is out of range.*10 rows"):
        cpp.gather_rows(table, torch.tensor([0, 9, 10, 3]))
    with pytest.raises(RuntimeError, match="index -1 at position 0 is out of range"):
        cpp.gather_rows(table, torch.tensor([-1]))
    with pytest.raises(RuntimeError, match="indices must be int64"):
        cpp.gather_rows(table, torch.tensor([0, 1], dtype=torch.int32))
    with pytest.raises(RuntimeError, match="table must be float32"):
        cpp.gather_rows(table.double(), torch.tensor([0, 1]))
    with pytest.raises(RuntimeError, match="contiguous"):
        cpp.gather_rows(torch.rand(8, 10).t(), torch.tensor([0, 1]))
    with pytest.raises(RuntimeError, match="contiguous 1-D"):
        cpp.gather_rows(table, torch.zeros(2, 2, dtype=torch.int64))


def test_level_offsets_are_line_aligned_and_old_layouts_still_load():
    """Level offsets start on a 64-byte line (2 rows of 8 float32), so the corners h and h^1 of
    a hashed level share a line; configs saved before the padding (no ``line_align`` key) keep
    the unpadded layout, so old runs still load."""
    from clipfields.field import FieldConfig

    cfg = HashGridConfig()
    offsets, sizes, dense = cfg.level_layout()
    assert all(o % 2 == 0 for o in offsets)
    assert sizes[:3] == [17**3, 33**3, 65**3] and sizes[3:] == [1 << 20] * 15
    pads = [b - a - n for a, b, n in zip(offsets, offsets[1:], sizes, strict=False)]
    assert pads == [1, 1, 1] + [0] * 15  # odd dense levels get one padding row each
    old = FieldConfig.from_dict({"grid": {k: v for k, v in cfg.__dict__.items()
                                          if k != "line_align"}}).grid  # fmt: skip
    assert old.line_align is False
    assert old.level_layout()[0][-1] == sum(sizes) == offsets[-1] - 3
    assert FieldConfig.from_dict(FieldConfig().to_dict()).grid.level_layout()[0] == offsets
    # F=2 (8-byte rows): offsets on multiples of 8 rows
    small = HashGridConfig(levels=6, features=2, log2_table_size=14, base_resolution=16,
                           per_level_scale=1.6)  # fmt: skip
    assert all(o % 8 == 0 for o in small.level_layout()[0])
    # a row size that does not divide 64 bytes: no padding
    assert HashGridConfig(features=3).align_rows() == 1


def test_padding_rows_never_get_a_gradient(ext):
    cfg = HashGridConfig(levels=4, features=8, log2_table_size=12, base_resolution=3)
    offsets, sizes, _ = cfg.level_layout()
    pad = [r for a, b, n in zip(offsets, offsets[1:], sizes, strict=False) for r in range(a + n, b)]
    assert pad, "this layout must have padding rows"
    table = torch.randn(offsets[-1], 8, dtype=torch.float64, requires_grad=True)
    x = torch.rand(4000, 3, dtype=torch.float64)
    cpp.hash_encode(x, table, cfg).square().sum().backward()
    assert torch.all(table.grad[pad] == 0)
    ref = torch.randn(offsets[-1], 8, dtype=torch.float64, requires_grad=True)
    with torch.no_grad():
        ref.copy_(table)
    hash_encode_reference(x, ref, cfg).square().sum().backward()
    torch.testing.assert_close(table.grad, ref.grad)
