"""The C++/OpenMP CPU hash grid kernel (:func:`hash_encode`) and its persistent gradient buffer.

The extension (``csrc/hashgrid.cpp``) is compiled on first use with
:func:`torch.utils.cpp_extension.load` (ninja, ``-O3 -march=native -fopenmp -ffp-contract=off``)
into ``clipfields.paths.cache_dir() / "torch_extensions" / <source hash>``, so an edit of the
source (or another torch version / Python / CPU) gives a fresh build and an unchanged one loads in
milliseconds, from any venv (:func:`_load_built`).

Table gradient, and why ``table.grad`` is a view of a reused buffer
--------------------------------------------------------------------
A fresh zero gradient for the paper table (``[16,044,115, 8] float32``, 490 MiB) costs more
than the whole kernel, so each table owns one persistent gradient buffer ``buf`` of its shape.
A batch touches only ~1.5M of its 16M rows; the backward zeroes the rows the previous backward
touched, scatters the new gradient (OpenMP over levels: each level owns a disjoint row range, so
no atomics) and records the touched rows. The Function returns a *view* of ``buf``; autograd
steals it, so after ``loss.backward()`` ``table.grad`` shares memory with ``buf`` (no copy).

Rules that keep this exact (all are checked, none are assumptions):

- ``table.grad is None`` at backward (``zero_grad(set_to_none=True)``, torch's default): reset
  path as above.
- ``table.grad`` is already the buffer view (gradient accumulation over several backwards, or
  ``zero_grad(set_to_none=False)``): the new gradient is added into the buffer in place and the
  Function returns ``None`` for the table, so autograd does not add it twice.
- several uses of the table in one graph (two ``hash_encode`` calls before one backward): the
  second and later calls of that backward accumulate into the buffer, like the previous rule.
- ``torch.autograd.grad(..., inputs=[table])`` (gradcheck, functional code): a fresh tensor.
- someone modified ``table.grad`` in place (``mul_`` by a clipping factor, ``zero_()``...): the
  buffer's version counter shows it; the next reset zeroes the whole buffer (slow, exact) and
  the touched-row list is marked incomplete.

Consequence for users: ``table.grad`` is valid until the next backward through this table; clone
it to keep it longer. :class:`clipfields.field.optim.TableAdam` (``lazy=True``) reads the
touched-row list through :func:`touched_rows`, and by default (``consume_grad=True``) zeroes the
rows it read in the same pass, so the next backward has nothing to zero (after ``step()`` the
gradient reads zero). Call :func:`use_hugepages_` on the table once after creating it (2 MiB
pages; the gradient buffer and TableAdam's moments get them automatically).

Positions get **no gradient**: the backward raises if ``x`` requires one (use the ``"torch"``
backend for that).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import sysconfig
import threading
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from clipfields import cpu
from clipfields.errors import ClipFieldsError
from clipfields.files import atomic_write_json
from clipfields.paths import cache_dir

if TYPE_CHECKING:  # annotations only: hashgrid imports this kernel, not the other way round
    from clipfields.field.hashgrid import HashGridConfig

_SOURCES = [Path(__file__).with_name("csrc") / "hashgrid.cpp"]
_CFLAGS = ["-O3", "-march=native", "-fopenmp", "-ffp-contract=off"]
_LDFLAGS = ["-fopenmp"]

_ext = None
_ext_error: Exception | None = None
_lock = threading.Lock()


class ExtensionBuildError(ClipFieldsError):
    """The C++ hash grid extension could not be built or loaded (no compiler, build failure)."""


def build_dir() -> Path:
    """Build folder of the current sources: ``cache_dir()/torch_extensions/<hash>``.

    The hash covers the source text, the compile flags, the torch version and the CPU model and
    flags (``-march=native`` code must not be shared between different CPUs).
    """
    h = hashlib.sha256()
    for src in _SOURCES:
        h.update(src.read_bytes())
    h.update(" ".join(_CFLAGS + _LDFLAGS).encode())
    h.update(torch.__version__.encode())
    h.update(sysconfig.get_config_var("EXT_SUFFIX").encode())  # the Python ABI the module is for
    h.update(cpu.signature().encode())
    return cache_dir() / "torch_extensions" / h.hexdigest()[:16]


#: Written into a build folder once torch built and loaded the module there: the module is
#: whole, and what the folder's hash covers (sources, flags, torch, Python ABI, CPU) is all it
#: depends on.
BUILT_MARK = "clipfields-built.json"
_MODULE = "clipfields_hashgrid"


def _load_built(d: Path):
    """The module built earlier in ``d`` (its :data:`BUILT_MARK` there), imported as it is, or
    None. torch's loader is not asked: its build file also names the include paths of the
    venv that built it, so another venv with the same torch (a fresh clone's ``make setup``)
    would rebuild the same code (~30 s)."""
    import importlib.util

    so = d / f"{_MODULE}.so"
    if not (d / BUILT_MARK).is_file() or not so.is_file():
        return None
    spec = importlib.util.spec_from_file_location(_MODULE, so)
    try:
        mod = importlib.util.module_from_spec(spec)  # (an extension is opened here)
        spec.loader.exec_module(mod)
    except (ImportError, OSError):  # damaged since: torch's loader builds it again
        (d / BUILT_MARK).unlink(missing_ok=True)
        return None
    return mod


#: torch's own build lock in a build folder (``torch.utils.cpp_extension``'s ``FileBaton``): a
#: file that exists while a process builds, removed when it is done, waited on by the others.
TORCH_BATON = "lock"


@contextlib.contextmanager
def _build_lock(d: Path):
    """Hold ``d/.clipfields-build.lock`` (an ``flock``: the kernel drops it when its holder
    dies) around torch's build and load. torch's baton file outlives a process killed while it
    built (SIGKILL, a CI job cancelled): every later start then waited on it forever, silently.
    Every clipfields process takes this lock first, so a baton found while holding it was left
    by a dead builder and is removed."""
    import fcntl

    with open(d / ".clipfields-build.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            (d / TORCH_BATON).unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def load_extension():
    """Build (first call) or load the C++ extension; returns the module.

    Raises:
        ExtensionBuildError: no C++ compiler on ``PATH`` (``$CXX`` or ``c++``), or the build
            failed (the message carries the compiler's last output lines). A failure is
            remembered: later calls raise the same error without retrying.
    """
    global _ext, _ext_error
    if _ext is not None:
        return _ext
    with _lock:
        if _ext is not None:
            return _ext
        if _ext_error is not None:
            raise _ext_error
        cxx = os.environ.get("CXX", "c++")
        if shutil.which(cxx) is None:
            _ext_error = ExtensionBuildError(
                f"no C++ compiler found ({cxx!r} is not on PATH): install g++ (e.g. "
                "`apt-get install g++`) or set $CXX; the C++ hash grid needs one"
            )
            raise _ext_error
        from torch.utils.cpp_extension import load

        d = build_dir()
        d.mkdir(parents=True, exist_ok=True)
        try:
            with _build_lock(d):
                _ext = _load_built(d)
                if _ext is None:
                    _ext = load(
                        name=_MODULE,
                        sources=[str(s) for s in _SOURCES],
                        extra_cflags=list(_CFLAGS),  # load() appends to the lists it gets
                        extra_ldflags=list(_LDFLAGS),
                        build_directory=str(d),
                        verbose=False,
                    )
                    atomic_write_json(d / BUILT_MARK, {"torch": torch.__version__,
                                                       "cpu": cpu.signature()})  # fmt: skip
        except Exception as e:  # compiler errors surface as RuntimeError / CalledProcessError
            lines = str(e).strip().splitlines()
            msg = [ln for ln in lines if "error" in ln.lower()][:6] or lines[-8:]
            _ext_error = ExtensionBuildError(
                f"building the C++ hash grid in {d} failed: " + " | ".join(msg)
            )
            raise _ext_error from e
        return _ext


def use_hugepages_(table: torch.Tensor) -> bool:
    """Move ``table``'s data onto memory backed by 2 MiB transparent huge pages, in place.

    Random row access over a 490 MiB table misses the TLB on almost every access with 4 KiB
    pages; on the development machine this made the forward ~14% faster (19.6 vs 22.7 ms CPU,
    one thread, same process, interleaved runs). The tensor object (and a Parameter's identity)
    is kept; only ``table.data`` changes, so call it *before* views of the data are taken (e.g.
    right after creating the grid, before building optimizers that copy it). Needs the
    extension and THP in ``madvise`` or ``always`` mode; returns False (nothing changed) otherwise.
    """
    try:
        ext = load_extension()
    except ExtensionBuildError:
        return False
    if not table.is_contiguous() or table.is_cuda:
        return False
    new = torch.empty(table.shape, dtype=table.dtype)
    if not ext.advise_hugepages(new):
        return False
    with torch.no_grad():
        new.copy_(table.detach())
    table.data = new
    return True


def gather_rows(
    table: torch.Tensor, idx: torch.Tensor, prefetch_distance: int = 64
) -> torch.Tensor:
    """Sum of the rows ``table[idx]`` as ``[F] float64``, computed by a pure random-gather kernel.

    A benchmark of the hash grid's memory access pattern (used by
    :func:`benchmarks.limits.gather_rate_cpp`): OpenMP over ``idx`` with the kernel's threads,
    each thread prefetching the row ``prefetch_distance`` indices ahead (the kernel runs 8 points
    x 8 corners = 64 rows ahead) and adding every row into its own accumulators, so that no load
    can be optimized away.

    Args:
        table: contiguous ``[R, F] float32`` CPU tensor, ``1 <= F <= 64``.
        idx: contiguous ``[M] int64`` CPU tensor, every entry in ``[0, R)``.
        prefetch_distance: indices ahead to prefetch (0: no software prefetch).

    Raises:
        ExtensionBuildError: the extension cannot be built.
        RuntimeError: wrong dtype, shape or layout, or an index out of range (the message names
            the first offending index and its position).
    """
    return load_extension().gather_rows(table, idx, int(prefetch_distance))


def _layout(config: HashGridConfig) -> tuple[list[int], list[int], list[bool], int]:
    offsets, _, dense = config.level_layout()
    return offsets, config.resolutions(), dense, config.log2_table_size


# ---------------------------------------------------------------------------------------------
# persistent gradient state, one per table tensor


@dataclass
class GradState:
    """The reusable gradient buffer of one table and the rows its last backward touched.

    Attributes:
        buf: ``[rows, F]`` gradient buffer, same dtype as the table.
        mask: touched-row bitmap, ``[words] int64`` (:func:`bitmap_words`), all zero between calls.
        rows: ``[K] int64`` rows that may be non-zero in ``buf``, each once, ascending.
        starts: ``[L+1] int64``, level l's rows are ``rows[starts[l]:starts[l+1]]``.
        version: ``buf._version`` after our last write (detects in-place edits by others).
        complete: False when ``buf`` may be non-zero outside ``rows`` (then ``rows`` is unusable).
        task: autograd graph task of the last reset (several uses of the table in one backward).
    """

    buf: torch.Tensor
    mask: torch.Tensor
    rows: torch.Tensor = field(default_factory=lambda: torch.empty(0, dtype=torch.int64))
    starts: torch.Tensor = field(default_factory=lambda: torch.empty(0, dtype=torch.int64))
    version: int = 0
    complete: bool = True
    task: int = -2

    def is_buffer(self, grad: torch.Tensor | None) -> bool:
        """Whether ``grad`` is (a full view of) this buffer."""
        return (
            grad is not None
            and grad.data_ptr() == self.buf.data_ptr()
            and grad.shape == self.buf.shape
            and grad.stride() == self.buf.stride()
            and grad.dtype == self.buf.dtype
        )


_states: dict[int, tuple[weakref.ref, GradState]] = {}


def grad_state(table: torch.Tensor, config: HashGridConfig | None = None) -> GradState | None:
    """The :class:`GradState` of ``table``, or None; created on demand when ``config`` is given."""
    key = id(table)
    entry = _states.get(key)
    if entry is not None:
        ref, st = entry
        if ref() is table and st.buf.shape == table.shape and st.buf.dtype == table.dtype:
            return st
        _states.pop(key, None)
    if config is None:
        return None
    buf = torch.empty(table.shape, dtype=table.dtype)
    try:
        load_extension().advise_hugepages(buf)  # random row access: 2 MiB pages spare the TLB
    except ExtensionBuildError:
        pass
    st = GradState(buf=buf.zero_(), mask=torch.zeros(bitmap_words(config), dtype=torch.int64))
    st.version = st.buf._version
    _states[key] = (weakref.ref(table, lambda _r, k=key: _states.pop(k, None)), st)
    return st


def bitmap_words(config: HashGridConfig) -> int:
    """Words of the touched-row bitmap: ``ceil(rows_l / 64)`` summed over levels, with
    ``rows_l`` the rows level l owns (padding included, as the kernel counts them)."""
    offsets, _, _ = config.level_layout()
    return sum((b - a + 63) // 64 for a, b in zip(offsets, offsets[1:], strict=False))


def touched_rows(table: torch.Tensor) -> torch.Tensor | None:
    """Rows of ``table.grad`` that can be non-zero, when the kernel knows them exactly.

    Returns ``[K] int64`` (each row once, ascending) when ``table.grad`` is the kernel's buffer,
    unmodified since the kernel wrote it; otherwise None (the caller must look at the values).
    """
    st = grad_state(table)
    if st is None or not st.complete or not st.is_buffer(table.grad):
        return None
    if st.buf._version != st.version:
        return None
    return st.rows


def zero_touched_(table: torch.Tensor) -> bool:
    """Zero ``table.grad`` in place in O(touched rows) when it is the kernel's buffer.

    Returns False (nothing done) when the rows are not known; then zero it yourself.
    """
    st = grad_state(table)
    rows = touched_rows(table)
    if st is None or rows is None:
        return False
    load_extension().zero_rows(st.buf, rows)
    st.rows = torch.empty(0, dtype=torch.int64)
    st.starts = torch.empty(0, dtype=torch.int64)
    return True


def _graph_task_accumulates(ctx) -> bool:
    """True when this backward accumulates into ``table.grad`` (``.backward()``), False for
    ``torch.autograd.grad(..., inputs=[table])`` (the gradient is captured, not accumulated)."""
    try:
        node = ctx.next_functions[1][0]
        if node is None:
            return False
        return bool(torch._C._will_engine_execute_node(node))
    except Exception:  # autograd.grad() with the leaf as input raises; or private API missing
        return False


def _graph_task_id() -> int | None:
    """Id of the running backward (None if this torch cannot tell: then no buffer reuse)."""
    try:
        return int(torch._C._current_graph_task_id())
    except Exception:
        return None


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, config):
        ext = load_extension()
        offsets, res, dense, log2t = _layout(config)
        xc = x.detach().to(table.dtype).contiguous()
        out = ext.forward(xc, table.detach().contiguous(), offsets, res, dense, log2t)
        ctx.save_for_backward(xc, table)
        ctx.config = config
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        if ctx.needs_input_grad[0]:
            raise RuntimeError(
                "the C++ hash grid gives no gradient with respect to positions; "
                "use HashGrid(backend='torch') if you need one"
            )
        if not ctx.needs_input_grad[1]:
            return None, None, None
        ext = load_extension()
        xc, table = ctx.saved_tensors
        offsets, res, dense, log2t = _layout(ctx.config)
        g = grad_out.to(table.dtype).contiguous()
        empty = torch.empty(0, dtype=torch.int64)

        task = _graph_task_id()
        if task is None or not table.is_leaf or not _graph_task_accumulates(ctx):
            fresh = torch.zeros_like(table, memory_format=torch.contiguous_format)
            mask = torch.zeros(bitmap_words(ctx.config), dtype=torch.int64)
            ext.backward(xc, g, fresh, mask, empty, empty, 1, offsets, res, dense, log2t)
            return None, fresh, None

        st = grad_state(table, ctx.config)
        same_task = st.task == task and task >= 0
        if same_task or st.is_buffer(table.grad):
            # table.grad (or a gradient pending in this backward) already is the buffer: add
            # into it and return None so that autograd does not add it a second time.
            if st.buf._version != st.version:
                st.complete = False  # someone changed it in place: rows may be non-zero anywhere
            st.rows, st.starts = ext.backward(
                xc, g, st.buf, st.mask, st.rows, st.starts, 1, offsets, res, dense, log2t
            )
            st.version = st.buf._version
            return None, None, None

        if not st.complete or st.buf._version != st.version:
            st.buf.zero_()
            st.rows, st.starts = empty, empty
        st.rows, st.starts = ext.backward(
            xc, g, st.buf, st.mask, st.rows, st.starts, 0, offsets, res, dense, log2t
        )
        st.version = st.buf._version
        st.complete = True
        st.task = task
        return None, st.buf.view_as(st.buf), None


def hash_encode(x: torch.Tensor, table: torch.Tensor, config: HashGridConfig) -> torch.Tensor:
    """Hash encoding with the C++ kernel; same result as ``hash_encode_reference``.

    Args:
        x: ``[N,3]`` positions in ``[0,1]`` (clamped; NaN is treated as 0), any float dtype
            (converted to the table's). No gradient flows to ``x``.
        table: ``[rows, F]`` float32 or float64 CPU parameter, layout of ``hashgrid.py``.
        config: the grid's layout.

    Returns:
        ``[N, L*F]`` features, dtype of ``table``, differentiable in ``table``; see the module
        docstring for where the table gradient lives.
    """
    if table.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"C++ hash grid supports float32 and float64 tables, not {table.dtype}")
    if x.dim() != 2 or x.shape[1] != 3:
        raise ValueError(f"positions must be [N,3], got {list(x.shape)}")
    return _HashEncode.apply(x, table, config)
