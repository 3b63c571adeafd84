"""The ONNX Runtime text encoder (clipfields.onnx_text) against sentence-transformers."""

import json
import os
import shutil
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clipfields import onnx_text
from clipfields.encoders import TextEncoder, minilm_folder
from clipfields.errors import ClipFieldsError

TEXTS = [
    "tissue box",
    "Kleenex tissue box",
    "something to blow my nose",
    "a photo of a red coffee mug on the kitchen counter",
    "café crème — naïve façade",
    "数字 and emoji 🙂",
    "",
    " ".join(["the quick brown fox jumps over the lazy dog"] * 80),  # past max_seq_length
]


@pytest.fixture(scope="module")
def tiny_st(tmp_path_factory):
    """A random-config Sentence-BERT folder (1 layer, 16 wide) with MiniLM's real tokenizer."""
    from sentence_transformers import SentenceTransformer
    from transformers import BertConfig, BertModel

    try:  # sentence-transformers >= 6 moved its modules
        from sentence_transformers.sentence_transformer import modules as models
    except ImportError:
        from sentence_transformers import models

    src = minilm_folder()
    root = tmp_path_factory.mktemp("tiny")
    hf = root / "hf"
    cfg = BertConfig(vocab_size=30522, hidden_size=16, num_hidden_layers=1,
                     num_attention_heads=2, intermediate_size=32, max_position_embeddings=512)  # fmt: skip
    BertModel(cfg).save_pretrained(hf)
    for f in ("tokenizer.json", "tokenizer_config.json", "vocab.txt", "special_tokens_map.json"):
        shutil.copy(src / f, hf / f)
    tr = models.Transformer(str(hf), max_seq_length=64)
    model = SentenceTransformer(modules=[tr, models.Pooling(16, "mean"), models.Normalize()])
    model.save(str(root / "st"))
    return root / "st"


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CLIPFIELDS_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache" / "models" / "onnx"


def _reference(folder, texts):
    from sentence_transformers import SentenceTransformer

    m = SentenceTransformer(str(folder), device="cpu")
    e = m.encode(texts, convert_to_numpy=True)
    return m, e / np.linalg.norm(e, axis=1, keepdims=True)


def test_tiny_model_matches_sentence_transformers(tiny_st, cache):
    enc = TextEncoder(str(tiny_st), backend="onnx")
    assert enc.backend == "onnx" and enc.dim == 16 and enc.model is None
    st_model, ref = _reference(tiny_st, TEXTS)
    got = enc.encode(TEXTS)
    assert got.shape == (len(TEXTS), 16) and got.dtype == np.float32
    assert (got * ref).sum(1).min() >= onnx_text.MIN_COSINE
    # one at a time (no padding) as well as in one padded batch
    alone = np.concatenate([enc.encode([t]) for t in TEXTS])
    assert (alone * ref).sum(1).min() >= onnx_text.MIN_COSINE
    (copy,) = cache.iterdir()  # one folder: the graph, its mapped weights and its record
    assert sorted(p.name for p in copy.iterdir()) == ["meta.json", "model.onnx", "weights.bin"]
    meta = json.loads((copy / "meta.json").read_text())
    assert meta["min_cosine"] >= onnx_text.MIN_COSINE


@pytest.fixture(scope="module")
def tokenizers_pair(tiny_st):
    """(sentence-transformers' model, an OnnxText's tokenizer set-up without a session)."""
    from sentence_transformers import SentenceTransformer

    m = SentenceTransformer(str(tiny_st), device="cpu")
    ours = object.__new__(onnx_text.OnnxText)
    ours._setup_tokenizer(tiny_st, onnx_text.tokenizer_settings(m))
    return m, ours


@settings(max_examples=60, deadline=None)
@given(texts=st.lists(st.text(min_size=0, max_size=300), min_size=1, max_size=6))
def test_tokenizer_is_sentence_transformers_tokenizer(tokenizers_pair, texts):
    """The tokenizers-only path gives the ids and mask sentence-transformers feeds its model
    (truncation at max_seq_length, padding to the batch's longest text)."""
    m, ours = tokenizers_pair
    ids, mask = ours.tokenize(texts)
    ref = m.tokenizer(texts, padding=True, truncation="longest_first", return_tensors="np",
                      max_length=m.max_seq_length)  # fmt: skip
    np.testing.assert_array_equal(ids, ref["input_ids"])
    np.testing.assert_array_equal(mask, ref["attention_mask"])


def test_minilm_onnx_matches_sentence_transformers(cache):
    enc = TextEncoder("minilm")
    assert enc.backend == "onnx" and enc.dim == 384
    _, ref = _reference(minilm_folder(), TEXTS)
    assert (enc.encode(TEXTS) * ref).sum(1).min() >= onnx_text.MIN_COSINE


@pytest.mark.slow
def test_mpnet_onnx_matches_sentence_transformers():
    """The paper's encoder (the user cache's copy: exported once per machine)."""
    enc = TextEncoder("mpnet")
    assert enc.backend == "onnx" and enc.dim == 768
    torch_enc = TextEncoder("mpnet", backend="torch")
    assert torch_enc.backend == "torch" and torch_enc._onnx is None
    texts = TEXTS + [f"a {t}" for t in ("sofa", "desk lamp", "place to sit", "snack")]
    cos = (enc.encode(texts) * torch_enc.encode(texts)).sum(1)
    assert cos.min() >= onnx_text.MIN_COSINE


def test_export_is_cached(tiny_st, cache, monkeypatch):
    TextEncoder(str(tiny_st))
    assert len(list(cache.iterdir())) == 1  # one export folder, no temp folder left over

    def no_export(*a, **k):
        raise AssertionError("exported again")

    with monkeypatch.context() as m:
        m.setattr(onnx_text, "_export", no_export)
        assert TextEncoder(str(tiny_st)).backend == "onnx"
    (copy,) = cache.iterdir()
    (copy / "meta.json").unlink()  # an interrupted or damaged copy: exported again, replaced
    (copy / "weights.bin").write_bytes(b"")
    enc = TextEncoder(str(tiny_st), backend="onnx")
    assert [p.name for p in cache.iterdir()] == [copy.name] and (copy / "meta.json").is_file()
    _, ref = _reference(tiny_st, TEXTS[:2])
    assert (enc.encode(TEXTS[:2]) * ref).sum(1).min() >= onnx_text.MIN_COSINE


def test_a_copy_that_fails_its_check_is_not_kept(tiny_st, cache, monkeypatch):
    monkeypatch.setattr(onnx_text, "MIN_COSINE", 1.01)  # no copy can pass
    with pytest.raises(ClipFieldsError, match="cosine to sentence-transformers"):
        TextEncoder(str(tiny_st), backend="onnx")
    assert not cache.exists() or not list(cache.iterdir())  # no graph, no temp file
    with pytest.warns(UserWarning, match="using sentence-transformers"):
        enc = TextEncoder(str(tiny_st))
    assert enc.backend == "torch" and "cosine" in enc.backend_reason
    _, ref = _reference(tiny_st, TEXTS[:3])
    assert (enc.encode(TEXTS[:3]) * ref).sum(1).min() >= 0.99999


def test_unsupported_architecture_falls_back_to_torch(tiny_st, tmp_path, cache):
    other = tmp_path / "cls"
    shutil.copytree(tiny_st, other)
    pool = other / "1_Pooling" / "config.json"
    cfg = json.loads(pool.read_text())
    if "pooling_mode" in cfg:  # sentence-transformers >= 6
        cfg["pooling_mode"] = "cls"
    else:
        cfg.update(pooling_mode_mean_tokens=False, pooling_mode_cls_token=True)
    pool.write_text(json.dumps(cfg))
    assert "not mean pooling" in onnx_text.unsupported(other)
    with pytest.warns(UserWarning, match="not mean pooling"):
        enc = TextEncoder(str(other))
    assert enc.backend == "torch"
    with pytest.raises(ClipFieldsError, match="no ONNX backend"):
        TextEncoder(str(other), backend="onnx")


def test_torch_backend_on_request_and_bad_backend(tiny_st, cache, monkeypatch):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # asking for torch is not a fallback: no warning
        enc = TextEncoder(str(tiny_st), backend="torch")
    assert enc.backend == "torch" and not cache.exists()
    monkeypatch.setenv("CLIPFIELDS_TEXT_BACKEND", "tpu")
    with pytest.raises(ClipFieldsError, match="CLIPFIELDS_TEXT_BACKEND"):
        TextEncoder(str(tiny_st))


def test_kept_embeddings_are_read_back_not_recomputed(tiny_st, cache, monkeypatch):
    enc = TextEncoder(str(tiny_st))
    names = ["chair", "table", "lamp"]
    first = enc.encode_kept(names)
    np.testing.assert_array_equal(first, enc.encode(names))
    kept = list((cache.parent.parent / "embeddings").glob("*.npy"))
    assert len(kept) == 1

    def no_encode(texts, batch_size=64):
        raise AssertionError("encoded again")

    other = TextEncoder(str(tiny_st))  # a new process would build a new encoder
    monkeypatch.setattr(other, "encode", no_encode)
    np.testing.assert_array_equal(other.encode_kept(names), first)
    with pytest.raises(AssertionError, match="encoded again"):
        other.encode_kept(names + ["sofa"])  # another list is another file
    kept[0].write_bytes(b"not an array")  # damaged: computed again
    third = TextEncoder(str(tiny_st))
    np.testing.assert_array_equal(third.encode_kept(names), first)
    np.testing.assert_array_equal(np.load(kept[0]), first)
    assert third.identity() != TextEncoder(str(tiny_st), backend="torch").identity()


def test_a_damaged_graph_is_exported_again_and_a_read_only_cache_falls_back(
    tiny_st, cache, tmp_path, monkeypatch
):
    TextEncoder(str(tiny_st))
    (copy,) = cache.iterdir()
    (copy / "model.onnx").write_bytes(b"not a graph")  # the record is intact
    enc = TextEncoder(str(tiny_st), backend="onnx")
    assert enc.backend == "onnx" and (copy / "model.onnx").stat().st_size > 100
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    monkeypatch.setenv("CLIPFIELDS_CACHE", str(ro / "cache"))
    try:
        if os.access(ro, os.W_OK):  # root ignores the mode: make mkdir fail another way
            (ro / "cache").write_text("a file where the cache folder should be")
        with pytest.warns(UserWarning, match="cannot write the ONNX copy"):
            enc = TextEncoder(str(tiny_st))
        assert enc.backend == "torch"
    finally:
        ro.chmod(0o700)
