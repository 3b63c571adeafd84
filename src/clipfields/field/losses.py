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
