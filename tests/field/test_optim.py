"""TableAdam against torch.optim.Adam, lazy semantics, and exact resume."""

from __future__ import annotations

import pytest
import torch

from clipfields.field import cpp, optim
from clipfields.field.hashgrid import HashGrid, HashGridConfig
from clipfields.field.optim import TableAdam

HP = dict(lr=1e-2, betas=(0.9, 0.99), eps=1e-8, weight_decay=3e-3)


@pytest.fixture(params=["cpp", "torch"])
def backend(request, monkeypatch):
    """Run each test with the C++ step and with the pure-torch fallback."""
    if request.param == "torch":
        monkeypatch.setattr(optim, "_ext", lambda: None)
    else:
        cpp.load_extension()
    return request.param


def _grads(rows, feats, steps, dtype, seed=0, density=1.0):
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        gr = torch.randn(rows, feats, generator=g, dtype=dtype)
        if density < 1.0:
            keep = torch.rand(rows, generator=g) < density
            gr[~keep] = 0
        out.append(gr)
    return out


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-13), (torch.float32, 2e-6)])
def test_dense_equals_torch_adam(backend, dtype, tol):
    torch.manual_seed(0)
    p0 = torch.randn(64, 4, dtype=dtype)
    a = torch.nn.Parameter(p0.clone())
    b = torch.nn.Parameter(p0.clone())
    ours = TableAdam(a, lazy=False, **HP)
    ref = torch.optim.Adam([b], foreach=False, **HP)
    for gr in _grads(64, 4, 6, dtype, density=0.5):
        a.grad, b.grad = gr.clone(), gr.clone()
        ours.step()
        ref.step()
    torch.testing.assert_close(a.data, b.data, rtol=tol, atol=tol * 1e-2)
    st = ref.state[b]
    torch.testing.assert_close(ours.exp_avg, st["exp_avg"], rtol=tol, atol=tol * 1e-3)
    torch.testing.assert_close(ours.exp_avg_sq, st["exp_avg_sq"], rtol=tol, atol=tol * 1e-6)


def test_lazy_equals_dense_when_every_row_is_touched(backend):
    p0 = torch.randn(32, 8, dtype=torch.float64)
    a, b = torch.nn.Parameter(p0.clone()), torch.nn.Parameter(p0.clone())
    lazy, dense = TableAdam(a, lazy=True, **HP), TableAdam(b, lazy=False, **HP)
    for gr in _grads(32, 8, 5, torch.float64):
        a.grad, b.grad = gr.clone(), gr.clone()
        lazy.step()
        dense.step()
    torch.testing.assert_close(a.data, b.data, rtol=1e-14, atol=0)


def test_lazy_updates_only_touched_rows(backend):
    """Untouched rows keep parameter and moments; touched rows follow Adam with global t."""
    torch.manual_seed(1)
    p0 = torch.randn(50, 4, dtype=torch.float64)
    a = torch.nn.Parameter(p0.clone())
    opt = TableAdam(a, lazy=True, **HP)
    p, m, v = p0.clone(), torch.zeros_like(p0), torch.zeros_like(p0)
    lr, (b1, b2), eps, wd = HP["lr"], HP["betas"], HP["eps"], HP["weight_decay"]
    for t, gr in enumerate(_grads(50, 4, 5, torch.float64, seed=2, density=0.3), start=1):
        a.grad = gr.clone()
        opt.step()
        rows = (gr != 0).any(1)
        g = gr[rows] + wd * p[rows]
        m[rows] = b1 * m[rows] + (1 - b1) * g
        v[rows] = b2 * v[rows] + (1 - b2) * g * g
        mh, vh = m[rows] / (1 - b1**t), v[rows] / (1 - b2**t)
        p[rows] = p[rows] - lr * mh / (vh.sqrt() + eps * 1.0)
        assert opt.last_step_info["rows"] == int(rows.sum())
    # the reference folds eps with sqrt(bc2) the same way only approximately: tolerance
    torch.testing.assert_close(a.data, p, rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(opt.exp_avg, m, rtol=1e-12, atol=1e-15)
    untouched = torch.stack([(g == 0).all(1) for g in _grads(50, 4, 5, torch.float64, 2, 0.3)])
    never = untouched.all(0)
    assert never.any()
    assert torch.equal(a.data[never], p0[never])
    assert (opt.exp_avg[never] == 0).all() and (opt.exp_avg_sq[never] == 0).all()


def test_state_dict_resume_is_exact_with_safetensors(backend, tmp_path):
    from safetensors.torch import load_file, save_file

    grads = _grads(40, 4, 6, torch.float32, seed=5, density=0.5)
    p0 = torch.randn(40, 4)
    a = torch.nn.Parameter(p0.clone())
    full = TableAdam(a, **HP)
    for gr in grads:
        a.grad = gr.clone()
        full.step()

    b = torch.nn.Parameter(p0.clone())
    first = TableAdam(b, **HP)
    for gr in grads[:3]:
        b.grad = gr.clone()
        first.step()
    save_file(first.state_dict(), tmp_path / "opt.safetensors")
    c = torch.nn.Parameter(b.data.clone())
    resumed = TableAdam(c, lr=1.0, lazy=False)  # hyper-parameters come from the state
    resumed.load_state_dict(load_file(tmp_path / "opt.safetensors"))
    assert resumed.lazy and resumed.param_groups[0]["lr"] == HP["lr"]
    for gr in grads[3:]:
        c.grad = gr.clone()
        resumed.step()
    assert torch.equal(c.data, a.data)
    assert torch.equal(resumed.exp_avg_sq, full.exp_avg_sq)


def test_load_state_dict_rejects_wrong_shape():
    opt = TableAdam(torch.nn.Parameter(torch.zeros(4, 2)))
    sd = TableAdam(torch.nn.Parameter(torch.zeros(5, 2))).state_dict()
    with pytest.raises(ValueError, match="shape"):
        opt.load_state_dict(sd)
    with pytest.raises(ValueError, match="missing"):
        opt.load_state_dict({"step": torch.tensor(1)})


def test_with_cpp_grid_uses_kernel_rows_and_matches_scan():
    """The kernel's touched-row list gives the same update as scanning a torch-backend grad."""
    cfg = HashGridConfig(levels=5, features=8, log2_table_size=10, base_resolution=4)
    torch.manual_seed(0)
    g1 = HashGrid(cfg, backend="cpp")
    g2 = HashGrid(cfg, backend="torch")
    g1.table.data = g1.table.data.double()  # float64: Adam amplifies 1-ulp gradient differences
    g2.table.data = g1.table.data.clone()
    o1, o2 = TableAdam(g1.table, **HP), TableAdam(g2.table, **HP)
    for _ in range(4):
        x = torch.rand(200, 3, dtype=torch.float64) * 0.5
        go = torch.randn(200, cfg.out_dim, dtype=torch.float64)
        for grid, opt in ((g1, o1), (g2, o2)):
            opt.zero_grad()
            grid(x).backward(go)
            opt.step()
        assert o1.last_step_info["path"] == "cpp-rows"
        assert o2.last_step_info["path"] == "cpp-scan"
        assert o1.last_step_info["rows"] == o2.last_step_info["rows"]
        assert (g1.table.grad == 0).all()  # consume_grad: the step zeroed what it read
    torch.testing.assert_close(g1.table.data, g2.table.data, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(o1.exp_avg_sq, o2.exp_avg_sq, rtol=1e-10, atol=1e-24)


def test_zero_grad_in_place_then_accumulate():
    cfg = HashGridConfig(levels=3, features=2, log2_table_size=8, base_resolution=4)
    grid = HashGrid(cfg, backend="cpp")
    opt = TableAdam(grid.table, consume_grad=False, **HP)
    grid(torch.rand(30, 3)).sum().backward()
    opt.zero_grad(set_to_none=False)
    assert (grid.table.grad == 0).all()
    x = torch.rand(10, 3)
    grid(x).sum().backward()
    ref = HashGrid(cfg, backend="torch")
    ref.table.data.copy_(grid.table.data)
    ref(x).sum().backward()
    torch.testing.assert_close(grid.table.grad, ref.table.grad)
    assert cpp.touched_rows(grid.table).numel() == int((ref.table.grad != 0).any(1).sum())
