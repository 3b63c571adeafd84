"""The feature store: streamed safetensors files, projection, int8 codes, chunked search."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import load_file

import clipfields.store._search as store_search
from clipfields import cpu
from clipfields.errors import ClipFieldsError, RunError
from clipfields.store import (
    FeatureStore,
    HeadStore,
    StoreConfig,
    StreamedSafetensors,
    fit_basis,
    mmap_safetensors,
    open_store,
    quality,
    write_store,
)


class LowRankField:
    """A stand-in field: semantic outputs in a random ``rank``-dim subspace of ``dim`` dims
    (plus a little noise), an instance head; what the store needs of a ClipField."""

    def __init__(self, dim=96, rank=10, noise=0.01, instances=3, seed=0):
        rng = np.random.default_rng(seed)
        self.U = torch.from_numpy(
            np.linalg.qr(rng.normal(size=(dim, rank)))[0].T.astype(np.float32)
        )
        self.A = torch.from_numpy(rng.normal(size=(3, rank)).astype(np.float32))
        self.noise, self.dim, self.instances = noise, dim, instances
        self.head_names = ["semantic", "instance"]

        class _Lin:
            def __init__(self, n):
                self.out_features = n

        self.heads = {"semantic": [None, None, _Lin(dim)], "instance": [None, None, _Lin(4)]}

    def __call__(self, x, heads=None):
        z = torch.sin(3 * x @ self.A)  # smooth in space
        f = z @ self.U
        g = torch.Generator().manual_seed(int(x.sum().item() * 1000) % (2**31))
        f = f + self.noise * torch.randn(f.shape, generator=g)
        inst = torch.stack([x[:, 0], -x[:, 0], x[:, 1], -x[:, 1]], 1)
        return {"semantic": f, "instance": inst}


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_streamed_safetensors_is_a_safetensors_file(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {
        "b": rng.normal(size=(5, 3)).astype(np.float32),
        "i": rng.integers(-5, 5, 7).astype(np.int32),
        "h": rng.normal(size=(4, 2)).astype(np.float16),
        "c": rng.integers(-127, 127, (9, 3)).astype(np.int8),
        "empty": np.zeros((0, 4), np.float32),
    }
    w = StreamedSafetensors(tmp_path / "x.safetensors",
                            [(k, v.dtype, v.shape) for k, v in arrays.items()], {"a": "1"})  # fmt: skip
    for k, v in arrays.items():
        w.array(k)[...] = v
    assert not (tmp_path / "x.safetensors").exists()  # only renamed into place on commit
    w.commit()
    back = load_file(str(tmp_path / "x.safetensors"))  # the library's own reader
    mm, meta = mmap_safetensors(tmp_path / "x.safetensors")
    assert meta == {"a": "1"}
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v)
        np.testing.assert_array_equal(mm[k], v)
    assert isinstance(mm["c"], np.memmap) and mm["c"].dtype == np.int8
    w2 = StreamedSafetensors(tmp_path / "y.safetensors", [("a", np.float32, (3,))])
    w2.abort()
    assert not list(tmp_path.glob("*y.safetensors*"))


def test_mmap_refuses_a_damaged_file(tmp_path):
    p = tmp_path / "x.safetensors"
    p.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    with pytest.raises(RunError, match="x.safetensors: unreadable"):
        mmap_safetensors(p)
    with pytest.raises(RunError, match="missing"):
        mmap_safetensors(tmp_path / "nope.safetensors")


def test_fit_basis_keeps_the_energy_asked_for():
    rng = np.random.default_rng(1)
    U = np.linalg.qr(rng.normal(size=(64, 20)))[0]
    f = unit(rng.normal(size=(5000, 20)) * np.linspace(3, 0.1, 20) @ U.T)
    basis, kept = fit_basis(f, None, 0.99)
    assert basis.shape[1] == 64 and basis.shape[0] % 16 == 0 and kept >= 0.99
    np.testing.assert_allclose(basis @ basis.T, np.eye(len(basis)), atol=1e-5)  # orthonormal
    b2, k2 = fit_basis(f, 8, 0.99)
    assert b2.shape == (8, 64) and k2 < 0.99
    assert fit_basis(f, 64, 0.5) == (None, 1.0)  # all dims: no projection


@pytest.mark.parametrize("int_mm", [True, False])
def test_int8_scores_match_the_decoded_features(monkeypatch, int_mm):
    """The search computes exactly the dot products of the stored (decoded) features, chunk by
    chunk, on either kernel (integer products with a two-part int8 query, or float chunks)."""
    monkeypatch.setattr(store_search, "_INT_MM", None if int_mm else False)
    with cpu.override(int8_dot=True):  # the integer kernel's branch on any CPU
        _check_int8_scores_match_the_decoded_features()


def _check_int8_scores_match_the_decoded_features():
    rng = np.random.default_rng(2)
    codes = rng.integers(-127, 128, (1000, 32)).astype(np.int8)
    scale = rng.uniform(0.001, 0.01, 1000).astype(np.float32)
    basis = np.linalg.qr(rng.normal(size=(80, 32)))[0].T.astype(np.float32)
    h = HeadStore(codes, scale, basis, chunk=77)
    E = unit(rng.normal(size=(3, 80))).astype(np.float32)
    ref = (codes.astype(np.float64) * scale[:, None]) @ (basis.astype(np.float64) @ E.T)
    got = h.scores(E)
    assert got.shape == (1000, 3) and got.dtype == np.float32
    # the two-part int8 query: each coordinate of B e within s / 508, s = max|B e| / 127
    s = np.abs(basis @ E.T).max(0) / 127
    bound = (np.abs(codes).sum(1) * scale)[:, None] * s / 508
    assert (np.abs(got - ref) <= bound + 1e-6 * np.abs(ref).max()).all()
    ids, best = h.best(E)
    np.testing.assert_array_equal(best, got.max(1))
    np.testing.assert_array_equal(ids, got.argmax(1))
    assert torch.get_num_threads() >= 1  # restored after the one-thread search


@settings(max_examples=25, deadline=None)
@given(m=st.integers(1, 300), k=st.integers(1, 96), n=st.integers(1, 6),
       chunk=st.integers(1, 128), seed=st.integers(0, 2**16))  # fmt: skip
def test_int8_scores_agree_with_or_without_torch(m, k, n, chunk, seed):
    """torch's integer kernel (a process that has torch loaded) and numpy's float32 chunks (a
    one-shot query, torch never imported) give the same scores, within the two-part int8
    query's rounding."""
    rng = np.random.default_rng(seed)
    codes = rng.integers(-127, 128, (m, k)).astype(np.int8)
    scale = rng.uniform(0.001, 0.01, m).astype(np.float32)
    h = HeadStore(codes, scale, None, chunk=chunk)
    E = rng.normal(size=(n, k)).astype(np.float32)
    try:
        store_search._INT_MM = None
        with cpu.override(int8_dot=True):  # the integer kernel's branch on any CPU
            with_torch = h.scores(E)
        assert store_search._INT_MM is not None  # the torch kernel was tried (torch is loaded)
        store_search._INT_MM = False
        without = h.scores(E)
    finally:
        store_search._INT_MM = None
    s = np.abs(E).max(1) / 127  # the high part's step, per query
    bound = (np.abs(codes).sum(1) * scale)[:, None] * s / 508
    assert (np.abs(with_torch - without) <= bound + 1e-6 * np.abs(without).max()).all()


@pytest.mark.parametrize("int8_dot", [True, False])
def test_the_int8_kernel_follows_the_cpus_int8_units(monkeypatch, int8_dot):
    """With torch loaded, ``torch._int_mm`` runs only on a CPU with int8 dot-product units
    (VNNI, AMX-INT8); on AVX2 alone numpy's float32 chunks are the faster kernel (about 5x on
    an AMD EPYC Zen 2), so the search takes them."""
    calls = []
    real = torch._int_mm

    def counting(a, b):
        calls.append(a.shape)
        return real(a, b)

    monkeypatch.setattr(store_search, "_INT_MM", None)
    monkeypatch.setattr(torch, "_int_mm", counting)
    rng = np.random.default_rng(4)
    codes = rng.integers(-127, 128, (300, 16)).astype(np.int8)
    h = HeadStore(codes, np.full(300, 0.01, np.float32), None, chunk=100)
    E = rng.normal(size=(2, 16)).astype(np.float32)
    with cpu.override(int8_dot=int8_dot):
        got = h.scores(E)
    # the probe runs one product; the search, one a chunk
    assert len([c for c in calls if c[0] == 100]) == (3 if int8_dot else 0)
    ref = (codes.astype(np.float64) * 0.01) @ E.T.astype(np.float64)
    np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-3)


def test_the_numpy_search_runs_on_one_blas_thread(monkeypatch):
    """OpenBLAS's idle threads spin after a product; beside the text encoder's threads they
    took its CPU, so the numpy search keeps BLAS to one thread (and gives the others back)."""
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    seen, real = [], np.matmul

    def spying(*a, **kw):
        seen.append(blas_threads())
        return real(*a, **kw)

    before = blas_threads()
    monkeypatch.setattr(store_search, "_INT_MM", False)  # the numpy kernel
    monkeypatch.setattr(np, "matmul", spying)
    codes = np.ones((50, 8), np.int8)
    got = HeadStore(codes, np.full(50, 0.5, np.float32), None, chunk=20).scores(np.ones((1, 8)))
    monkeypatch.undo()
    np.testing.assert_array_equal(got, np.full((50, 1), 4.0, np.float32))
    assert len(seen) == 3 and all(t and set(t) == {1} for t in seen)
    assert blas_threads() == before


def test_write_store_projects_quantises_and_answers_like_float32(tmp_path):
    field = LowRankField(dim=96, rank=10, noise=0.002)
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-1, 1, (5000, 3)).astype(np.float32)
    cfg = StoreConfig(fit_points=2000, chunk=700)
    st = write_store(tmp_path / "s.safetensors", field, xyz, cfg, {"k": "v"})
    h = st.heads["semantic"]
    assert h.dim == 96 and h.dims == 16  # rank 10 + noise: 16 dims keep 99.5%
    assert h.codes.dtype == np.int8 and isinstance(h.codes, np.memmap)
    assert st.meta["k"] == "v" and st.num_points == 5000
    assert st.nbytes < 5000 * 96 * 4 / 5
    # the instance head: argmax - 1
    x, y = xyz[:, 0], xyz[:, 1]
    np.testing.assert_array_equal(st.instance, np.stack([x, -x, y, -y], 1).argmax(1) - 1)
    # against the exact float32 outputs: same best point for most queries, tiny regret
    with torch.inference_mode():
        exact = unit(field(torch.from_numpy(xyz))["semantic"].numpy())
    ref = FeatureStore.from_arrays({"semantic": exact})
    E = unit(rng.normal(size=(10, 10)) @ field.U.numpy()).astype(np.float32)
    q = quality(ref, st, E, xyz)
    a, b = ref.heads["semantic"].scores(E), h.scores(E)
    regret = a.max(0) - a[b.argmax(0), np.arange(10)]
    assert q["queries"] == 10 and q["same_best_point"] >= 7, q
    assert regret.max() < 0.01 and q["score_error"]["max"] < 0.03, (regret, q)
    # reopened: the same arrays
    again = open_store(tmp_path / "s.safetensors")
    np.testing.assert_array_equal(again.heads["semantic"].scores(E), h.scores(E))


def test_store_dtypes_and_config_errors(tmp_path):
    field = LowRankField(dim=32, rank=4)
    xyz = np.random.default_rng(4).uniform(-1, 1, (300, 3)).astype(np.float32)
    for dt, dims in (("float16", None), ("float32", 1000)):
        st = write_store(
            tmp_path / f"{dt}.safetensors", field, xyz, StoreConfig(dtype=dt, dims=dims)
        )
        h = st.heads["semantic"]
        assert h.codes.dtype == np.dtype(dt) and h.scale is None
        assert (h.basis is None) == (dims == 1000)
    with pytest.raises(ClipFieldsError, match=r"^StoreConfig\.dtype must be one of"):
        StoreConfig(dtype="int4").check()
    with pytest.raises(ClipFieldsError, match=r"dims"):
        StoreConfig(dims=0).check()
    with pytest.raises(RunError, match="empty"):
        write_store(tmp_path / "e.safetensors", field, np.zeros((0, 3), np.float32))
    assert not list(tmp_path.glob(".*tmp"))
