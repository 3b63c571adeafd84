"""``clipfields label CAPTURE --labels SOURCE -o DATASET_DIR``: build a labelled point dataset."""

from __future__ import annotations

import argparse

from clipfields.commands import _flags, stopping
from clipfields.dataset import BuildConfig, RayConfig, build_dataset
from clipfields.errors import ClipFieldsError
from clipfields.labels.vocab import load_vocabulary

HELP = "label a capture's pixels (ground truth, score maps, LabelMe, detectors) into a dataset"

#: ``BuildConfig.vocabulary`` is ``--vocab`` (a file or comma-separated names).
RENAME = {"vocabulary": "--vocab"}
#: Help that says more than the field's docstring (``%`` is literal).
_HELP = {
    "labels": "gt | labelme:DIR | scores | owlv2 | owlvit | grounding-dino | detic",
    "format": "capture format (default: auto-detect)",
    "stride": "keep every N-th frame (default 1)",
    "label_frames": "frames that carry labels (capture indices)",
    "num_labelled": "label K frames drawn with --seed (default: every frame)",
    "vocabulary": "label names: detector prompts (default ScanNet200) / allowed labels",
    "clip": f"CLIP for view/region embeddings (default {BuildConfig.clip}; none: off)",
    "detector_model": "detector weights: a hub id or a folder (default: the detector's own)",
    "sam": "SAM turning detector boxes into masks (default: depth-aware box mask)",
    "detector_threshold": "detector score threshold (default: the detector's own)",
    "background": "name of the everything-else class (gt id 0, pixels no detection claims; "
    f"default {BuildConfig.background!r}); --no-background: none",
    "depth_min": "metres (default 0)",
    "depth_max": "metres (default inf)",
    "scene_pixel_stride": "the scene cloud uses every n-th pixel in each image direction "
    "(default: about one sample per voxel, from the first frame)",
    "voxel_size": "query resolution: the voxel the scene cloud is fused into, metres "
    "(default: from the scene's size, 0.005 for a shelf bin, 0.02 for a room)",
}
_METAVAR = {"labels": "SOURCE", "label_frames": "I,J,K", "num_labelled": "K",
            "vocabulary": "FILE|a,b,c", "text_encoder": "mpnet|minilm|PATH",
            "clip": "NAME|PATH|none", "detector_model": "ID|PATH", "sam": "ID|PATH",
            "background": "NAME", "voxel_size": "M"}  # fmt: skip
#: Fields the command parses itself (a list from a string).
_TYPES = {"label_frames": str, "vocabulary": str}
_KW = {"help": _HELP, "metavar": _METAVAR, "types": _TYPES, "rename": RENAME}
#: The frame fields (:func:`add_frame_arguments`, ``label`` and ``update``) and the rest.
FRAME_FIELDS = ("format", "stride", "label_frames", "num_labelled", "seed")
_REST = [f for f in BuildConfig.__dataclass_fields__ if f not in ("labels", *FRAME_FIELDS)]


def frames(s: str) -> list[int]:
    """``--label-frames``' ``I,J,K`` as integers."""
    try:
        return [int(x) for x in s.replace(" ", "").split(",") if x]
    except ValueError:
        raise ClipFieldsError(
            f"--label-frames must be comma-separated integers, got {s!r}"
        ) from None


def add_frame_arguments(p) -> dict[str, str]:
    """``--format``, ``--stride``, ``--label-frames`` / ``--num-labelled`` and ``--seed``: which
    frames of a capture are read and which carry labels (``label`` and ``update``); their
    :func:`clipfields.cli.translate` table."""
    flags = _flags.add_config_flags(p, BuildConfig, only=["format", "stride"], **_KW)
    g = p.add_mutually_exclusive_group()
    flags |= _flags.add_config_flags(g, BuildConfig, only=["label_frames", "num_labelled"], **_KW)
    flags |= _flags.add_config_flags(p, BuildConfig, only=["seed"], **_KW)
    return flags


def _options(p, output=None) -> dict[str, str]:
    """Every flag of ``label`` but CAPTURE and ``--overwrite``: one per
    :class:`~clipfields.dataset.BuildConfig` and :class:`~clipfields.dataset.RayConfig` field,
    and ``--no-background``; ``output(p)`` adds ``-o`` after ``--labels``; their
    :func:`clipfields.cli.translate` table."""
    flags = _flags.add_config_flags(p, BuildConfig, only=["labels"], required=("labels",), **_KW)
    if output is not None:
        output(p)
    flags |= add_frame_arguments(p)
    cut = _REST.index("background") + 1
    flags |= _flags.add_config_flags(p, BuildConfig, only=_REST[:cut], **_KW)
    p.add_argument("--no-background", action="store_true",
                   help="no everything-else class (ground-truth id 0 stays unlabelled)")  # fmt: skip
    flags |= _flags.add_config_flags(p, BuildConfig, only=_REST[cut:], **_KW)
    return flags


def add_arguments(p):

    p.add_argument("capture", metavar="CAPTURE", help="capture folder or file")
    _options(p, lambda p: p.add_argument("-o", "--output", required=True, metavar="DATASET_DIR"))
    p.add_argument("--overwrite", action="store_true", help="discard what DATASET_DIR holds")
    add_ray_arguments(p)


def add_ray_arguments(p) -> dict[str, str]:
    """``--ray [ADDRESS]`` and a ``--ray-*`` flag for each other
    :class:`~clipfields.dataset.RayConfig` field: label the chunks on Ray workers
    (docs/ray.md); their :func:`clipfields.cli.translate` table."""
    d = RayConfig()
    g = p.add_argument_group("labelling on Ray (the clipfields[ray] extra; docs/ray.md)")
    g.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="label the chunks of frames on Ray workers; ADDRESS: a running cluster "
                   "(auto, HOST:6379, ray://HOST:10001), none: a local cluster started for "
                   "the run and stopped after it. Put it after CAPTURE (or --ray=ADDRESS)")  # fmt: skip
    flags = _flags.add_config_flags(
        g, RayConfig, prefix="ray_", skip=("address",),
        metavar={"workers": "N", "num_cpus": "C", "num_gpus": "G", "max_restarts": "N",
                 "start_timeout": "S"},
        help={"workers": f"Ray workers, each loading the models once (default {d.workers})",
              "num_cpus": f"CPUs each worker reserves (default {d.num_cpus:g})",
              "num_gpus": "GPUs each worker reserves; > 0: its models on CUDA (default "
              f"{d.num_gpus:g})"},
    )  # fmt: skip
    return {"RayConfig.address": "--ray", **flags}


def ray_config_from_args(args) -> RayConfig | None:
    """The :class:`~clipfields.dataset.RayConfig` of ``--ray`` and its options, or None (no
    ``--ray``: labelling in this process, Ray never imported)."""
    given = _flags.given(RayConfig, args, prefix="ray_", skip=("address",))
    if args.ray is None:
        if given:
            flag = "--ray-" + next(iter(given)).replace("_", "-")
            raise ClipFieldsError(f"{flag} needs --ray (labelling on Ray workers)")
        return None
    rc = RayConfig(address=args.ray.strip() or None, **given)
    rc.check()
    return rc


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = {
    **_options(argparse.ArgumentParser(add_help=False)),
    **add_ray_arguments(argparse.ArgumentParser(add_help=False)),
    "CaptureOptions.stride": "--stride",
    "open_capture(format=...)": "--format",
    "overwrite=True": "--overwrite",
}


def format_summary(s: dict) -> str:
    """Human-readable build summary (the dict :func:`build_dataset` returns)."""
    lines = [
        f"frames: {s['frames']}  labelled frames: {s['labelled_frames']}  "
        f"labelled points: {s['points']}  views/regions: {s['views']}  "
        f"scene points: {s['scene_points']}"
    ]
    if s.get("resumed_from_frame") is not None:
        lines.append(f"resumed at frame {s['resumed_from_frame']}")
    if s.get("ray"):
        r = s["ray"]
        lines.append(f"ray: {r['workers']} workers, {r['restarted_workers']} restarted")
    lines.append("labels (points):")
    width = max((len(k) for k in s["labels"]), default=0)
    for k, v in s["labels"].items():
        lines.append(f"  {k:<{width}}  {v}")
    t = s["seconds"]
    lines.append(
        "time (s): "
        + ", ".join(f"{k.replace('_', '/')} {v:.2f}" for k, v in t.items() if k != "total")
        + f"; total {t['total']:.2f}"
    )
    return "\n".join(lines)


def config_from_args(args):
    """The :class:`~clipfields.dataset.BuildConfig` the parsed options describe: its defaults
    with the fields whose flags were given."""

    if args.background is not None and not args.background.strip():
        raise ClipFieldsError("--background needs a non-empty name (or use --no-background)")
    over = {"vocabulary": load_vocabulary(args.vocab)}
    if args.label_frames is not None:
        over["label_frames"] = frames(args.label_frames)
    if args.background is not None:
        over["background"] = args.background.strip()
    if getattr(args, "no_background", False):
        over["background"] = None
    return _flags.config_from_args(BuildConfig, args, rename=RENAME, **over)


def run(args) -> int:
    """Build the dataset; SIGINT/SIGTERM or a full disk end with what was saved and the command
    that resumes (:mod:`clipfields.commands.stopping`)."""
    from pathlib import Path

    cfg = config_from_args(args)
    rc = ray_config_from_args(args)

    def body():
        res = build_dataset(args.capture, args.output, cfg, overwrite=args.overwrite, ray=rc)
        print(format_summary(res.summary))
        print(f"wrote {res.path}")
        return 0

    # the same command resumes (without --overwrite, which would throw the saved part away)
    return stopping.guarded(
        body,
        lambda: stopping.dataset_saved(Path(args.output)),
        lambda: stopping.command_line(args, drop=("--overwrite",)),
    )
