"""``clipfields label CAPTURE --labels SOURCE -o DATASET_DIR``: build a labelled point dataset."""

from __future__ import annotations

import math

from clipfields.commands import stopping
from clipfields.dataset import BuildConfig, RayConfig, build_dataset
from clipfields.errors import ClipFieldsError
from clipfields.labels.vocab import load_vocabulary

HELP = "label a capture's pixels (ground truth, score maps, LabelMe, detectors) into a dataset"

#: The library's names for what the options set (:func:`clipfields.cli.translate`).
_BUILD = (
    "labels format stride label_frames num_labelled seed text_encoder clip detector_model sam "
    "detector_threshold background max_points_per_frame subsample depth_min depth_max "
    "voxel_size frames_per_shard"
)
FLAGS = {
    **{f"BuildConfig.{k}": "--" + k.replace("_", "-") for k in _BUILD.split()},
    "BuildConfig.vocabulary": "--vocab",
    "CaptureOptions.stride": "--stride",
    "open_capture(format=...)": "--format",
    "overwrite=True": "--overwrite",
    "RayConfig.address": "--ray",
    "RayConfig.workers": "--ray-workers",
    "RayConfig.num_cpus": "--ray-num-cpus",
    "RayConfig.num_gpus": "--ray-num-gpus",
}


def frames(s: str) -> list[int]:
    """``--label-frames``' ``I,J,K`` as integers."""
    try:
        return [int(x) for x in s.replace(" ", "").split(",") if x]
    except ValueError:
        raise ClipFieldsError(
            f"--label-frames must be comma-separated integers, got {s!r}"
        ) from None


def add_frame_arguments(p):
    """``--format``, ``--stride``, ``--label-frames`` / ``--num-labelled`` and ``--seed``: which
    frames of a capture are read and which carry labels (``label`` and ``update``)."""
    p.add_argument("--format", default=None, help="capture format (default: auto-detect)")
    p.add_argument("--stride", type=int, default=1, help="keep every N-th frame")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--label-frames", default=None, metavar="I,J,K",
                   help="frames that carry labels (capture indices)")  # fmt: skip
    g.add_argument("--num-labelled", type=int, default=None, metavar="K",
                   help="label K frames drawn with --seed (default: every frame)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)


def add_arguments(p):

    d = BuildConfig()
    p.add_argument("capture", metavar="CAPTURE", help="capture folder or file")
    p.add_argument("--labels", required=True, metavar="SOURCE",
                   help="gt | labelme:DIR | scores | owlv2 | owlvit | grounding-dino | detic")  # fmt: skip
    p.add_argument("-o", "--output", required=True, metavar="DATASET_DIR")
    add_frame_arguments(p)
    p.add_argument("--vocab", default=None, metavar="FILE|a,b,c",
                   help="label names: detector prompts (default ScanNet200) / allowed labels")  # fmt: skip
    p.add_argument("--text-encoder", default="mpnet", metavar="mpnet|minilm|PATH")
    p.add_argument("--clip", default=d.clip, metavar="NAME|PATH|none",
                   help=f"CLIP for view/region embeddings (default {d.clip}; none: off)")  # fmt: skip
    p.add_argument("--detector-model", default=None, metavar="ID|PATH")
    p.add_argument("--detector-threshold", type=float, default=None)
    p.add_argument("--sam", default=None, metavar="ID|PATH",
                   help="SAM turning detector boxes into masks (default: depth-aware box mask)")  # fmt: skip
    p.add_argument("--background", default=d.background, metavar="NAME",
                   help="name of the everything-else class (gt id 0, pixels no detection "
                   f"claims; default {d.background!r}); --no-background: none")  # fmt: skip
    p.add_argument("--no-background", dest="background", action="store_const", const=None,
                   help="no everything-else class (ground-truth id 0 stays unlabelled)")  # fmt: skip
    p.add_argument("--max-points-per-frame", type=int, default=d.max_points_per_frame)
    p.add_argument("--subsample", type=float, default=d.subsample,
                   help="keep each labelled pixel with this probability")  # fmt: skip
    p.add_argument("--depth-min", type=float, default=0.0, help="metres")
    p.add_argument("--depth-max", type=float, default=math.inf, help="metres")
    p.add_argument("--voxel-size", type=float, default=d.voxel_size, metavar="M",
                   help="query resolution: the voxel the scene cloud is fused into, metres "
                        "(default: from the scene's size, 0.005 for a shelf bin, 0.02 for a "
                        "room)")  # fmt: skip
    p.add_argument("--frames-per-shard", type=int, default=d.frames_per_shard)
    p.add_argument("--overwrite", action="store_true", help="discard what DATASET_DIR holds")
    add_ray_arguments(p)


def add_ray_arguments(p):
    """``--ray [ADDRESS]``, ``--ray-workers``, ``--ray-num-cpus``, ``--ray-num-gpus``: label the
    chunks on Ray workers (:class:`~clipfields.dataset.RayConfig`; docs/ray.md)."""
    d = RayConfig()
    g = p.add_argument_group("labelling on Ray (the clipfields[ray] extra; docs/ray.md)")
    g.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="label the chunks of frames on Ray workers; ADDRESS: a running cluster "
                   "(auto, HOST:6379, ray://HOST:10001), none: a local cluster started for "
                   "the run and stopped after it. Put it after CAPTURE (or --ray=ADDRESS)")  # fmt: skip
    g.add_argument("--ray-workers", type=int, default=None, metavar="N",
                   help=f"Ray workers, each loading the models once (default {d.workers})")  # fmt: skip
    g.add_argument("--ray-num-cpus", type=float, default=None, metavar="C",
                   help=f"CPUs each worker reserves (default {d.num_cpus:g})")  # fmt: skip
    g.add_argument("--ray-num-gpus", type=float, default=None, metavar="G",
                   help=f"GPUs each worker reserves; > 0: its models on CUDA (default "
                   f"{d.num_gpus:g})")  # fmt: skip


def ray_config_from_args(args) -> RayConfig | None:
    """The :class:`~clipfields.dataset.RayConfig` of ``--ray`` and its options, or None (no
    ``--ray``: labelling in this process, Ray never imported)."""
    given = {
        k: getattr(args, f"ray_{k}")
        for k in ("workers", "num_cpus", "num_gpus")
        if getattr(args, f"ray_{k}") is not None
    }
    if args.ray is None:
        if given:
            flag = "--ray-" + next(iter(given)).replace("_", "-")
            raise ClipFieldsError(f"{flag} needs --ray (labelling on Ray workers)")
        return None
    rc = RayConfig(address=args.ray.strip() or None, **given)
    rc.check()
    return rc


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
    """The :class:`~clipfields.dataset.BuildConfig` the parsed options describe."""

    if args.background is not None and not args.background.strip():
        raise ClipFieldsError("--background needs a non-empty name (or use --no-background)")
    return BuildConfig(
        labels=args.labels,
        format=args.format,
        stride=args.stride,
        label_frames=None if args.label_frames is None else frames(args.label_frames),
        num_labelled=args.num_labelled,
        seed=args.seed,
        vocabulary=load_vocabulary(args.vocab),
        text_encoder=args.text_encoder,
        clip=args.clip,
        detector_model=args.detector_model,
        sam=args.sam,
        detector_threshold=args.detector_threshold,
        background=None if args.background is None else args.background.strip(),
        max_points_per_frame=args.max_points_per_frame,
        subsample=args.subsample,
        depth_min=args.depth_min,
        depth_max=args.depth_max,
        voxel_size=args.voxel_size,
        frames_per_shard=args.frames_per_shard,
    )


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
