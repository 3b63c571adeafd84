"""A contrastive head and its loss fused into one autograd Function (float32 training).

The paper's semantic head is ``p = W2 h + b2``, ``h = ReLU(W1 x + b1)`` (``x [n, in]`` grid
features, ``h [n, H]``, ``W2 [D, H]``, ``D = 768 > H = 600``), and its loss
(:func:`clipfields.field.losses.contrastive_loss`) needs, per point, only

- the logits against the ``U`` unique targets of the batch (``U ~ 40``):
  ``r = p . t_u = h . (W2^T t_u) + b2 . t_u`` -- an ``[n, H] x [H, U]`` product, and
- the norm of the output: ``|p|^2 = h^T (W2^T W2) h + 2 (W2^T b2) . h + |b2|^2`` -- an
  ``[n, H] x [H, H]`` product.

So the ``[n, D]`` output never has to exist. The gradients follow the same way: with
``gr = dL/dr [n, U]`` and ``gq = dL/d|p|^2 [n]``::

    dL/dh  = gr (T W2) + 2 gq * (h W2^T W2 + W2^T b2)          (the second factor is kept
                                                                from the forward)
    dL/dW2 = T^T (gr^T h) + 2 W2 (h^T diag(gq) h) + 2 b2 (h^T gq)^T
    dL/db2 = T^T gr.sum(0) + 2 (W2 (h^T gq) + b2 * gq.sum())

The symmetric ``h^T diag(gq) h`` is multiplied only on and above the diagonal (in
:data:`GRAM_BLOCKS` column blocks). For the paper's semantic head (144 -> 600 -> 768, 40
labels, batch 12,544) that is 24.6 GFLOP a step, layer 1 included, against 42.7 for plain
autograd (:func:`form_flops`), and no pass over an ``[n, D]`` tensor at all (the plain fp32
path makes ~10). This is the **Gram** form.

When ``D`` is small against ``H`` or there are many unique targets (the visual head: 512-d, up
to one target per view) the Gram form gains little or costs more than computing ``p``; the
Function then computes ``p`` itself (the **direct** form: the same GEMMs as plain autograd,
the loss's backward folded into one pass, ``dp = gr T + 2 gq p``). :func:`choose_form` picks
from the FLOP counts of :func:`form_flops` (the bench reports them).

Numerics: the Gram form computes ``|p|^2`` as a sum of terms whose magnitude is
``|W2 h|^2 + |b2|^2``; where ``p`` is much shorter than that (``W2 h`` nearly ``-b2``) the sum
cancels. Rows with ``|p|^2 < (|W2 h|^2 + |b2|^2) / 16`` (:data:`CANCELLATION_RATIO`; a point
whose output nearly vanishes) are recomputed directly: their ``p`` is formed, and their share
of ``dL/dW2`` taken from it, so the Gram form is as accurate there as plain float32 autograd
(tested on such rows; without the recomputation it is ~100x further off).

Layout: biases ride inside the GEMMs (``[x | 1]``, ``[h | 1]``) and the backward reuses the
forward's buffers in place (so it runs once: no ``retain_graph``).

Both forms are exact rewrites of ``contrastive_loss(head(x), ...)``: the tests
(``tests/field/test_fused.py``) check loss and the gradients of every parameter, the input
and the logit scale against plain autograd in float64 (1e-10) and float32, and the trainer's
step against the plain step (``tests/test_train.py``). Training only: inference and queries
use the full head output (:meth:`clipfields.field.model.ClipField.forward`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

#: A Gram-form row is recomputed directly when ``|p|^2`` is below this fraction of the
#: magnitude of its terms (``|W2 h|^2 + |b2|^2``).
CANCELLATION_RATIO = 1.0 / 16.0

#: Column blocks of ``h^T diag(gq) h`` (the Gram form's backward): only the blocks on and
#: above the diagonal are multiplied, 2/3 of the full product for 3 blocks. Of 2, 3, 4 and 6
#: blocks at the paper's H = 600 and batch 12,544, 3 was fastest on one thread (0.75x the
#: full product's time) and within 2% of the best on two.
GRAM_BLOCKS = 3


def form_flops(n: int, in_dim: int, hidden: int, out_dim: int, targets: int, form: str) -> float:
    """FLOPs (``2 m k n`` per matrix product; nothing else counted) of one forward+backward of
    a head and its loss over ``n`` points with ``targets`` = U unique targets, in ``form``:

    - ``"plain"``: what autograd runs: 3 GEMMs per layer, and the loss's ``[n, D] x [D, U]``
      logits forward and their ``[n, U] x [U, D]`` gradient;
    - ``"direct"``: the same products (:class:`_HeadContrastive` with ``gram=False``);
    - ``"gram"``: the layer-1 GEMMs; forward ``h1 [M | (T W2)^T | c]`` (``[n, H+U+1]``);
      backward ``gr (T W2)``, ``[gr | gq]^T h1`` and ``(h gq)^T h`` on the :data:`GRAM_BLOCKS`
      column blocks on and above the diagonal; per batch ``M = W2^T W2``, ``W2 S``, ``T W2``
      (twice) and ``T^T Z``.
    """
    H, D, U = hidden, out_dim, targets
    layer1 = 3 * 2 * n * in_dim * H
    if form == "gram":
        nb = GRAM_BLOCKS
        per_point = 2 * n * H * (H + U) + 2 * n * U * H + 2 * n * (U + 1) * H
        per_point += 2 * n * H * H * (nb + 1) / (2 * nb)
        per_batch = 2 * D * H * H * 2 + 2 * U * D * H * 3
        return layer1 + per_point + per_batch
    if form in ("direct", "plain"):
        return layer1 + 2 * n * D * (3 * H + 2 * U)
    raise ValueError(f"unknown form {form!r}")


#: The Gram form is taken when it counts at most this fraction of the direct form's FLOPs:
#: it makes more passes over ``[n, H]`` buffers and its GEMMs are smaller. Measured here
#: (one thread, batch 12,544, H = 600, D = 512, CPU time of forward+backward): with U = 15
#: the Gram form took 0.88x the direct form's time at 0.77x its FLOPs, with U = 300 1.09x at
#: 0.98x; the two cross near 0.89.
GRAM_MARGIN = 0.9


def choose_form(n: int, in_dim: int, hidden: int, out_dim: int, targets: int) -> str:
    """``"gram"`` where it counts at most :data:`GRAM_MARGIN` of the direct form's FLOPs
    (:func:`form_flops`), else ``"direct"``."""
    g = form_flops(n, in_dim, hidden, out_dim, targets, "gram")
    d = form_flops(n, in_dim, hidden, out_dim, targets, "direct")
    return "gram" if g <= GRAM_MARGIN * d else "direct"


def fused_contrastive_loss(
    x: torch.Tensor,
    head: nn.Sequential,
    bank: torch.Tensor,
    target: torch.Tensor,
    weight: torch.Tensor,
    logit_scale: torch.Tensor | float,
    form: str = "auto",
) -> torch.Tensor:
    """``contrastive_loss(head(x), bank, target, weight, logit_scale)`` (mean reduction), the
    head's output layer and the loss computed together (module docstring).

    Args:
        x: ``[B, in]`` float32/float64 head inputs (grid features).
        head: the paper's head, ``Sequential(Linear(in, H), ReLU(), Linear(H, D))``.
        bank: ``[K, D]`` target embeddings (normalised here).
        target: ``[B]`` row of ``bank`` per point, ``-1`` for none.
        weight: ``[B]`` per-point weights.
        logit_scale: ``1/tau`` (scalar tensor, gradients flow to it, or float).
        form: ``"auto"`` (:func:`choose_form`), ``"gram"`` or ``"direct"``.

    Returns:
        The scalar loss, differentiable w.r.t. ``x``, the head's parameters and
        ``logit_scale``.
    """
    lin1, lin2 = head[0], head[2]
    target = target.long()
    valid = target >= 0
    all_valid = bool(valid.all())
    idx = None if all_valid else valid.nonzero().squeeze(1)
    t = target if all_valid else target[idx]
    n = t.numel()
    params = (lin1.weight, lin1.bias, lin2.weight, lin2.bias)
    if n == 0:
        return _zero(x, params, logit_scale)
    uniq, inv, counts = torch.unique(t, return_inverse=True, return_counts=True)
    if uniq.numel() < 2:  # nobody has a negative: every point contributes 0
        return _zero(x, params, logit_scale)
    xs = x if all_valid else x[idx]
    w = weight if all_valid else weight[idx]
    if form == "auto":
        form = choose_form(n, xs.shape[1], lin1.out_features, lin2.out_features, uniq.numel())
    if form not in ("gram", "direct"):
        raise ValueError(f"unknown form {form!r} (auto, gram, direct)")
    dt = xs.dtype
    T = F.normalize(bank[uniq].to(dt), dim=-1)
    scale = logit_scale if torch.is_tensor(logit_scale) else torch.tensor(float(logit_scale))
    per = _HeadContrastive.apply(
        xs, *params, T, inv, counts.to(dt).log(), w.to(dt), scale.to(dt), form == "gram"
    )
    return per.sum() / n


def _zero(x, params, logit_scale) -> torch.Tensor:
    """A zero loss connected to every input (``backward()`` works, gradients are 0)."""
    z = x.sum() * 0.0 + sum(p.sum() for p in params) * 0.0
    return z * logit_scale if torch.is_tensor(logit_scale) else z


class _HeadContrastive(torch.autograd.Function):
    """Per-point losses ``[n]`` of a two-layer head and the unique-target InfoNCE loss.

    ``forward(x [n,in], W1 [H,in], b1 [H], W2 [D,H], b2 [D], T [U,D] normalised unique targets,
    inv [n] int64 target column per point, log_counts [U] log multiplicities, w [n] weights,
    scale 0-d, gram bool)``. The loss formulas after the logits are those of
    :class:`clipfields.field.losses._UniqueTargetLoss`.

    Layout: the hidden activations are kept as ``h1 = [h | 1]`` (``[n, H+1]``) so that every
    bias rides inside a GEMM (no broadcast copy of a bias into an ``[n, H]`` output, no
    ``[n, H]`` column sums): ``h = relu([x | 1] [W1 | b1]^T)``, and in the Gram form one GEMM
    ``h1 R`` gives ``k = W2^T p = h M + c``, ``r`` and ``h . c`` together. The backward reuses
    the forward's buffers in place, so it can run once (no ``retain_graph``).
    """

    @staticmethod
    def forward(ctx, x, W1, b1, W2, b2, T, inv, log_counts, w, scale, gram):
        n, H, U = x.shape[0], W1.shape[0], T.shape[0]
        x1 = torch.cat([x, x.new_ones(n, 1)], 1)  # [n, in+1]
        h1 = x.new_empty(n, H + 1)
        torch.mm(x1, torch.cat([W1, b1[:, None]], 1).T, out=h1[:, :H])
        h = h1[:, :H].relu_()  # [n, H] (a view)
        h1[:, H] = 1.0
        W2b = torch.cat([W2, b2[:, None]], 1)  # [D, H+1]
        fix = p_fix = scratch = None
        if gram:
            TW = T @ W2  # [U, H]: the targets pulled back through the output layer
            c = W2.T @ b2  # [H]
            R = x.new_empty(H + 1, H + U + 1)
            torch.mm(W2.T, W2, out=R[:H, :H])  # M = W2^T W2, symmetric
            R[H, :H] = c
            R[:H, H : H + U] = TW.T
            R[H, H : H + U] = T @ b2
            R[:H, H + U] = c
            R[H, H + U] = 0.0
            out = h1 @ R  # [n, H+U+1]
            k, r, hc = out[:, :H], out[:, H : H + U], out[:, H + U]
            # the backward's left operand [gr | gq | h * gq], allocated here to serve as the
            # scratch of the row dot products first
            scratch = x.new_empty(n, U + 1 + H)
            hk = torch.mul(h, k, out=scratch[:, U + 1 :]).sum(1)  # |W2 h|^2 + h.c
            bb = b2 @ b2
            q = hk + hc + bb  # |p|^2
            mag = hk.sub_(hc).add_(bb)  # |W2 h|^2 + |b2|^2
            fix = (q < CANCELLATION_RATIO * mag).nonzero().squeeze(1)
            if fix.numel():  # cancellation: those rows directly
                p_fix = h1[fix] @ W2b.T
                q[fix] = torch.linalg.vecdot(p_fix, p_fix)
                k[fix] = p_fix @ W2
                r[fix] = p_fix @ T.T
            keep = k
        else:
            p = h1 @ W2b.T  # [n, D]
            q = torch.linalg.vector_norm(p, dim=1).square_()
            r = p @ T.T
            keep = p
        # |p| clamped as the plain loss clamps it (a zero output has no direction)
        clamped = q < 1e-24
        norm = q.clamp_min(1e-24).sqrt_()
        a = scale / norm  # [n]
        logits = r.mul_(a[:, None])  # (a view into the GEMM's output in the Gram form)
        col = inv[:, None]
        pos = logits.gather(1, col)
        den = (logits + log_counts).scatter_(1, col, pos)
        m = den.amax(dim=1, keepdim=True)
        e = den.sub_(m).exp_()  # [n, U]
        esum = e.sum(dim=1)
        lse = m.squeeze(1) + esum.log()
        ctx.gram, ctx.fix, ctx.p_fix, ctx.scratch = gram, fix, p_fix, scratch
        ctx.save_for_backward(x1, W1, W2, b2, T, h1, keep, col, w, logits, e, esum, a, q,
                              clamped, scale)  # fmt: skip
        return w * (lse - pos.squeeze(1))

    @staticmethod
    def backward(ctx, g):
        if getattr(ctx, "used", False):  # its buffers were overwritten by the first backward
            raise RuntimeError("the fused head+loss backward runs once (no retain_graph)")
        ctx.used = True
        x1, W1, W2, b2, T, h1, keep, col, w, logits, e, esum, a, q, clamped, scale = (
            ctx.saved_tensors
        )
        need = ctx.needs_input_grad
        H, U = W1.shape[0], T.shape[0]
        h = h1[:, :H]
        gw = g * w
        G = e * (gw / esum)[:, None]  # dL/dlogits = gw * (softmax(den) - onehot(own))
        G.scatter_add_(1, col, -gw[:, None])
        rows = (G * logits).sum(dim=1)  # [n] = sum_u dL/dlogit * logit
        g_scale = rows.sum() / scale if need[9] else None
        # logits = r * scale / sqrt(q): dL/dr = G * a, dL/dq = -rows / (2 q)
        gq = torch.where(clamped, 0.0, -0.5 * rows / q)
        gW2 = gb2 = None
        if ctx.gram:
            k, fix, p_fix, L = keep, ctx.fix, ctx.p_fix, ctx.scratch
            gr = torch.mul(G, a[:, None], out=L[:, :U])  # dL/dr [n, U]
            TW = T @ W2
            # dL/dh = gr (T W2) + 2 gq * W2^T p   (k = W2^T p, overwritten)
            gh = k.mul_((2 * gq)[:, None]).addmm_(gr, TW)
            if need[3] or need[4]:
                # dL/dW2 = T^T (gr^T h) + 2 sum_i gq_i p_i h_i^T, the sum through the Gram
                # identity p_i = W2 h_i + b2 (S = h^T diag(gq) h, v = h^T gq), but for the
                # rows computed directly (their gq is large: left out of S, v, not subtracted)
                gs = gq
                if fix.numel():
                    gs = gq.clone()
                    gs[fix] = 0.0
                L[:, U] = gs
                torch.mul(h, gs[:, None], out=L[:, U + 1 :])
                S, Zv = _weighted_gram(L, h1, U + 1)
                Z, grsum = Zv[:U, :H], Zv[:U, H]  # gr^T h, gr.sum(0)
                v, gsum = Zv[U, :H], Zv[U, H]  # h^T gs, gs.sum()
                gW2 = torch.addmm(torch.outer(b2, v), W2, S).mul_(2).addmm_(T.T, Z)
                gb2 = (W2 @ v + b2 * gsum).mul_(2).addmv_(T.T, grsum)
                if fix.numel():
                    dp = (2 * gq[fix])[:, None] * p_fix
                    gW2.addmm_(dp.T, h[fix])
                    gb2.add_(dp.sum(0))
        else:
            p = keep
            # dL/dp = gr T + 2 gq p (overwriting p)
            dp = p.mul_((2 * gq)[:, None]).addmm_(G.mul_(a[:, None]), T)
            if need[3] or need[4]:
                gW2b = dp.T @ h1  # [D, H+1]
                gW2, gb2 = gW2b[:, :H].contiguous(), gW2b[:, H].contiguous()
            gh = dp @ W2
        # ReLU: h > 0 (in place)
        gh = torch.ops.aten.threshold_backward.grad_input(gh, h, 0, grad_input=gh)
        gW1 = gb1 = None
        if need[1] or need[2]:
            gW1b = (x1.T @ gh).T  # [H, in+1] (measured ~1.3x faster than gh.T @ x1 here)
            gW1, gb1 = gW1b[:, :-1].contiguous(), gW1b[:, -1].contiguous()
        gx = gh @ W1 if need[0] else None
        return gx, gW1, gb1, gW2, gb2, None, None, None, None, g_scale, None


def _weighted_gram(L: torch.Tensor, h1: torch.Tensor, extra: int):
    """``(S [H,H], E [extra, H+1])`` from ``L = [E_rows | h * gq]`` (``[n, extra + H]``) and
    ``h1 = [h | 1]``: ``S = (h * gq)^T h`` (symmetric: blocks above the diagonal multiplied,
    mirrored below) and ``E = L[:, :extra]^T h1``, the latter in the first block's GEMM."""
    H = h1.shape[1] - 1
    e = [H * i // GRAM_BLOCKS for i in range(GRAM_BLOCKS + 1)]
    S = h1.new_empty(H, H)
    first = L[:, : extra + e[1]].T @ h1  # [extra + e1, H+1]
    E = first[:extra]
    S[: e[1]] = first[extra:, :H]
    for i in range(1, GRAM_BLOCKS):
        lo, hi = e[i], e[i + 1]
        torch.mm(L[:, extra + lo : extra + hi].T, h1[:, lo:H], out=S[lo:hi, lo:])
        S[lo:hi, :lo] = S[:lo, lo:hi].T
    return S, E
