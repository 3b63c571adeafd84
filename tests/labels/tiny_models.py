"""Tiny random-config transformers models saved with ``save_pretrained`` (no download)."""

from __future__ import annotations

import string
from pathlib import Path

from benchmarks.models import clip_tokenizer, random_clip


def tiny_clip(folder: Path, image_size: int = 32) -> Path:
    """A 2-layer, 32-wide random CLIP (:func:`benchmarks.models.random_clip` ``"tiny"``)."""
    random_clip(folder, "tiny", image_size)
    return folder


def tiny_owl(folder: Path, v2: bool) -> Path:
    import torch
    import transformers as tf

    torch.manual_seed(0)
    tok = clip_tokenizer(folder / "tok")
    prefix = "Owlv2" if v2 else "OwlViT"
    cfg = getattr(tf, f"{prefix}Config")(
        text_config=dict(vocab_size=len(tok), hidden_size=32, intermediate_size=37,
                         num_hidden_layers=2, num_attention_heads=4, max_position_embeddings=16),
        vision_config=dict(hidden_size=32, intermediate_size=37, num_hidden_layers=2,
                           num_attention_heads=4, image_size=32, patch_size=8),
        projection_dim=32,
    )  # fmt: skip
    model = getattr(tf, f"{prefix}ForObjectDetection")(cfg)
    # Random box heads saturate to zero-area boxes; zero the last layer so boxes are the
    # model's own per-patch prior boxes (a random model still, but with usable boxes).
    with torch.no_grad():
        model.box_head.dense2.weight.zero_()
        model.box_head.dense2.bias.zero_()
    model.save_pretrained(folder)
    ip = getattr(tf, f"{prefix}ImageProcessor")(size={"height": 32, "width": 32})
    if not v2:
        ip = tf.OwlViTImageProcessor(size={"height": 32, "width": 32},
                                     crop_size={"height": 32, "width": 32})  # fmt: skip
    tok.model_max_length = 16
    getattr(tf, f"{prefix}Processor")(image_processor=ip, tokenizer=tok).save_pretrained(folder)
    return folder


def bert_tokenizer(folder: Path):
    from transformers import BertTokenizer

    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "."]
    words += list(string.ascii_lowercase) + ["##" + c for c in string.ascii_lowercase]
    words += ["cup", "plate", "box", "chair", "table"]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.txt").write_text("\n".join(words) + "\n")
    return BertTokenizer(str(folder / "vocab.txt"))


def tiny_grounding_dino(folder: Path) -> Path:
    import torch
    from transformers import (
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
    )

    torch.manual_seed(0)
    tok = bert_tokenizer(folder / "tok")
    cfg = GroundingDinoConfig(
        backbone_config=dict(model_type="swin", embed_dim=16, depths=[1, 1, 1, 1],
                             num_heads=[1, 1, 2, 2], window_size=4, image_size=64,
                             out_features=["stage2", "stage3", "stage4"]),
        text_config=dict(model_type="bert", vocab_size=len(tok), hidden_size=32,
                         num_hidden_layers=1, num_attention_heads=2, intermediate_size=37),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32,
        encoder_attention_heads=2, decoder_attention_heads=2, num_queries=10,
        num_feature_levels=3, encoder_n_points=2, decoder_n_points=2, max_text_len=32,
        use_timm_backbone=False, use_pretrained_backbone=False,
    )  # fmt: skip
    GroundingDinoForObjectDetection(cfg).save_pretrained(folder)
    ip = GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 96})
    GroundingDinoProcessor(image_processor=ip, tokenizer=tok).save_pretrained(folder)
    return folder


def tiny_sam(folder: Path) -> Path:
    import torch
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    torch.manual_seed(0)
    cfg = SamConfig(
        vision_config=dict(hidden_size=32, output_channels=16, num_hidden_layers=2,
                           num_attention_heads=2, image_size=64, patch_size=8,
                           mlp_dim=64, global_attn_indexes=[1], window_size=4, num_pos_feats=8),
        prompt_encoder_config=dict(hidden_size=16, image_size=64, patch_size=8,
                                   mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=16, num_hidden_layers=1, num_attention_heads=2,
                                 mlp_dim=32, iou_head_hidden_dim=16),
    )  # fmt: skip
    SamModel(cfg).save_pretrained(folder)
    ip = SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64})
    SamProcessor(image_processor=ip).save_pretrained(folder)
    return folder
