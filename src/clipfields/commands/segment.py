"""``clipfields segment RUN_DIR --capture PATH --frame N -o out.png``: label a view."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from clipfields.errors import ClipFieldsError
from clipfields.files import atomic_write_bytes, atomic_write_json
from clipfields.io import open_capture
from clipfields.memory import load
from clipfields.render import save_png, segmentation_image

#: A one-shot command: a feature cache that cannot be written (a full disk) ends it with its
#: error line (clipfields.cli, StoreNotCachedWarning), not an answer computed in RAM.
ONE_SHOT = True

HELP = "Segment one frame of a capture with a trained run (open vocabulary)."


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("--capture", required=True, help="the capture holding the frame")
    parser.add_argument("--frame", type=int, required=True, help="frame index in the capture")
    parser.add_argument("-o", "--output", required=True, metavar="OUT.png")
    parser.add_argument("--labels", help="comma-separated labels (default: the run's vocabulary)")
    parser.add_argument(
        "--method",
        choices=["auto", "nearest", "field"],
        default="auto",
        help="features from the cached cloud (+ field where far from it), or the field",
    )
    parser.add_argument(
        "--unknown",
        type=float,
        default=None,
        metavar="FRACTION",
        help="label pixels 'unknown' whose best cosine is below FRACTION x the median cosine of "
        "the scene points that label wins (e.g. 0.9; default: off)",
    )
    parser.add_argument("--json", action="store_true", help="print a JSON summary")


def run(args) -> int:
    import numpy as np

    out = Path(args.output)
    if out.suffix.lower() != ".png":
        raise ClipFieldsError(f"{out}: the output must be a .png file")
    labels = None
    if args.labels is not None:
        labels = [x.strip() for x in args.labels.split(",") if x.strip()]
        if not labels:
            raise ClipFieldsError("--labels is empty")
    cap = open_capture(args.capture)
    frame = cap.read(args.frame)
    mem = load(args.run_dir)
    if args.unknown is not None and not 0.0 < args.unknown <= 1.0:
        raise ClipFieldsError(f"--unknown must be a fraction in (0, 1], got {args.unknown}")
    seg = mem.segment(frame.depth, frame.pose, frame.K, labels=labels, method=args.method,
                      unknown=args.unknown)  # fmt: skip
    save_png(out, segmentation_image(seg.labels, seg.label_names, frame.rgb))
    ids_path = out.with_suffix(".labels.npy")
    import io

    buf = io.BytesIO()
    np.save(buf, seg.labels.astype(np.int32))
    atomic_write_bytes(ids_path, buf.getvalue())
    summary = seg.to_json() | {
        "frame": args.frame,
        "capture": str(args.capture),
        "image": str(out),
        "label_ids": str(ids_path),
        "label_ids_note": "int32 [H,W] indices into label_names, -1 = no depth"
        + ("; the last name, 'unknown', where no label is likely" if args.unknown else ""),
    }
    if seg.instance is not None:
        ipath = out.with_suffix(".instances.npy")
        buf = io.BytesIO()
        np.save(buf, seg.instance.astype(np.int32))
        atomic_write_bytes(ipath, buf.getvalue())
        summary["instance_ids"] = str(ipath)
    atomic_write_json(out.with_suffix(".labels.json"), summary)
    if args.json:
        print(json.dumps(summary))
    else:
        total = sum(summary["pixels"].values())
        for name, n in sorted(summary["pixels"].items(), key=lambda kv: -kv[1]):
            print(f"{name:40s} {n:8d} px  {100 * n / max(total, 1):5.1f}%")
        print(f"wrote {out}, {ids_path}", file=sys.stderr)
    return 0
