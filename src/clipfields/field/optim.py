"""Adam for the hash table, fast on a CPU.

A dense Adam step over the paper table (``[16,044,115, 8]``, 128M parameters) reads and writes
parameter, gradient and both moments: ~3.6 GB of memory traffic, several hundred ms on 2 cores,
more than the rest of a training step. A batch of 12,544 points touches only ~1.5M of the 16M
rows, so :class:`TableAdam` can update just those (``lazy=True``).

Rows "touched by the batch" are the rows that some point of the batch interpolates with a
non-zero trilinear weight. With the C++ hash grid the kernel hands the exact list over
(:func:`clipfields.field.cpp.touched_rows`); otherwise (torch backend, or ``table.grad`` edited
in place) they are the rows of ``table.grad`` with a non-zero entry, found by a scan.
"""

from __future__ import annotations

import torch

from clipfields.field import cpp


def _ext():
    try:
        return cpp.load_extension()
    except Exception:
        return None


class TableAdam(torch.optim.Optimizer):
    """Adam (L2 weight decay, as ``torch.optim.Adam(weight_decay=wd)``) for one table parameter.

    Per element, with step count ``t`` (number of ``step()`` calls that had a gradient)::

        g = grad + weight_decay * p
        m = beta1 * m + (1 - beta1) * g            (computed as lerp, like torch)
        v = beta2 * v + (1 - beta2) * g * g
        p = p - lr / (1 - beta1**t) * m / (sqrt(v) / sqrt(1 - beta2**t) + eps)

    ``lazy=False`` applies this to every element: exactly ``torch.optim.Adam`` (same order of
    operations; tested equal over several steps), fused in C++/OpenMP when the extension builds.

    ``lazy=True`` applies it **only to the rows touched by the current batch** (see the module
    docstring), like ``torch.optim.SparseAdam``. This deviates from dense Adam in three ways:

    - the moments of untouched rows are *not* decayed that step (dense Adam would shrink ``m``
      by ``beta1`` and keep moving the parameter with the remaining momentum);
    - L2 weight decay acts on touched rows only (dense Adam decays every row every step, even
      rows no point has seen for a long time);
    - bias correction uses the global step count ``t``, not a per-row count.

    When every row is touched every step, lazy and dense are identical (tested).

    Args:
        table: the ``[rows, F]`` float32/float64 CPU parameter (``HashGrid.table``).
        lr: learning rate (a scheduler may change ``param_groups[0]["lr"]``).
        betas: ``(beta1, beta2)``.
        eps: added to the denominator. Default ``1e-8``, torch's Adam default, which is what the
            CLIP-Fields reference training uses (tiny-cuda-nn's own optimizer uses ``1e-15``;
            with hash-table gradients of ~1e-6 this changes the effective step size, so pass
            ``eps=1e-15`` to reproduce Instant-NGP).
        weight_decay: L2 coefficient added to the gradient (not decoupled, not AdamW).
        lazy: update touched rows only (above) instead of the whole table.
        consume_grad: when the gradient is the C++ kernel's buffer, zero the rows it read in the
            same pass (``lazy=True`` only). This saves the next backward a pass over ~1.5M
            random rows; the catch is that after ``step()`` ``table.grad`` reads all zero, so
            inspect or clip it *before* ``step()``.

    Use it like any optimizer: ``loss.backward(); opt.step(); opt.zero_grad()``.
    ``state_dict()`` is a flat ``dict[str, Tensor]`` (safetensors-ready); see there.
    """

    def __init__(
        self,
        table: torch.nn.Parameter,
        lr: float = 1e-4,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        weight_decay: float = 3e-3,
        lazy: bool = True,
        consume_grad: bool = True,
    ):
        if not isinstance(table, torch.Tensor) or table.dim() != 2:
            raise TypeError("TableAdam optimizes one [rows, F] table tensor")
        if table.dtype not in (torch.float32, torch.float64) or table.is_cuda:
            raise TypeError("TableAdam supports float32/float64 CPU tables")
        if not (lr >= 0 and eps >= 0 and weight_decay >= 0):
            raise ValueError(f"invalid lr/eps/weight_decay {lr}/{eps}/{weight_decay}")
        if not (0 <= betas[0] < 1 and 0 <= betas[1] < 1):
            raise ValueError(f"invalid betas {betas}")
        defaults = dict(lr=lr, betas=tuple(betas), eps=eps, weight_decay=weight_decay)
        super().__init__([table], defaults)
        self.table = table
        self.lazy = bool(lazy)
        self.consume_grad = bool(consume_grad)
        self.step_count = 0
        ext = _ext()
        # both moments of a row side by side ([rows, 2, F]): for F = 8 float32 they share one
        # 64-byte cache line, one random memory access per row fewer in the lazy step
        self._moments = self._zeros((table.shape[0], 2, table.shape[1]), table.dtype, ext)
        self.exp_avg = self._moments[:, 0]  # [rows, F] views
        self.exp_avg_sq = self._moments[:, 1]
        #: what the last step did: {"rows": rows updated, "path": "cpp-rows" | "cpp-scan" |
        #: "cpp-dense" | "torch-rows" | "torch-dense"}
        self.last_step_info: dict = {}

    @staticmethod
    def _zeros(shape, dtype, ext) -> torch.Tensor:
        t = torch.empty(shape, dtype=dtype)
        if ext is not None:
            ext.advise_hugepages(t)  # random row access: 2 MiB pages spare the TLB
        return t.zero_()

    # -----------------------------------------------------------------------------------------
    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop the table gradient (``set_to_none``, default) or zero it in place.

        In-place zeroing of the C++ kernel's buffer costs O(touched rows), not a 490 MiB memset.
        """
        if self.table.grad is None:
            return
        if set_to_none:
            self.table.grad = None
        elif not cpp.zero_touched_(self.table):
            self.table.grad.zero_()

    @torch.no_grad()
    def step(self, closure=None):
        """One Adam update from ``table.grad`` (no-op when it is None); returns the closure's loss."""
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        grad = self.table.grad
        if grad is None:
            return loss
        if grad.is_sparse:
            raise TypeError("TableAdam expects a dense gradient")
        group = self.param_groups[0]
        lr, (b1, b2), eps, wd = group["lr"], group["betas"], group["eps"], group["weight_decay"]
        self.step_count += 1
        t = self.step_count
        p = self.table.data
        ext = _ext() if p.is_contiguous() else None
        if ext is not None:
            g = grad if grad.is_contiguous() else grad.contiguous()
            if g.dtype != p.dtype:
                g = g.to(p.dtype)
            if not self.lazy:
                ext.adam_step(p, g, self.exp_avg, self.exp_avg_sq, _EMPTY, True,
                              lr, b1, b2, eps, wd, t, False)  # fmt: skip
                self.last_step_info = {"rows": p.shape[0], "path": "cpp-dense"}
                return loss
            rows = cpp.touched_rows(self.table)
            path = "cpp-rows"
            if rows is None:
                rows = ext.nonzero_rows(g)
                path = "cpp-scan"
            consume = self.consume_grad and path == "cpp-rows"
            ext.adam_step(p, g, self.exp_avg, self.exp_avg_sq, rows, False,
                          lr, b1, b2, eps, wd, t, consume)  # fmt: skip
            if consume:
                st = cpp.grad_state(self.table)
                st.rows = _EMPTY
                st.starts = _EMPTY
            self.last_step_info = {"rows": int(rows.numel()), "path": path}
            return loss
        # pure torch fallback (no compiler): the same arithmetic as torch.optim.Adam
        g = grad.to(p.dtype)
        if not self.lazy:
            _adam_torch(p, g, self.exp_avg, self.exp_avg_sq, lr, b1, b2, eps, wd, t)
            self.last_step_info = {"rows": p.shape[0], "path": "torch-dense"}
            return loss
        rows = (g != 0).any(dim=1).nonzero().squeeze(1)
        pr, mr, vr = p[rows], self.exp_avg[rows], self.exp_avg_sq[rows]
        _adam_torch(pr, g[rows], mr, vr, lr, b1, b2, eps, wd, t)
        p[rows], self.exp_avg[rows], self.exp_avg_sq[rows] = pr, mr, vr
        self.last_step_info = {"rows": int(rows.numel()), "path": "torch-rows"}
        return loss

    # -----------------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Flat tensors only (save with ``safetensors.torch.save_file``).

        Keys: ``step`` (int64 scalar), ``exp_avg``, ``exp_avg_sq`` (``[rows, F]`` contiguous
        copies: 2 x 490 MiB for the paper table), ``lr``, ``beta1``, ``beta2``, ``eps``, ``weight_decay`` (float64
        scalars) and ``lazy`` (int64 scalar, 0/1).
        """
        g = self.param_groups[0]
        f64 = torch.float64
        return {
            "step": torch.tensor(self.step_count, dtype=torch.int64),
            "exp_avg": self.exp_avg.contiguous(),
            "exp_avg_sq": self.exp_avg_sq.contiguous(),
            "lr": torch.tensor(g["lr"], dtype=f64),
            "beta1": torch.tensor(g["betas"][0], dtype=f64),
            "beta2": torch.tensor(g["betas"][1], dtype=f64),
            "eps": torch.tensor(g["eps"], dtype=f64),
            "weight_decay": torch.tensor(g["weight_decay"], dtype=f64),
            "lazy": torch.tensor(int(self.lazy), dtype=torch.int64),
        }

    def load_state_dict(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Restore a :meth:`state_dict` exactly (moments copied in place, hyper-parameters set).

        Raises:
            ValueError: a key is missing or the moments' shape differs from the table's.
        """
        need = ["step", "exp_avg", "exp_avg_sq", "lr", "beta1", "beta2", "eps", "weight_decay",
                "lazy"]  # fmt: skip
        missing = [k for k in need if k not in state_dict]
        if missing:
            raise ValueError(f"TableAdam state is missing {missing}")
        for k in ("exp_avg", "exp_avg_sq"):
            if tuple(state_dict[k].shape) != tuple(self.table.shape):
                raise ValueError(
                    f"TableAdam state {k} has shape {list(state_dict[k].shape)}, the table "
                    f"{list(self.table.shape)}"
                )
        self.exp_avg.copy_(state_dict["exp_avg"])
        self.exp_avg_sq.copy_(state_dict["exp_avg_sq"])
        self.step_count = int(state_dict["step"])
        g = self.param_groups[0]
        g["lr"] = float(state_dict["lr"])
        g["betas"] = (float(state_dict["beta1"]), float(state_dict["beta2"]))
        g["eps"] = float(state_dict["eps"])
        g["weight_decay"] = float(state_dict["weight_decay"])
        self.lazy = bool(int(state_dict["lazy"]))


_EMPTY = torch.empty(0, dtype=torch.int64)


def _adam_torch(p, g, m, v, lr, b1, b2, eps, wd, t) -> None:
    """In-place Adam on tensors, op for op as ``torch.optim.Adam``'s single-tensor path."""
    if wd != 0:
        g = g.add(p, alpha=wd)
    m.lerp_(g, 1 - b1)
    v.mul_(b2).addcmul_(g, g, value=1 - b2)
    bc1 = 1 - b1**t
    bc2 = 1 - b2**t
    denom = (v.sqrt() / bc2**0.5).add_(eps)
    p.addcdiv_(m, denom, value=-(lr / bc1))
