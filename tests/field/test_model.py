"""ClipField: bounds normalisation, heads, precision, config round trip."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from clipfields import cpu
from clipfields.errors import ClipFieldsError
from clipfields.field import ClipField, FieldConfig, HashGridConfig
from clipfields.field.hashgrid import hash_encode_reference

# the paper's 18 x 8 = 144-d encoding with a tiny table so the test allocates little
PAPER_SHAPED = HashGridConfig(levels=18, features=8, log2_table_size=8)
SMALL = FieldConfig(grid=HashGridConfig(levels=3, features=2, log2_table_size=8), hidden=16,
                    text_dim=6, clip_dim=5, num_instances=3, backend="torch")  # fmt: skip


def test_heads_are_the_papers_two_layer_mlps():
    f = ClipField(FieldConfig(grid=PAPER_SHAPED, text_dim=768, clip_dim=512, num_instances=7,
                              backend="torch"))  # fmt: skip
    assert f.head_names == ["semantic", "visual", "instance"]
    for name, d in (("semantic", 768), ("visual", 512), ("instance", 8)):
        h = f.heads[name]
        assert [type(m) for m in h] == [nn.Linear, nn.ReLU, nn.Linear]
        assert (h[0].in_features, h[0].out_features) == (144, 600)
        assert (h[2].in_features, h[2].out_features) == (600, d)
    # separate heads: no parameter shared
    ids = [{id(p) for p in f.heads[n].parameters()} for n in f.head_names]
    assert not (ids[0] & ids[1]) and not (ids[0] & ids[2])


def test_forward_shapes_and_missing_heads():
    f = ClipField(SMALL)
    out = f(torch.rand(7, 3))
    assert {k: tuple(v.shape) for k, v in out.items()} == {
        "semantic": (7, 6), "visual": (7, 5), "instance": (7, 4)}  # fmt: skip
    g = ClipField(FieldConfig(grid=SMALL.grid, hidden=16, text_dim=6, clip_dim=None,
                              backend="torch"))  # fmt: skip
    assert set(g(torch.rand(2, 3))) == {"semantic"}
    assert set(f(torch.rand(2, 3), heads=["visual"])) == {"visual"}


def test_inputs_normalised_by_bounds():
    bounds = [[-2.0, 0.0, 1.0], [2.0, 4.0, 3.0]]
    f = ClipField(SMALL, bounds=bounds)
    xyz = torch.tensor([[-2.0, 0.0, 1.0], [2.0, 4.0, 3.0], [0.0, 1.0, 2.5], [9.0, -9.0, 2.0]])
    want = torch.tensor([[0, 0, 0], [1, 1, 1], [0.5, 0.25, 0.75], [1, 0, 0.5]])
    torch.testing.assert_close(f.normalize(xyz), want)
    torch.testing.assert_close(f.encode(xyz), hash_encode_reference(want, f.grid.table, SMALL.grid))
    sd = f.state_dict()
    torch.testing.assert_close(sd["bounds_min"], torch.tensor(bounds[0]))
    torch.testing.assert_close(sd["bounds_max"], torch.tensor(bounds[1]))


def test_outputs_not_normalised_and_gradients_reach_the_table():
    f = ClipField(SMALL)
    out = f(torch.rand(32, 3))
    norms = out["semantic"].norm(dim=-1)
    assert not torch.allclose(norms, torch.ones_like(norms))
    (out["semantic"].sum() + out["visual"].sum()).backward()
    assert f.grid.table.grad is not None and f.grid.table.grad.abs().sum() > 0
    assert f.heads["instance"][0].weight.grad is None  # unused head, untouched


def test_logit_scale_init_and_clamp():
    f = ClipField(SMALL)
    assert float(f.logit_scale("semantic").detach()) == pytest.approx(1 / 0.07, rel=1e-5)
    with torch.no_grad():
        f.log_logit_scales["visual"].fill_(math.log(500.0))
    assert float(f.logit_scale("visual").detach()) == 100.0


def _bf16_or_refusal(f: ClipField) -> bool:
    """Switch ``f`` to bf16 heads where this CPU runs them (True); elsewhere assert the clear
    refusal (False), so that a CPU without bf16 units still tests something."""
    if cpu.has_bf16():
        f.bf16 = True
        return True
    with pytest.raises(ClipFieldsError, match=r"ClipField.bf16=True cannot run on this CPU"):
        f.bf16 = True
    assert f.bf16 is False
    return False


def test_bf16_heads_close_to_fp32_and_return_float32():
    torch.manual_seed(0)
    f = ClipField(SMALL)
    xyz = torch.rand(64, 3)
    ref = f(xyz)
    if not _bf16_or_refusal(f):
        return
    low = f(xyz)
    for k in ref:
        assert low[k].dtype == torch.float32
        torch.testing.assert_close(low[k], ref[k], rtol=0.05, atol=0.02)


def test_field_config_round_trip():
    d = SMALL.to_dict()
    assert d["grid"]["levels"] == 3
    assert FieldConfig.from_dict(d) == SMALL


def test_predict_chunks_and_normalises():
    torch.manual_seed(1)
    f = ClipField(SMALL)
    xyz = torch.rand(50, 3)
    with torch.no_grad():
        ref = f(xyz)
    out = f.predict(xyz.numpy(), chunk=7)
    torch.testing.assert_close(
        out["semantic"], torch.nn.functional.normalize(ref["semantic"], dim=-1)
    )
    torch.testing.assert_close(out["instance"], ref["instance"])  # logits left as they are
    assert f.predict(torch.zeros(0, 3), heads=["visual"])["visual"].shape == (0, 5)


def test_predict_labels_is_the_argmax_of_the_cosines():
    """``predict_labels`` (the last layer folded into the labels) picks what the cosines of
    ``predict``'s semantic outputs with the label embeddings pick, chunked or not."""
    torch.manual_seed(2)
    f = ClipField(SMALL)
    xyz = torch.rand(500, 3)
    bank = torch.randn(4, 6)
    ref = (f.predict(xyz)["semantic"] @ torch.nn.functional.normalize(bank, dim=-1).T).argmax(1)
    assert torch.equal(f.predict_labels(xyz, bank), ref)
    assert torch.equal(f.predict_labels(xyz.numpy(), bank.numpy(), chunk=33), ref)
    assert f.predict_labels(torch.zeros(0, 3), bank).shape == (0,)


def test_decode_train_bf16_matches_autocast_values_and_gradients():
    """The fused bf16 heads (training path) compute what autocast computes, in bf16."""
    torch.manual_seed(0)
    f = ClipField(FieldConfig(grid=SMALL.grid, hidden=64, text_dim=48, clip_dim=32,
                              num_instances=3, backend="torch"))  # fmt: skip
    feats = torch.randn(300, f.grid.out_dim) * 0.5
    if not _bf16_or_refusal(f):
        return
    res = []
    for fn in (f.decode_train, f.decode):
        x = feats.clone().requires_grad_()
        out = fn(x)
        if fn == f.decode_train:
            assert all(v.dtype == torch.bfloat16 for v in out.values())
        w = {k: torch.randn(v.shape, generator=torch.Generator().manual_seed(len(k)))
             for k, v in out.items()}  # fmt: skip
        sum((v.float() * w[k]).sum() for k, v in out.items()).backward()
        grads = {n: p.grad.clone() for n, p in f.heads.named_parameters()}
        res.append(({k: v.detach().float() for k, v in out.items()}, x.grad, grads))
        f.zero_grad(set_to_none=True)
    (o1, gx1, gp1), (o2, gx2, gp2) = res
    for k in o2:
        torch.testing.assert_close(o1[k], o2[k], rtol=2e-2, atol=2e-2)
    torch.testing.assert_close(gx1, gx2, rtol=3e-2, atol=3e-2)
    for n in gp2:
        assert gp1[n].dtype == torch.float32
        rel = float((gp1[n] - gp2[n]).norm() / gp2[n].norm().clamp_min(1e-12))
        assert rel < 2e-2, n


def test_decode_train_fp32_is_decode():
    torch.manual_seed(0)
    f = ClipField(SMALL)
    x = torch.randn(20, f.grid.out_dim)
    a, b = f.decode_train(x), f.decode(x)
    for k in b:
        assert torch.equal(a[k], b[k])
