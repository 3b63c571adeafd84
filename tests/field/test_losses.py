"""The fast (unique-target) InfoNCE loss equals the batch-by-batch formula, and is bounded."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from clipfields.field.losses import (
    contrastive_loss,
    contrastive_loss_naive,
    instance_loss,
    semantic_loss,
    visual_loss,
)


def _batch(seed, B, K, D, p_none=0.0):
    g = torch.Generator().manual_seed(seed)
    pred = torch.randn(B, D, generator=g, dtype=torch.float64)
    bank = torch.randn(K, D, generator=g, dtype=torch.float64)
    target = torch.randint(0, K, (B,), generator=g)
    if p_none:
        target[torch.rand(B, generator=g) < p_none] = -1
    weight = torch.rand(B, generator=g, dtype=torch.float64)
    return pred, bank, target, weight


def _by_hand(pred, bank, target, weight, scale):
    """Literal per-point loops over the paper's formula (no vectorisation at all)."""
    f = F.normalize(pred, dim=-1)
    T = F.normalize(bank, dim=-1)
    total, n = 0.0, 0
    for i in range(len(target)):
        if target[i] < 0:
            continue
        n += 1
        num = math.exp(float(f[i] @ T[target[i]]) * scale)
        # the positive once, then every valid point with another target
        den = num + sum(
            math.exp(float(f[i] @ T[target[j]]) * scale)
            for j in range(len(target))
            if target[j] >= 0 and target[j] != target[i]
        )
        total += -float(weight[i]) * math.log(num / den)
    return total / max(n, 1)


def test_matches_literal_formula():
    pred, bank, target, weight = _batch(0, 13, 4, 5, p_none=0.2)
    for scale in (1.0, 14.28, 100.0):
        fast = contrastive_loss(pred, bank, target, weight, scale)
        assert float(fast) == pytest.approx(_by_hand(pred, bank, target, weight, scale), rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    B=st.integers(1, 40),
    K=st.integers(1, 7),
    D=st.integers(1, 9),
    p_none=st.sampled_from([0.0, 0.3]),
    scale=st.floats(0.5, 100.0),
)
def test_fast_equals_naive_values_and_gradients(seed, B, K, D, p_none, scale):
    pred, bank, target, weight = _batch(seed, B, K, D, p_none)
    outs, grads = [], []
    for fn in (contrastive_loss, contrastive_loss_naive):
        p = pred.clone().requires_grad_()
        s = torch.tensor(math.log(scale), dtype=torch.float64, requires_grad=True)
        loss = fn(p, bank, target, weight, s.exp())
        loss.backward()
        outs.append(loss.detach())
        grads.append((p.grad.clone(), s.grad.clone()))
        per = fn(pred, bank, target, weight, scale, reduction="none")
        outs.append(per)
    torch.testing.assert_close(outs[0], outs[2], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(outs[1], outs[3], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-9, atol=1e-11)


def test_confidence_weights_each_point():
    pred, bank, target, weight = _batch(1, 20, 3, 6)
    per_w = contrastive_loss(pred, bank, target, weight, 10.0, reduction="none")
    per_1 = contrastive_loss(pred, bank, target, torch.ones_like(weight), 10.0, reduction="none")
    torch.testing.assert_close(per_w, per_1 * weight)
    zero = contrastive_loss(pred, bank, target, torch.zeros_like(weight), 10.0)
    assert float(zero) == 0.0
    # the naive oracle weighs the same way
    torch.testing.assert_close(
        contrastive_loss_naive(pred, bank, target, weight, 10.0, reduction="none"), per_w
    )


def test_single_label_batch_contributes_zero_with_zero_grad():
    pred, bank, _, weight = _batch(2, 9, 3, 4)
    target = torch.full((9,), 2)
    for fn in (contrastive_loss, contrastive_loss_naive):
        p = pred.clone().requires_grad_()
        loss = fn(p, bank, target, weight, 14.0)
        loss.backward()
        assert float(loss.detach()) == 0.0
        assert torch.count_nonzero(p.grad) == 0


def test_no_targets_at_all_is_zero():
    pred, bank, _, weight = _batch(3, 5, 3, 4)
    target = torch.full((5,), -1)
    p = pred.clone().requires_grad_()
    loss = contrastive_loss(p, bank, target, weight, 14.0)
    loss.backward()
    assert float(loss.detach()) == 0.0


def test_positive_in_denominator_once():
    # two points, two labels, each predicting its own label perfectly: InfoNCE gives
    # log(1 + exp(s_neg - s_pos) * scale) = log(1 + exp(-2 * scale)) > 0 per point
    bank = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    pred = bank.clone()
    loss = contrastive_loss(pred, bank, torch.tensor([0, 1]), torch.ones(2, dtype=bank.dtype), 3.0)
    assert float(loss) == pytest.approx(math.log1p(math.exp(-6.0)))


def test_multiplicity_counts_points_not_labels_and_same_label_points_are_removed():
    # one point of label 0 against five points of label 1: denominator has the positive and
    # 5 equal negative terms; the label-1 points have one negative and their 4 same-label
    # companions are not in their denominators (neither as negatives nor as positives)
    bank = torch.eye(3, dtype=torch.float64)
    pred = torch.tensor([[1.0, 0.0, 0.0]] + [[0.0, 1.0, 0.0]] * 5, dtype=torch.float64)
    target = torch.tensor([0, 1, 1, 1, 1, 1])
    ones = torch.ones(6, dtype=bank.dtype)
    for fn in (contrastive_loss, contrastive_loss_naive):
        per = fn(pred, bank, target, ones, 2.0, "none")
        # point 0: s_pos = 1, negatives 5 x s = 0 -> log(e^2 + 5) - 2
        assert float(per[0]) == pytest.approx(math.log(math.exp(2.0) + 5.0) - 2.0)
        # points 1..5: s_pos = 1, one negative (point 0) with s = 0 -> log(e^2 + 1) - 2
        want = torch.full((5,), math.log(math.exp(2.0) + 1.0) - 2.0, dtype=torch.float64)
        torch.testing.assert_close(per[1:], want)


def _lower_bound(target, weight, scale):
    """Per point ``w * log(1 + N * exp(-2 scale))``, N = valid points with another target."""
    valid = target >= 0
    n_neg = ((target[:, None] != target[None, :]) & valid[None, :]).sum(1).to(weight.dtype)
    return torch.where(valid, weight * torch.log1p(n_neg * math.exp(-2.0 * scale)), 0.0)


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    B=st.integers(1, 40),
    K=st.integers(1, 7),
    D=st.integers(1, 9),
    p_none=st.sampled_from([0.0, 0.3]),
    scale=st.floats(0.01, 100.0),
    aligned=st.booleans(),
)
def test_loss_is_bounded_below(seed, B, K, D, p_none, scale, aligned):
    """InfoNCE with the positive counted once: every per-point loss is
    ``>= w * log(1 + N * exp(-2 scale)) >= 0`` (N = the point's negatives), in the fast path,
    the bf16 Function's formulas (float64 here) and the oracle alike, which also agree."""
    from clipfields.field.losses import _unique_target_loss

    pred, bank, target, weight = _batch(seed, B, K, D, p_none)
    if aligned:  # every point predicts its own target exactly: the loss is near its minimum
        pred = bank[target.clamp(min=0)].clone() * 3.0
    bound = _lower_bound(target, weight, scale)
    naive = contrastive_loss_naive(pred, bank, target, weight, scale, reduction="none")
    fast = contrastive_loss(pred, bank, target, weight, scale, reduction="none")
    torch.testing.assert_close(fast, naive, rtol=1e-10, atol=1e-12)
    tol = 1e-12 * (1.0 + scale)
    assert bool((naive >= bound - tol).all()), (naive - bound).min()
    assert bool((bound >= 0).all())
    valid = target >= 0
    if int(torch.unique(target[valid]).numel()) >= 2:
        uniq, inv, counts = torch.unique(target[valid], return_inverse=True, return_counts=True)
        per = _unique_target_loss(pred[valid], bank[uniq], inv, counts, weight[valid],
                                  torch.tensor(float(scale), dtype=torch.float64))  # fmt: skip
        torch.testing.assert_close(per, naive[valid], rtol=1e-10, atol=1e-12)
    # the mean is bounded likewise
    n = max(int(valid.sum()), 1)
    mean = contrastive_loss(pred, bank, target, weight, scale)
    assert float(mean) >= float(bound.sum()) / n - tol


def test_bound_is_reached_by_antipodal_targets():
    # pred = its target, every other target antipodal: s_pos = 1, s_neg = -1, so the loss is
    # exactly the bound log(1 + N exp(-2 scale))
    bank = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    target = torch.tensor([0, 0, 1, 1, 1])
    pred = bank[target].clone()
    w = torch.ones(5, dtype=torch.float64)
    per = contrastive_loss_naive(pred, bank, target, w, 4.0, reduction="none")
    torch.testing.assert_close(per, _lower_bound(target, w, 4.0))


def test_semantic_and_visual_wrappers():
    pred, bank, target, weight = _batch(4, 16, 4, 8, p_none=0.25)
    d = torch.rand(16, dtype=torch.float64) * 3
    v = visual_loss(pred, bank, target, d, 7.0)
    torch.testing.assert_close(v, contrastive_loss_naive(pred, bank, target, torch.exp(-d), 7.0))
    t = target.clamp(min=0)
    s = semantic_loss(pred, bank, t, weight, 7.0)
    torch.testing.assert_close(s, contrastive_loss_naive(pred, bank, t, weight, 7.0))


def test_instance_loss_is_scaled_cross_entropy_with_none_as_class_zero():
    logits = torch.randn(10, 4)
    inst = torch.tensor([-1, 0, 1, 2, -1, 2, 1, 0, 0, -1])
    ce = F.cross_entropy(logits, inst + 1)
    torch.testing.assert_close(instance_loss(logits, inst), ce / math.log(4))
    torch.testing.assert_close(instance_loss(logits, inst, alpha=2.0), 2.0 * ce / math.log(4))
    # the paper's form: alpha x cross-entropy, no division
    torch.testing.assert_close(instance_loss(logits, inst, 100.0, normalize=False), 100.0 * ce)


@pytest.mark.parametrize("instances", [1, 9, 200, 5000])
def test_normalized_instance_loss_of_a_uniform_guess_is_alpha_for_any_instance_count(instances):
    """The term's scale does not grow with the number of instances: a uniform guess costs
    exactly ``alpha`` (the paper's form costs ``100 log(I+1)``: 230 for 9 instances)."""
    logits = torch.zeros(64, instances + 1)
    inst = torch.randint(-1, instances, (64,), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(instance_loss(logits, inst), torch.tensor(1.0))
    torch.testing.assert_close(instance_loss(logits, inst, alpha=0.5), torch.tensor(0.5))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    B=st.integers(1, 40),
    K=st.integers(2, 7),
    D=st.integers(1, 9),
    scale=st.floats(0.5, 100.0),
)
def test_hand_written_backward_equals_naive_in_float64(seed, B, K, D, scale):
    """The bf16 path's autograd Function, run in float64: its formulas are the naive loss's."""
    from clipfields.field.losses import _unique_target_loss

    pred, bank, target, weight = _batch(seed, B, K, D)
    uniq, inv, counts = torch.unique(target, return_inverse=True, return_counts=True)
    if uniq.numel() < 2:  # contrastive_loss returns 0 before reaching the Function
        return
    res = []
    for fast in (True, False):
        p = pred.clone().requires_grad_()
        s = torch.tensor(math.log(scale), dtype=torch.float64, requires_grad=True)
        if fast:
            loss = _unique_target_loss(p, bank[uniq], inv, counts, weight, s.exp()).sum() / B
        else:
            loss = contrastive_loss_naive(p, bank, target, weight, s.exp())
        loss.backward()
        res.append((loss.detach(), p.grad, s.grad))
    for a, b in zip(res[0], res[1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("B,K,D,p_none", [(12544, 40, 768, 0.0), (2000, 300, 512, 0.2),
                                          (64, 3, 16, 0.3)])  # fmt: skip
@pytest.mark.parametrize("scale", [1 / 0.07, 100.0])
def test_bf16_outputs_loss_close_to_float32(B, K, D, p_none, scale):
    """bf16 head outputs take the bf16 path: loss within 1e-2 relative (measured ~1e-5) of the
    float32 loss of the same values, gradients within bf16 rounding."""
    g = torch.Generator().manual_seed(B + K)
    pred = (torch.randn(B, D, generator=g) * 3).bfloat16()
    bank = torch.randn(K, D, generator=g)
    target = torch.randint(0, K, (B,), generator=g)
    target[torch.rand(B, generator=g) < p_none] = -1
    weight = torch.rand(B, generator=g)
    res = []
    for p0 in (pred, pred.float()):
        p = p0.clone().requires_grad_()
        s = torch.tensor(math.log(scale), requires_grad=True)
        loss = contrastive_loss(p, bank, target, weight, s.exp())
        loss.backward()
        assert loss.dtype == torch.float32 and p.grad.dtype == p0.dtype
        res.append((float(loss), p.grad.float(), float(s.grad)))
        per = contrastive_loss(p0, bank, target, weight, scale, reduction="none")
        assert per.shape == (B,) and bool((per[target < 0] == 0).all())
    (l16, g16, s16), (l32, g32, s32) = res
    assert l16 == pytest.approx(l32, rel=1e-2, abs=1e-4)
    assert float((g16 - g32).norm() / g32.norm()) < 1e-2
    assert s16 == pytest.approx(s32, rel=2e-2, abs=1e-4)
