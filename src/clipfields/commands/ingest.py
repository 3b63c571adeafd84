"""``clipfields ingest``: fuse a capture into one voxel-downsampled coloured PLY."""

from __future__ import annotations

import argparse
from pathlib import Path

from clipfields.commands import _flags
from clipfields.errors import ClipFieldsError
from clipfields.fusion import write_ply
from clipfields.ingest import IngestConfig, ingest
from clipfields.io import FORMATS, CaptureOptions, open_capture

HELP = "fuse a posed RGB-D capture into a voxel-downsampled coloured point cloud (PLY)"

#: ``CaptureOptions`` fields with no flag of their own: ``format_options`` is
#: ``--format-option KEY=VALUE`` (repeatable); ``load_labels``: ingest fuses no labels.
CAPTURE_SKIP = ("format_options", "load_labels")


def _options(p) -> dict[str, str]:
    """The flags of :class:`~clipfields.io.CaptureOptions` and
    :class:`~clipfields.ingest.IngestConfig`; their :func:`clipfields.cli.translate` table."""
    flags = _flags.add_config_flags(p, CaptureOptions, skip=CAPTURE_SKIP,
                                    metavar={"stride": "N", "depth_min": "M", "depth_max": "M"})  # fmt: skip
    p.add_argument(
        "--format-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a format-specific option, e.g. resolution=depth (ScanNet); repeatable",
    )
    # --voxel: this command's name for the voxel before issue 26 (label's is --voxel-size)
    flags |= _flags.add_config_flags(p, IngestConfig, aliases={"voxel_size": ["--voxel"]},
                                     metavar={"voxel_size": "M", "workers": "N"})  # fmt: skip
    return flags | {"CaptureOptions.format_options": "--format-option"}


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = {
    **_options(argparse.ArgumentParser(add_help=False)),
    "open_capture(format=...)": "--format",
}


def add_arguments(p) -> None:

    p.add_argument("capture", help="capture folder or file (format auto-detected)")
    p.add_argument("-o", "--output", required=True, help="output binary PLY path")
    p.add_argument("--format", choices=sorted(FORMATS), help="override format detection")
    _options(p)


def _format_options(items: list[str]) -> dict:
    out = {}
    for it in items:
        if "=" not in it:
            raise ClipFieldsError(f"--format-option expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def run(args) -> int:

    cfg = _flags.config_from_args(IngestConfig, args)
    cfg.check()
    out = Path(args.output)
    if out.parent and not out.parent.exists():
        raise ClipFieldsError(f"output folder {out.parent} does not exist")
    opts = _flags.config_from_args(CaptureOptions, args, skip=CAPTURE_SKIP,
                                   format_options=_format_options(args.format_option))  # fmt: skip
    cap = open_capture(args.capture, format=args.format, options=opts)
    res = ingest(cap, voxel_size=cfg.voxel_size, workers=cfg.workers,
                 pixel_stride=cfg.pixel_stride, progress=True)  # fmt: skip
    if res.points_out == 0:
        raise ClipFieldsError(
            f"{args.capture}: no valid depth in {res.frames_read} frames read "
            f"({len(res.skipped)} skipped); nothing to write"
        )
    write_ply(out, res.xyz, res.rgb)
    print(res.summary())
    print(f"wrote {out} ({res.points_out} points)")
    return 0
