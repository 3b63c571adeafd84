"""``clipfields localize RUN_DIR IMAGE``: where in the scene is what this image shows?"""

from __future__ import annotations

from clipfields.commands.query import add_output_arguments, clip_factory, emit
from clipfields.memory import load, load_image

#: A one-shot command: a feature cache that cannot be written (a full disk) ends it with its
#: error line (clipfields.cli, StoreNotCachedWarning), not an answer computed in RAM.
ONE_SHOT = True

HELP = "Find what an image shows in a trained run (CLIP image vs the visual head)."


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("image", metavar="IMAGE", help="an image file (PNG, JPEG)")
    add_output_arguments(parser)


def run(args) -> int:
    img = load_image(args.image)  # a bad path fails before the run is loaded
    mem = load(args.run_dir, clip_encoder=clip_factory(args.clip))
    res = mem.localize(img, top_k=args.top_k, nms_radius=args.nms_radius)
    res.query = str(args.image)
    emit(mem, res, args)
    return 0
