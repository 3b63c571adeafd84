"""The fused head+loss (both forms) equals plain autograd through the head and the loss."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.limits import heads_flops
from clipfields.field import fused
from clipfields.field.fused import choose_form, form_flops, fused_contrastive_loss
from clipfields.field.losses import contrastive_loss
from clipfields.field.model import mlp_head


def _case(seed, B, d_in, H, D, K, dtype=torch.float64, p_none=0.0):
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    head = mlp_head(d_in, H, D).to(dtype)
    x = torch.rand(B, d_in, generator=g, dtype=dtype)
    bank = torch.randn(K, D, generator=g, dtype=dtype)
    target = torch.randint(0, K, (B,), generator=g)
    if p_none:
        target[torch.rand(B, generator=g) < p_none] = -1
    weight = torch.rand(B, generator=g, dtype=dtype)
    return head, x, bank, target, weight


def _no_relu_kinks(head) -> None:
    """Make every first-layer pre-activation at least 0.1 away from 0 for inputs in [0, 1]
    (half the units on, half off), so float32 and float64 agree on the ReLU masks: otherwise a
    pre-activation within rounding of 0 flips its unit's mask between two computations and
    moves the input gradient by ~1e-2 (the plain float32 path against float64 alike)."""
    with torch.no_grad():
        w = head[0].weight
        s = torch.where(torch.arange(w.shape[0]) % 2 == 0, 1.0, -1.0).to(w.dtype)
        w.abs_().mul_(s[:, None])
        head[0].bias.copy_(0.1 * s)


def _loss_and_grads(head, x, bank, target, weight, scale, form):
    """Loss and gradients of (x, W1, b1, W2, b2, log scale); ``form`` "plain" is autograd
    through ``head(x)`` and :func:`contrastive_loss`."""
    head.zero_grad(set_to_none=True)
    xx = x.clone().requires_grad_()
    log_s = torch.tensor(math.log(scale), dtype=x.dtype, requires_grad=True)
    if form == "plain":
        loss = contrastive_loss(head(xx), bank, target, weight, log_s.exp())
    else:
        loss = fused_contrastive_loss(xx, head, bank, target, weight, log_s.exp(), form=form)
    loss.backward()
    grads = [xx.grad] + [p.grad for p in head.parameters()] + [log_s.grad]
    grads = [torch.zeros(()) if g is None else g for g in grads]
    return loss.detach(), grads


def _assert_same(a, b, rtol):
    """Every tensor of ``a`` equals ``b``'s within ``rtol`` of the latter's largest entry (or
    of 1e-4, for a gradient that is zero but for rounding: e.g. every gradient with D = 1)."""
    (la, ga), (lb, gb) = a, b
    assert float(la) == pytest.approx(float(lb), rel=rtol, abs=1e-12)
    names = ["x", "W1", "b1", "W2", "b2", "log_scale"]
    for name, u, v in zip(names, ga, gb, strict=True):
        scale = max(float(v.abs().max()), 1e-4)
        err = float((u - v).abs().max()) / scale
        assert err <= rtol, f"{name}: relative error {err:.2e}"


@pytest.mark.parametrize("form", ["gram", "direct"])
@pytest.mark.parametrize("p_none", [0.0, 0.3])
def test_fused_equals_plain_autograd_float64(form, p_none):
    head, x, bank, target, weight = _case(0, 300, 12, 10, 14, 6, p_none=p_none)
    for scale in (1.0, 14.28, 100.0):
        want = _loss_and_grads(head, x, bank, target, weight, scale, "plain")
        got = _loss_and_grads(head, x, bank, target, weight, scale, form)
        assert all(float(g.abs().max()) > 0 for g in want[1])  # every gradient is exercised
        _assert_same(got, want, 1e-10)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    B=st.integers(1, 50),
    H=st.integers(1, 12),
    D=st.integers(2, 12),  # (D = 1: a constant loss, every gradient 0 but for rounding)
    K=st.integers(1, 6),
    p_none=st.sampled_from([0.0, 0.4]),
    form=st.sampled_from(["gram", "direct"]),
    scale=st.floats(0.5, 100.0),
)
def test_fused_equals_plain_on_random_shapes(seed, B, H, D, K, p_none, form, scale):
    head, x, bank, target, weight = _case(seed, B, 5, H, D, K, p_none=p_none)
    want = _loss_and_grads(head, x, bank, target, weight, scale, "plain")
    got = _loss_and_grads(head, x, bank, target, weight, scale, form)
    _assert_same(got, want, 1e-9)


@pytest.mark.parametrize("form", ["gram", "direct"])
def test_fused_equals_plain_float32_at_the_papers_widths(form):
    """The paper's head (144 -> 600 -> 768, 40 labels) in float32 on 2,048 points: float
    tolerance against plain float32 autograd, and both close to the float64 truth."""
    head, x, bank, target, weight = _case(1, 2048, 144, 600, 768, 40, dtype=torch.float32)
    _no_relu_kinks(head)
    with torch.no_grad():  # trained-like outputs: a bias as large as the rest
        head[2].bias.mul_(10.0)
    want = _loss_and_grads(head, x, bank, target, weight, 14.28, "plain")
    got = _loss_and_grads(head, x, bank, target, weight, 14.28, form)
    _assert_same(got, want, 2e-5)
    truth = _loss_and_grads(copy.deepcopy(head).double(), x.double(), bank.double(), target,
                            weight.double(), 14.28, "plain")  # fmt: skip
    _assert_same(got, truth, 2e-5)


def _cancelling_case(n_cancel=4, dtype=torch.float32):
    """A head whose bias nearly cancels ``W2 h`` on the first ``n_cancel`` points (their
    ``|p|`` ~1e-3 of ``|W2 h|``): the Gram identity loses precision there."""
    head, x, bank, target, weight = _case(2, 256, 12, 16, 24, 5, dtype=dtype)
    _no_relu_kinks(head)
    with torch.no_grad():
        x[:n_cancel] = x[0]
        pre = head[2](head[1](head[0](x[:1])))[0] - head[2].bias
        noise = torch.randn(24, generator=torch.Generator().manual_seed(3), dtype=dtype)
        head[2].bias.copy_(-pre + 1e-3 * pre.norm() * noise / noise.norm())
    return head, x, bank, target, weight


def _errors(a, truth) -> list[float]:
    pairs = zip(a[1], truth[1], strict=True)
    return [float((u.double() - v).abs().max() / v.abs().max()) for u, v in pairs]


def test_gram_form_recomputes_cancelling_rows(monkeypatch):
    """Where ``|p|`` is ~1e-3 of ``|W2 h|`` float32 itself loses digits (plain autograd is
    ~3e-5 off the float64 truth): the Gram form must lose no more than that, and does so only
    thanks to the recomputed rows (without them it is ~100x further off)."""
    head, x, bank, target, weight = _cancelling_case()
    truth = _loss_and_grads(copy.deepcopy(head).double(), x.double(), bank.double(), target,
                            weight.double(), 14.28, "plain")  # fmt: skip
    plain = _errors(_loss_and_grads(head, x, bank, target, weight, 14.28, "plain"), truth)
    gram = _errors(_loss_and_grads(head, x, bank, target, weight, 14.28, "gram"), truth)
    assert all(g <= 2 * p + 1e-6 for g, p in zip(gram, plain, strict=True)), (gram, plain)
    monkeypatch.setattr(fused, "CANCELLATION_RATIO", 0.0)
    unguarded = _errors(_loss_and_grads(head, x, bank, target, weight, 14.28, "gram"), truth)
    assert max(unguarded) > 20 * max(plain), (unguarded, plain)


@pytest.mark.parametrize("form", ["gram", "direct"])
def test_degenerate_batches_give_zero_loss_and_gradients(form):
    head, x, bank, _, weight = _case(4, 20, 6, 5, 7, 3)
    for target in (torch.full((20,), 2), torch.full((20,), -1)):  # one label; no target
        loss, grads = _loss_and_grads(head, x, bank, target, weight, 14.28, form)
        assert float(loss) == 0.0
        assert all(float(g.abs().max()) == 0.0 for g in grads)


def test_form_choice_and_counts():
    B = 12544
    # the paper's semantic head (40 labels): the Gram form, ~0.58 of the plain FLOPs
    assert choose_form(B, 144, 600, 768, 40) == "gram"
    g, p = form_flops(B, 144, 600, 768, 40, "gram"), form_flops(B, 144, 600, 768, 40, "plain")
    assert 0.5 < g / p < 0.65
    # the visual head with one target per view: 300 views direct, 15 views Gram
    assert choose_form(B, 144, 600, 512, 300) == "direct"
    assert choose_form(B, 144, 600, 512, 15) == "gram"
    # the plain count is the bench's plain heads count plus the loss's two [B,D]x[D,U] GEMMs
    assert p == heads_flops(B, [768], 600, 144) + 2 * 2 * B * 768 * 40
    with pytest.raises(ValueError):
        form_flops(B, 144, 600, 768, 40, "other")


def test_backward_runs_once():
    head, x, bank, target, weight = _case(5, 30, 6, 5, 7, 3)
    loss = fused_contrastive_loss(x.requires_grad_(), head, bank, target, weight, 14.0)
    loss.backward(retain_graph=True)
    with pytest.raises(RuntimeError, match="runs once"):
        loss.backward()
