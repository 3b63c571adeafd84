"""The CLIP-Fields training losses: InfoNCE over the batch, as the paper's reference trains it.

Semantic (label) loss of a point ``P`` in a batch ``B`` (paper, Sec. 3.3, with the positive
kept in the denominator as the reference code does)::

    L(P) = -c_P * log( exp(s(P, label_P) / tau)
                       / ( exp(s(P, label_P) / tau)
                           + sum_{P- in B, label_P- != label_P} exp(s(P, label_P-) / tau) ) )

with ``s(P, l) = f(P) . F(l)``, ``f(P)`` the semantic head output and ``F(l)`` the text
embedding of label ``l``, both L2-normalised; ``c_P`` the label confidence; ``1/tau`` a learned
logit scale. Decisions, documented because the paper leaves them implicit:

- **The positive is in the denominator, once** (InfoNCE). The reference
  (``notmahi/clip-fields``, ``GridCLIPModel.compute_loss``) is a cross entropy over the
  ``[B, B]`` similarity matrix whose target is the diagonal, so its denominator holds the
  positive. Hence ``L(P) >= 0``; more exactly, with cosines in ``[-1, 1]`` and scale ``s``,
  ``L(P) >= c_P * log(1 + N_P * exp(-2 s))`` where ``N_P`` is the number of points of the batch
  whose label differs from ``label_P`` (and ``L(P) <= c_P * log(1 + N_P * exp(2 s))``). An
  earlier version left the positive out, as the paper's formula reads; that loss has no lower
  bound (it reached -92 after 1,600 steps on the APC bench while held-out mIoU slipped).
- **Same-label pairs are removed from the negatives**: the other points of the batch with the
  positive's label (or, for the visual loss, its view row) have exactly the positive's logit;
  they are neither negatives nor extra positives. They are removed, not multiplied by 0 (the
  reference zeroes their *logits*, which still adds ``exp(0) = 1`` per masked entry).
- **One direction**: point -> the batch's targets. The reference also averages in the transposed
  cross entropy (target -> points); that term is not computed here.
- **A point with no negatives** (every point of the batch has its label) has
  ``L(P) = -c_P * log(1) = 0``; so a single-label batch has loss 0 (and zero gradient).
- **Reduction**: the sum of per-point losses divided by the number of points that have a target
  (all points for the semantic loss; points with a view for the visual loss).

Visual loss: the same, with the CLIP embedding of the point's view as ``F``, "same label" meaning
"same view embedding row", and weight ``c_P = exp(-d_P)`` with ``d_P`` the camera-to-point
distance in metres. Points without a view (``view == -1``) neither contribute nor act as
negatives.

Exact fast form: the denominator sums over *points*, so a negative label ``u`` appearing
``n_u`` times in the batch contributes ``n_u * exp(s(P,u)/tau)``, and the positive's own label
contributes exactly once. Hence::

    log(denominator) = logsumexp_{u in unique(B)} (s(P,u)/tau + log m_u),
        m_u = n_u for u != label_P,  m_{label_P} = 1

which needs a ``[B, U]`` logit matrix (U = unique targets in the batch, ~40) instead of
``[B, B]`` (12,544 x 12,544). :func:`contrastive_loss_naive` is the ``[B, B]`` oracle the tests
compare against (values and gradients), and checks the lower bound above. In float32 training
the head's output layer and this loss run fused (:mod:`clipfields.field.fused`: the logits and
``|f(P)|`` from the hidden layer, the ``[B, D]`` output never formed), the same loss to float
tolerance.

bf16 head outputs (the trainer's bf16 path) take the same formula through a hand-written
autograd Function, :class:`_UniqueTargetLoss`: no ``[B, D]`` conversion to float32, the ``[B, U]``
logits and everything after them in float32 (loss within 1e-2 relative of the float32 loss of the
same outputs, tested; ~1e-5 measured).

Instance loss: ``alpha * cross_entropy(logits, instance + 1) / log(I + 1)`` (class 0 = no
instance, ``I + 1`` classes): divided by the cross-entropy of a uniform guess, the term starts
at ``alpha`` whatever the number of instances, the scale of the contrastive terms (InfoNCE over
the batch's labels starts near ``log U``, ~1-3). ``alpha = 1`` by default. The paper's
``alpha = 100`` without the division (``normalize=False``, the ``paper`` preset) made the term
~100x the semantic one at room scale: the instance head learned "no instance" everywhere and
the shared grid served it, not the semantics (issue 25: semantic loss 1.85 against instance
178.8 on a 60-frame room).
"""

from __future__ import annotations

import math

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
    """The weighted InfoNCE loss (module docstring), computed exactly over the unique targets.

    Args:
        pred: ``[B, D]`` head outputs (any scale; L2-normalised here).
        bank: ``[K, D]`` target embeddings (text embeddings of the vocabulary, or CLIP view
            embeddings); L2-normalised here.
        target: ``[B]`` integer row of ``bank`` for each point, ``-1`` for none.
        weight: ``[B]`` per-point weight (label confidence, or ``exp(-distance)``).
        logit_scale: ``1/tau`` (scalar tensor or float).
        reduction: ``"mean"`` (sum over points with a target / their count) or ``"none"``
            (``[B]`` per-point losses, >= 0; 0 for points without a target or negatives).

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
    col = inv[:, None]
    pos = logits.gather(1, col)
    # the denominator's terms: each negative label u with multiplicity n_u, the positive once
    den = (logits + counts.to(logits.dtype).log()).scatter(1, col, pos)
    per = w.to(logits.dtype) * (torch.logsumexp(den, dim=1) - pos.squeeze(1))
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
        pos = logits.gather(1, col)
        # the denominator's terms: negative labels with their multiplicities, the positive once
        den = (logits + log_counts).scatter_(1, col, pos)
        # logsumexp by hand, keeping exp(den - max) for the backward's softmax
        m = den.amax(dim=1, keepdim=True)
        e = den.sub_(m).exp_()  # [n, U]
        esum = e.sum(dim=1)
        lse = m.squeeze(1) + esum.log()
        ctx.save_for_backward(p, Tb, col, w, logits, e, esum, a, norm, scale)
        return w * (lse - pos.squeeze(1))

    @staticmethod
    def backward(ctx, g):
        p, Tb, col, w, logits, e, esum, a, norm, scale = ctx.saved_tensors
        # dL/dlogits = g * w * (softmax(den) - onehot(own)); softmax(den) = e / esum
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
    """The same loss written batch-by-batch (``[B, B]`` logits): the test oracle, O(B^2).

    Point ``i``'s denominator holds its positive (the diagonal entry ``j = i``) and every valid
    point ``j`` whose target differs; the other points with ``i``'s target are left out."""
    target = target.long()
    valid = target >= 0
    n = int(valid.sum())
    B = target.shape[0]
    f = F.normalize(pred, dim=-1)
    T = F.normalize(bank[target.clamp(min=0)].to(f.dtype), dim=-1)  # [B, D] target per point
    logits = (f @ T.T) * logit_scale  # [B, B]: point i against point j's target
    pos = logits.diagonal()
    negative = (target[:, None] != target[None, :]) & valid[None, :]
    in_den = negative | torch.eye(B, dtype=torch.bool, device=target.device)
    lse = torch.logsumexp(logits.masked_fill(~in_den, float("-inf")), dim=1)
    per = torch.where(valid, weight.to(logits.dtype) * (lse - pos), torch.zeros_like(pos))
    per = per + _zero(pred, logit_scale, per_point=True)  # keep the graph if no point is valid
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


def instance_loss(
    logits: torch.Tensor, instance: torch.Tensor, alpha: float = 1.0, normalize: bool = True
):
    """``alpha * cross_entropy(logits [B, I+1], instance [B] + 1)``, divided by ``log(I+1)``
    (a uniform guess's cross-entropy; 1 for a single class) when ``normalize``; instance -1 is
    class 0."""
    ce = F.cross_entropy(logits.float(), instance.long() + 1)
    if normalize:
        c = int(logits.shape[-1])
        ce = ce / (math.log(c) if c > 1 else 1.0)
    return alpha * ce
