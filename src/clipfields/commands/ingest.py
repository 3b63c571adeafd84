"""``clipfields ingest``: fuse a capture into one voxel-downsampled coloured PLY."""

from __future__ import annotations

import math
from pathlib import Path

from clipfields.errors import ClipFieldsError
from clipfields.fusion import write_ply
from clipfields.ingest import ingest
from clipfields.io import FORMATS, CaptureOptions, open_capture

HELP = "fuse a posed RGB-D capture into a voxel-downsampled coloured point cloud (PLY)"

#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = {
    "CaptureOptions.stride": "--stride",
    "CaptureOptions.skip_bad_frames": "--skip-bad-frames",
    "open_capture(format=...)": "--format",
}


def add_arguments(p) -> None:

    p.add_argument("capture", help="capture folder or file (format auto-detected)")
    p.add_argument("-o", "--output", required=True, help="output binary PLY path")
    p.add_argument("--format", choices=sorted(FORMATS), help="override format detection")
    p.add_argument("--stride", type=int, default=1, help="keep every N-th frame (default 1)")
    p.add_argument("--start", type=int, default=0, help="first frame (default 0)")
    p.add_argument("--stop", type=int, default=None, help="stop before this frame")
    p.add_argument("--depth-min", type=float, default=0.0, help="drop depth below (m)")
    p.add_argument("--depth-max", type=float, default=math.inf, help="drop depth above (m)")
    p.add_argument(
        "--confidence-min",
        type=int,
        default=None,
        help="drop depth with confidence below this (Record3D: 0 low, 1 medium, 2 high)",
    )
    p.add_argument("--voxel", type=float, default=0.01, help="voxel size in m (default 0.01)")
    p.add_argument(
        "--skip-bad-frames",
        action="store_true",
        help="skip frames that fail validation (and report them) instead of stopping",
    )
    p.add_argument(
        "--format-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a format-specific option, e.g. resolution=depth (ScanNet); repeatable",
    )
    p.add_argument("--workers", type=int, default=None, help="decoding threads")


def _format_options(items: list[str]) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise ClipFieldsError(f"--format-option expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def run(args) -> int:

    if not args.voxel > 0:
        raise ClipFieldsError(f"--voxel must be > 0 m, got {args.voxel}")
    if args.workers is not None and args.workers < 1:
        raise ClipFieldsError(f"--workers must be >= 1, got {args.workers}")
    out = Path(args.output)
    if out.parent and not out.parent.exists():
        raise ClipFieldsError(f"output folder {out.parent} does not exist")
    opts = CaptureOptions(
        stride=args.stride,
        start=args.start,
        stop=args.stop,
        depth_min=args.depth_min,
        depth_max=args.depth_max,
        confidence_min=args.confidence_min,
        skip_bad_frames=args.skip_bad_frames,
        format_options=_format_options(args.format_option),
    )
    cap = open_capture(args.capture, format=args.format, options=opts)
    res = ingest(cap, voxel_size=args.voxel, workers=args.workers, progress=True)
    if res.points_out == 0:
        raise ClipFieldsError(
            f"{args.capture}: no valid depth in {res.frames_read} frames read "
            f"({len(res.skipped)} skipped); nothing to write"
        )
    write_ply(out, res.xyz, res.rgb)
    print(res.summary())
    print(f"wrote {out} ({res.points_out} points)")
    return 0
