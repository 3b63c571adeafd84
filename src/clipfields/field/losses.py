"""The CLIP-Fields training losses, exactly as the paper writes them.

Semantic (label) loss of a point ``P`` in a batch ``B`` (paper, Sec. 3.3)::

    L(P) = -c_P * log( exp(s(P, label_P) / tau) / sum_{P- in B, label_P- != label_P} exp(s(P, label_P-) / tau) )

with ``s(P, l) = f(P) . F(l)``, ``f(P)`` the semantic head output and ``F(l)`` the text
embedding of label ``l``, both L2-normalised; ``c_P`` the label confidence; ``1/tau`` a learned
logit scale. Decisions, documented because the paper leaves them implicit:

- **The numerator's term is not in the denominator**: the sum runs over the points ``P-`` whose
  label differs from ``label_P``, as written (unlike InfoNCE). So ``L(P)`` can be negative; it is
  minimised by raising ``s(P, label_P)`` and lowering the similarity to every other label.
- **Negatives are removed**, not multiplied by 0 (the reference code's masked logits still add
  ``exp(0) = 1`` per masked entry to the denominator).
- **A point with no negatives** (every point of the batch has its label) **contributes 0**; so a
  single-label batch has loss 0 (and zero gradient).
- **Reduction**: the sum of per-point losses divided by the number of points that have a target
  (all points for the semantic loss; points with a view for the visual loss).

Visual loss: the same, with the CLIP embedding of the point's view as ``F``, "same label" meaning
"same view embedding row", and weight ``c_P = exp(-d_P)`` with ``d_P`` the camera-to-point
distance in metres. Points without a view (``view == -1``) neither contribute nor act as
negatives.

Exact fast form: the denominator sums over *points*, so a negative label ``u`` appearing
``n_u`` times in the batch contributes ``n_u * exp(s(P,u)/tau)``. Hence::

    log sum_{P-} exp(s(P, label_P-)/tau) = logsumexp_{u in unique(B), u != label_P} (s(P,u)/tau + log n_u)

which needs a ``[B, U]`` logit matrix (U = unique targets in the batch, ~40) instead of
``[B, B]`` (12,544 x 12,544). :func:`contrastive_loss_naive` is the ``[B, B]`` oracle the tests
compare against (values and gradients).

bf16 head outputs (the trainer's bf16 path) take the same formula through a hand-written
autograd Function, :class:`_UniqueTargetLoss`: no ``[B, D]`` conversion to float32, the ``[B, U]``
logits and everything after them in float32 (loss within 1e-2 relative of the float32 loss of the
same outputs, tested; ~1e-5 measured).

Instance loss: ``alpha * cross_entropy(logits, instance + 1)`` (class 0 = no instance),
``alpha = 100`` by default.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _zero(pred: torch.Tensor, logit_scale, per_point: bool = False) -> torch.Tensor:
    """A zero loss still connected to the graph (so ``backward()`` works and grads are 0)."""
    z = pred.sum(1) * 0.0 if per_point else pred.sum() * 0.0
    return z * logit_scale if torch.is_tensor(logit_scale) else z


def contrastive_loss(
    pred: torch.Tensor,
    bank: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    logit_scale: torch.Tensor | float,
    reduction: str = "mean",
) -> torch.Tensor:
    """The paper's weighted contrastive loss, computed exactly over the batch's unique targets.

    Args:
        pred: ``[B, D]`` head outputs (any scale; L2-normalised here).
        bank: ``[K, D]`` target embeddings (text embeddings of the vocabulary, or CLIP view
            embeddings); L2-normalised here.
        target: ``[B]`` integer row of ``bank`` for each point, ``-1`` for none.
        weight: ``[B]`` per-point weight (label confidence, or ``exp(-distance)``).
        logit_scale: ``1/tau`` (scalar tensor or float).
        reduction: ``"mean"`` (sum over points with a target / their count) or ``"none"``
            (``[B]`` per-point losses, 0 for points without a target or without negatives).

    Returns:
        The loss (scalar, or ``[B]`` for ``reduction="none"``).
    """
    B = pred.shape[0]
    target = target.long()
    valid = target >= 0
    all_valid = bool(valid.all())
    idx = None if all_valid else valid.nonzero().squeeze(1)
    t = target if all_valid else target[idx]
    n = t.numel()
    if n == 0:
        return _zero(pred, logit_scale, per_point=reduction == "none")
    uniq, inv, counts = torch.unique(t, return_inverse=True, return_counts=True)
    if uniq.numel() < 2:  # nobody has a negative: every point contributes 0
        return _zero(pred, logit_scale, per_point=reduction == "none")
    p = pred if all_valid else pred[idx]
    w = weight if all_valid else weight[idx]
    if p.dtype == torch.bfloat16:
        per = _unique_target_loss(p, bank[uniq], inv, counts, w, logit_scale)
        if reduction == "none":
            return per if all_valid else torch.zeros(B, dtype=per.dtype).index_put((idx,), per)
        return per.sum() / n
    # f(P).F(u) = (p . F(u)) / |p|: normalise the [n, U] logits, not the [n, D] outputs
    # (same value as F.normalize(p) @ T.T, a fraction of the memory traffic fwd and bwd)
    T = F.normalize(bank[uniq].to(p.dtype), dim=-1)
    inv_norm = p.norm(dim=1).clamp_min(1e-12).reciprocal()
    logits = (p @ T.T) * (inv_norm * logit_scale)[:, None]  # [n, U]
    pos = logits.gather(1, inv[:, None]).squeeze(1)
    own = torch.zeros_like(logits, dtype=torch.bool).scatter_(1, inv[:, None], True)
    neg = (logits + counts.to(logits.dtype).log()).masked_fill(own, float("-inf"))
    per = -w.to(logits.dtype) * (pos - torch.logsumexp(neg, dim=1))
    if reduction == "none":
        if all_valid:
            return per
        return torch.zeros(B, dtype=per.dtype).index_put((idx,), per)
    return per.sum() / n


def _unique_target_loss(p, bank_u, inv, counts, w, logit_scale):
    """:class:`_UniqueTargetLoss` on ``p [n,D]`` against the unique targets ``bank_u [U,D]``."""
    acc = torch.promote_types(p.dtype, torch.float32)
    T = F.normalize(bank_u.to(acc), dim=-1)
    scale = logit_scale if torch.is_tensor(logit_scale) else torch.tensor(float(logit_scale))
    return _UniqueTargetLoss.apply(p, T, inv, counts.to(acc).log(), w.to(acc), scale.to(acc))


class _UniqueTargetLoss(torch.autograd.Function):
    """Per-point losses from **bf16** head outputs, with a hand-written backward (any float
    dtype works; :func:`contrastive_loss` uses it for bf16, the tests check its formulas in
    float64 against the naive loss).

    The float32 path of :func:`contrastive_loss` would first convert ``[B, D]`` to float32 and
    let autograd run ~10 elementwise passes over ``[B, D]`` backward. Here the two ``[B, D]``
    passes left are bf16 GEMMs against the ``U`` unique targets: ``r = p @ T.T`` (``[B, U]``,
    fp32 accumulation, rounded to bf16, then upcast) forward, and backward
    ``dp = (G * s/|p|) @ T - (sum_u G * logits / |p|^2) * p`` (one GEMM + one bf16 fused
    multiply-add). ``|p|`` is accumulated in fp32 (rounded to bf16) and everything of size
    ``[B, U]`` (softmax, logsumexp, log-multiplicities) is float32.

    Precision: ``r`` rounded to bf16 is a relative error <= 2**-9 per logit; on the paper
    config the loss is within ~1e-3 relative of the float32 loss of the same bf16 outputs
    (tested to 1e-2 in ``tests/field/test_losses.py``).

    ``forward(p [n,D] bf16, T [U,D] normalised, inv [n] int64, log_counts [U], w [n],
    scale 0-d)`` -> ``[n]`` per-point losses; all but ``p`` and ``inv`` in the accumulation
    dtype (fp32 for bf16 ``p``, else ``p``'s dtype), which is also the result's.
    """

    @staticmethod
    def forward(ctx, p, T, inv, log_counts, w, scale):
        Tb = T.to(p.dtype)
        acc = T.dtype
        r = (p @ Tb.T).to(acc)  # [n, U]
        # bf16 in, fp32 accumulation, bf16 out (a dtype=float32 norm would copy p to fp32 first)
        norm = torch.linalg.vector_norm(p, dim=1).to(acc).clamp_min(1e-12)
        a = scale / norm  # [n]
        logits = r.mul_(a[:, None])
        col = inv[:, None]
        pos = logits.gather(1, col).squeeze(1)
        neg = (logits + log_counts).scatter_(1, col, float("-inf"))
        # logsumexp by hand, keeping exp(neg - max) for the backward's softmax
        m = neg.amax(dim=1, keepdim=True)  # finite: every point has >= 1 negative (U >= 2)
        e = neg.sub_(m).exp_()  # [n, U], own target 0
        esum = e.sum(dim=1)
        lse = m.squeeze(1) + esum.log()
        ctx.save_for_backward(p, Tb, col, w, logits, e, esum, a, norm, scale)
        return -w * (pos - lse)

    @staticmethod
    def backward(ctx, g):
        p, Tb, col, w, logits, e, esum, a, norm, scale = ctx.saved_tensors
        # dL/dlogits = g * w * (softmax(neg) - onehot(own)); softmax(neg) = e / esum
        gw = g * w
        G = e * (gw / esum)[:, None]
        G.scatter_add_(1, col, -gw[:, None])
        rows = (G * logits).sum(dim=1)  # [n]
        g_scale = rows.sum() / scale if ctx.needs_input_grad[5] else None
        c = rows.div_(norm.square())  # the radial part: |p| depends on p
        gp = G.mul_(a[:, None]).to(p.dtype) @ Tb
        gp.addcmul_(p, c.to(p.dtype)[:, None], value=-1.0)  # (an fp32 c would copy p to fp32)
        return gp, None, None, None, None, g_scale


def contrastive_loss_naive(
    pred: torch.Tensor,
    bank: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    logit_scale: torch.Tensor | float,
    reduction: str = "mean",
) -> torch.Tensor:
    """The same loss written batch-by-batch (``[B, B]`` logits): the test oracle, O(B^2)."""
    target = target.long()
    valid = target >= 0
    n = int(valid.sum())
    f = F.normalize(pred, dim=-1)
    T = F.normalize(bank[target.clamp(min=0)].to(f.dtype), dim=-1)  # [B, D] target per point
    logits = (f @ T.T) * logit_scale  # [B, B]: point i against point j's target
    pos = logits.diagonal()
    negative = (target[:, None] != target[None, :]) & valid[None, :]
    lse = torch.logsumexp(logits.masked_fill(~negative, float("-inf")), dim=1)
    has_neg = negative.any(dim=1) & valid
    per = torch.where(has_neg, -weight.to(logits.dtype) * (pos - lse), torch.zeros_like(pos))
    per = per + _zero(pred, logit_scale, per_point=True)  # keep the graph if nobody has a negative
    if reduction == "none":
        return per
    return per.sum() / max(n, 1)


def semantic_loss(
    pred: torch.Tensor,
    label_embeddings: torch.Tensor,
    label: torch.Tensor,
    confidence: torch.Tensor,
    logit_scale: torch.Tensor | float,
) -> torch.Tensor:
    """Label loss: ``pred [B,Dt]`` vs ``label_embeddings [L,Dt]`` rows ``label [B]``, weight
    ``confidence [B]`` in ``[0,1]``. See the module docstring."""
    return contrastive_loss(pred, label_embeddings, label, confidence, logit_scale)


def visual_loss(
    pred: torch.Tensor,
    view_embeddings: torch.Tensor,
    view: torch.Tensor,
    distance: torch.Tensor,
    logit_scale: torch.Tensor | float,
) -> torch.Tensor:
    """Visual loss: ``pred [B,Dc]`` vs ``view_embeddings [V,Dc]`` rows ``view [B]`` (-1 none),
    weight ``exp(-distance)`` with ``distance [B]`` in metres. See the module docstring."""
    return contrastive_loss(pred, view_embeddings, view, torch.exp(-distance), logit_scale)


def instance_loss(logits: torch.Tensor, instance: torch.Tensor, alpha: float = 100.0):
    """``alpha * cross_entropy(logits [B, I+1], instance [B] + 1)``; instance -1 is class 0."""
    return alpha * F.cross_entropy(logits.float(), instance.long() + 1)
