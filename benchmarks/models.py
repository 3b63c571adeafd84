"""Random-weight models saved with ``save_pretrained``, for benchmarks and tests (no download).

No CLIP weights can be downloaded where the benchmarks run, so :func:`random_clip` builds the
architecture itself with random weights: at its real size (``"vit-b/32"``, the architecture of
``openai/clip-vit-base-patch32``: ``transformers``' default :class:`~transformers.CLIPConfig`)
the model time it costs is representative, while its embeddings mean nothing; ``"tiny"`` is a
very small one for smoke tests.
"""

from __future__ import annotations

import json
import string
from pathlib import Path

CLIP_SIZES = ("vit-b/32", "tiny")

RANDOM_CLIP_NOTE = {
    "vit-b/32": "architecture at real size, random weights: time representative, "
    "embeddings meaningless",
    "tiny": "tiny random CLIP (smoke test): time NOT representative, embeddings meaningless",
}


def clip_tokenizer(folder: Path):
    """A small character-level :class:`~transformers.CLIPTokenizer` (its vocabulary and merges
    written to ``folder``): ids 0 ``!``, 1 start, 2 end, then each of ``a-z 0-9 . , '`` alone and
    as a word end."""
    from transformers import CLIPTokenizer

    # id 0 must not be the start token: OWL treats queries starting with id 0 as padding
    vocab = {"!": 0, "<|startoftext|>": 1, "<|endoftext|>": 2}
    for c in string.ascii_lowercase + string.digits + ".,'":
        vocab.setdefault(c, len(vocab))
        vocab.setdefault(c + "</w>", len(vocab))
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"))


def random_clip(folder: str | Path, size: str = "vit-b/32", image_size: int = 32) -> dict:
    """Save a random-weight ``CLIPModel`` and its ``CLIPProcessor`` to ``folder`` (loadable by
    :class:`clipfields.encoders.ClipEncoder` from that folder); returns a description of it.

    Args:
        folder: where to save (created).
        size: ``"vit-b/32"``: ``CLIPConfig()`` (ViT-B/32 vision tower, 224 px input, 32 px
            patches, 12 layers of 768; 12-layer 512-wide text tower, vocabulary 49408;
            projection 512) with the real 224 px resize and centre crop; ``"tiny"``: 2-layer,
            32-wide towers, ``image_size`` px input, projection 24.
        image_size: input size of the tiny model (ignored for ``"vit-b/32"``).

    Returns:
        ``{"size", "weights": "random", "note", "parameters", "image_size", "projection_dim"}``.
    """
    import torch
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    if size not in CLIP_SIZES:
        raise ValueError(f"unknown CLIP size {size!r}; choose one of {CLIP_SIZES}")
    folder = Path(folder)
    torch.manual_seed(0)
    tok = clip_tokenizer(folder / "tok")
    tok.model_max_length = 77
    if size == "vit-b/32":
        cfg = CLIPConfig()  # the defaults are openai/clip-vit-base-patch32's architecture
        ip = CLIPImageProcessor()  # shortest edge 224, centre crop 224x224, CLIP mean/std
    else:
        cfg = CLIPConfig(
            text_config=dict(vocab_size=len(tok), hidden_size=32, intermediate_size=37,
                             num_hidden_layers=2, num_attention_heads=4,
                             max_position_embeddings=77),
            vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                               num_attention_heads=4, image_size=image_size, patch_size=8),
            projection_dim=24,
        )  # fmt: skip
        ip = CLIPImageProcessor(size={"shortest_edge": image_size},
                                crop_size={"height": image_size, "width": image_size})  # fmt: skip
    assert cfg.text_config.vocab_size >= len(tok)
    model = CLIPModel(cfg)
    n_params = sum(p.numel() for p in model.parameters())
    model.save_pretrained(folder)
    del model
    CLIPProcessor(image_processor=ip, tokenizer=tok).save_pretrained(folder)
    return {
        "size": size,
        "weights": "random",
        "note": RANDOM_CLIP_NOTE[size],
        "parameters": int(n_params),
        "image_size": int(cfg.vision_config.image_size),
        "patch_size": int(cfg.vision_config.patch_size),
        "projection_dim": int(cfg.projection_dim),
    }
