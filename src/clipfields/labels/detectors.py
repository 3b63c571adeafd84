"""Open-vocabulary detectors through ``transformers``: OWLv2, OWL-ViT and Grounding DINO.

Each is prompted with a vocabulary (default :data:`~clipfields.labels.vocab.SCANNET200`, as the
CLIP-Fields reference code) and returns boxes; boxes become masks through SAM when a SAM model
is given, else through :func:`~clipfields.labels.boxes.depth_box_mask`. The detection score is
the instance's confidence. Weights load with ``from_pretrained`` from a local folder, the
Hugging Face cache, or the hub (when online).

The pixels no kept detection's mask claims are labelled ``background`` (the source's
``background`` name; None leaves them unlabelled) with the confidence
:func:`background_confidence` gives: ``1 - s`` where ``s`` is the best score of a kept
detection whose *box* covers the pixel (the box claimed it but its mask did not), and
``1 - threshold`` elsewhere (no detection scored above the threshold there, so the detector's
belief in any object is below it).
"""

from __future__ import annotations

import time

import numpy as np

from clipfields.encoders import from_pretrained_local_first
from clipfields.errors import ClipFieldsError
from clipfields.frame import Frame
from clipfields.labels.base import LabelInstance, LabelSource
from clipfields.labels.boxes import SamMasker, depth_box_mask
from clipfields.labels.masks import DEFAULT_BACKGROUND, check_background
from clipfields.labels.vocab import SCANNET200

DEFAULT_MODELS = {
    "owlv2": "google/owlv2-base-patch16-ensemble",
    "owlvit": "google/owlvit-base-patch32",
    "grounding-dino": "IDEA-Research/grounding-dino-tiny",
}
DEFAULT_THRESHOLDS = {"owlv2": 0.1, "owlvit": 0.1, "grounding-dino": 0.3}


def background_confidence(
    shape: tuple[int, int], boxes: np.ndarray, scores: np.ndarray, threshold: float
) -> np.ndarray:
    """``[H,W] float32`` confidence that a pixel no detection mask claims is background.

    Args:
        shape: ``(H, W)`` of the frame.
        boxes: ``[B,4]`` kept detections' boxes ``(x0, y0, x1, y1)``, pixels.
        scores: ``[B]`` their scores in [0, 1].
        threshold: the detector's score threshold.

    Returns:
        ``1 - max(score of the boxes covering the pixel)``, or ``1 - threshold`` where no box
        covers it, clipped to [0, 1].
    """
    h, w = shape
    best = np.full((h, w), float(threshold), np.float32)
    for b, s in zip(np.asarray(boxes).reshape(-1, 4), np.asarray(scores).reshape(-1), strict=True):
        x0, y0 = max(int(np.floor(b[0])), 0), max(int(np.floor(b[1])), 0)
        x1, y1 = min(int(np.ceil(b[2])), w), min(int(np.ceil(b[3])), h)
        if x1 > x0 and y1 > y0:
            np.maximum(best[y0:y1, x0:x1], np.float32(s), out=best[y0:y1, x0:x1])
    return np.clip(1.0 - best, 0.0, 1.0).astype(np.float32)


class DetectorSource(LabelSource):
    """Common part: prompts, threshold, top-k, boxes -> masks.

    Args:
        vocabulary: prompt names (default ScanNet200).
        model: hub id or folder (default :data:`DEFAULT_MODELS`).
        sam: SAM hub id or folder, or None for the depth-aware box mask.
        threshold: keep detections scoring above it.
        max_detections: keep at most this many per frame (highest scores).
        background: name of the class given to the pixels no detection claims (see the module
            docstring), or None to leave them unlabelled.
    """

    kind = ""

    def __init__(self, vocabulary=None, model=None, sam=None, threshold=None, device="cpu",
                 max_detections: int = 50,
                 background: str | None = DEFAULT_BACKGROUND):  # fmt: skip
        super().__init__()
        self.background = check_background(background)
        self.vocabulary = list(vocabulary) if vocabulary else list(SCANNET200)
        self.model_name = model or DEFAULT_MODELS[self.kind]
        self.threshold = DEFAULT_THRESHOLDS[self.kind] if threshold is None else float(threshold)
        self.max_detections = int(max_detections)
        self.device = device
        self.name = self.kind
        self._load()
        self.sam = SamMasker(sam, device) if sam else None

    def describe(self) -> dict:
        return {
            "name": self.kind,
            "model": self.model_name,
            "threshold": self.threshold,
            "sam": None if self.sam is None else self.sam.name,
            "masks": "sam" if self.sam else "depth-aware box",
            "num_prompts": len(self.vocabulary),
            "background": self.background,
        }

    def _load(self):
        raise NotImplementedError

    def detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``rgb [H,W,3] u8`` -> ``(boxes [B,4] xyxy px, scores [B], label index [B])``."""
        raise NotImplementedError

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        t0 = time.perf_counter()
        boxes, scores, labels = self.detect(frame.rgb)
        order = np.argsort(-scores, kind="stable")[: self.max_detections]
        boxes, scores, labels = boxes[order], scores[order], labels[order]
        h, w = frame.height, frame.width
        boxes = np.clip(boxes, 0, [w, h, w, h])
        ok = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        boxes, scores, labels = boxes[ok], scores[ok], labels[ok]
        if self.sam is not None:
            masks = list(self.sam(frame.rgb, boxes))
        else:
            masks = [depth_box_mask(frame.depth, b) for b in boxes]
        self.model_seconds += time.perf_counter() - t0
        out = [
            LabelInstance(
                label=self.vocabulary[int(c)], mask=m, box=b, confidence=float(np.clip(s, 0, 1))
            )
            for b, s, c, m in zip(boxes, scores, labels, masks, strict=True)
            if m.any()
        ]
        if self.background is not None:
            claimed = np.zeros((h, w), bool)
            for inst in out:
                claimed |= inst.mask
            if not claimed.all():
                conf = background_confidence((h, w), boxes, np.clip(scores, 0, 1), self.threshold)
                rest = ~claimed & (conf > 0)
                if rest.any():
                    out.append(LabelInstance(label=self.background, mask=rest, confidence=conf))
        return out


class _OwlBase(DetectorSource):
    model_cls = ""
    processor_cls = ""
    pad_to_square = False

    def _load(self):
        import transformers

        mcls = getattr(transformers, self.model_cls)
        pcls = getattr(transformers, self.processor_cls)
        self.model = from_pretrained_local_first(mcls, self.model_name, self.kind).eval()
        self.model.to(self.device)
        self.processor = from_pretrained_local_first(pcls, self.model_name, self.kind)
        self._text = None

    def detect(self, rgb):
        import torch

        h, w = rgb.shape[:2]
        if self._text is None:  # tokenise the prompts once
            self._text = self.processor(
                text=[self.vocabulary], return_tensors="pt", padding="max_length", truncation=True
            )
        img = self.processor(images=rgb, return_tensors="pt")
        inputs = {**self._text, "pixel_values": img["pixel_values"]}
        inputs = {k: v.to(self.device) for k, v in inputs.items()}
        with torch.inference_mode():
            out = self.model(**inputs)
        # OWLv2 pads the image to a square (bottom/right) before resizing: its boxes are
        # relative to that square.
        size = (max(h, w), max(h, w)) if self.pad_to_square else (h, w)
        res = self.processor.image_processor.post_process_object_detection(
            outputs=out, threshold=self.threshold, target_sizes=[size]
        )[0]
        return (
            res["boxes"].cpu().numpy().astype(np.float64).reshape(-1, 4),
            res["scores"].cpu().numpy().astype(np.float64),
            res["labels"].cpu().numpy().astype(np.int64),
        )


class Owlv2Source(_OwlBase):
    """OWLv2 (``Owlv2ForObjectDetection``), default ``google/owlv2-base-patch16-ensemble``."""

    kind = "owlv2"
    model_cls = "Owlv2ForObjectDetection"
    processor_cls = "Owlv2Processor"
    pad_to_square = True


class OwlViTSource(_OwlBase):
    """OWL-ViT (``OwlViTForObjectDetection``), default ``google/owlvit-base-patch32``."""

    kind = "owlvit"
    model_cls = "OwlViTForObjectDetection"
    processor_cls = "OwlViTProcessor"


class GroundingDinoSource(DetectorSource):
    """Grounding DINO (``GroundingDinoForObjectDetection``), default
    ``IDEA-Research/grounding-dino-tiny``.

    The vocabulary is sent as ``"a. b. c."`` prompts, split into chunks that fit the model's
    text length; a detection's label is the prompt name whose tokens score highest, its score
    that token's sigmoid.
    """

    kind = "grounding-dino"

    def _load(self):
        from transformers import AutoProcessor, GroundingDinoForObjectDetection

        self.model = from_pretrained_local_first(
            GroundingDinoForObjectDetection, self.model_name, self.kind
        ).eval()
        self.model.to(self.device)
        self.processor = from_pretrained_local_first(AutoProcessor, self.model_name, self.kind)
        tok = self.processor.tokenizer
        max_len = int(getattr(self.model.config, "max_text_len", 256))
        # Chunks of names whose prompt fits in max_len tokens; spans[j] = token positions of
        # each name in its chunk.
        self.chunks: list[tuple[dict, list[tuple[int, list[int]]]]] = []
        names = list(range(len(self.vocabulary)))
        while names:
            ids = [tok.cls_token_id]
            spans = []
            while names:
                t = tok(self.vocabulary[names[0]] + " .", add_special_tokens=False)["input_ids"]
                if len(ids) + len(t) + 1 > max_len:
                    if not spans:
                        raise ClipFieldsError(
                            f"vocabulary name {self.vocabulary[names[0]]!r} is too long for "
                            f"{self.model_name} ({len(t)} tokens, max {max_len})"
                        )
                    break
                spans.append((names.pop(0), list(range(len(ids), len(ids) + len(t) - 1))))
                ids += t
            ids.append(tok.sep_token_id)
            text = {
                "input_ids": np.asarray([ids], np.int64),
                "attention_mask": np.ones((1, len(ids)), np.int64),
                "token_type_ids": np.zeros((1, len(ids)), np.int64),
            }
            self.chunks.append((text, spans))

    def detect(self, rgb):
        import torch

        h, w = rgb.shape[:2]
        pix = self.processor.image_processor(images=rgb, return_tensors="pt")
        all_boxes, all_scores, all_labels = [], [], []
        for text, spans in self.chunks:
            inputs = {k: torch.from_numpy(v) for k, v in text.items()}
            inputs.update({k: v for k, v in pix.items()})
            inputs = {k: v.to(self.device) for k, v in inputs.items()}
            with torch.inference_mode():
                out = self.model(**inputs)
            prob = out.logits[0].sigmoid().cpu().numpy()  # [Q, max_text_len]
            per_name = np.stack([prob[:, pos].max(axis=1) for _, pos in spans], axis=1)  # [Q,L]
            best = per_name.argmax(axis=1)
            score = per_name[np.arange(len(best)), best]
            keep = score > self.threshold
            cx, cy, bw, bh = out.pred_boxes[0].cpu().numpy().astype(np.float64).T
            boxes = np.stack([(cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w,
                              (cy + bh / 2) * h], axis=1)  # fmt: skip
            all_boxes.append(boxes[keep])
            all_scores.append(score[keep].astype(np.float64))
            all_labels.append(np.array([spans[j][0] for j in best[keep]], np.int64))
        return np.concatenate(all_boxes), np.concatenate(all_scores), np.concatenate(all_labels)


def make_detector(kind, vocabulary=None, model=None, sam=None, threshold=None, device="cpu",
                  background: str | None = DEFAULT_BACKGROUND):  # fmt: skip
    """The detector source for ``kind`` (``owlv2``, ``owlvit`` or ``grounding-dino``)."""
    cls = {"owlv2": Owlv2Source, "owlvit": OwlViTSource, "grounding-dino": GroundingDinoSource}
    return cls[kind](vocabulary, model=model, sam=sam, threshold=threshold, device=device,
                     background=background)  # fmt: skip
