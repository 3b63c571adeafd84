"""``clipfields query RUN_DIR "TEXT"``: where in the scene is TEXT?"""

from __future__ import annotations

import json
import sys

from clipfields.encoders import ClipEncoder
from clipfields.errors import ClipFieldsError
from clipfields.memory import load, not_found_reason

#: A one-shot command: a feature cache that cannot be written (a full disk) ends it with its
#: error line (clipfields.cli, StoreNotCachedWarning), not an answer computed in RAM.
ONE_SHOT = True

HELP = (
    "Answer a text query over a trained run: whether it is there, the ranked objects, the best "
    "3D point inside the best object, top-k points, heatmaps."
)


def parse_vector(text: str | None, what: str = "--up"):
    """``"x,y,z"`` -> ``[3]`` floats (None passes through)."""
    if text is None:
        return None
    try:
        v = [float(x) for x in text.replace(" ", ",").split(",") if x]
    except ValueError:
        v = []
    if len(v) != 3:
        raise ClipFieldsError(f"{what} takes three comma-separated numbers, e.g. 0,0,1")
    return v


def parse_weights(text: str):
    if "," in text or ":" in text:
        try:
            w = tuple(float(x) for x in text.replace(":", ",").split(","))
        except ValueError:
            raise ClipFieldsError(f"--weights: expected S,V or a preset, got {text!r}") from None
        return w
    return text


def add_output_arguments(parser) -> None:
    parser.add_argument("--top-k", type=int, default=10, help="spatially distinct answers")
    parser.add_argument(
        "--nms-radius", type=float, default=0.1, help="min distance between answers, m"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--heatmap", metavar="OUT.ply", help="write a coloured heatmap PLY")
    parser.add_argument("--png", metavar="OUT.png", help="render the heatmap (bird's-eye view)")
    parser.add_argument("--up", help="up vector of the world frame, e.g. 0,0,1 (for --png)")
    parser.add_argument(
        "--clip", metavar="NAME|PATH", help="CLIP model to use (default: the one the run names)"
    )


def clip_factory(spec):
    """A lazy CLIP encoder for ``--clip`` (None: the run's own)."""
    if spec is None:
        return None

    def make():

        return ClipEncoder(spec)

    return make


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("text", metavar="TEXT")
    parser.add_argument(
        "--mode",
        choices=["semantic", "visual", "both"],
        default="semantic",
        help="semantic head (Sentence-BERT), visual head (CLIP), or both (default: semantic)",
    )
    parser.add_argument(
        "--weights",
        default="balanced",
        help="for --mode both: S,V weights of the z-scored heads, or balanced|literal|visual",
    )
    add_output_arguments(parser)


def emit(mem, res, args) -> None:
    """Write the requested heatmaps and print ``res`` (JSON or text)."""
    written = []
    if args.heatmap:
        mem.export_ply(args.heatmap, res)
        written.append(args.heatmap)
    if args.png:
        mem.render_png(args.png, res, up=parse_vector(args.up))
        written.append(args.png)
    if args.json:
        out = res.to_json()
        if written:
            out["files"] = written
        print(json.dumps(out))
        return

    def v3(p):
        return f"({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f})"

    if res.found is False and res.seen_gone:
        g = res.seen_gone
        print(f"{res.query!r} ({res.mode}): NOT FOUND: seen gone: the {g['label']} last seen "
              f"at {v3(g['xyz'])} m in capture {g['last_seen']}, gone in capture "
              f"{g['gone_in']}")  # fmt: skip
    elif res.found is False:
        print(f"{res.query!r} ({res.mode}): NOT FOUND: {not_found_reason(res)}")
    elif res.object is not None:
        print(f"{res.query!r} ({res.mode}): found: {res.object.label}")
    else:
        print(f"{res.query!r} ({res.mode}):")
    guess = "best guess" if res.found is False else "best point"
    print(f"  {guess} {v3(res.best)} m, score {res.score:.4f}")
    if res.objects:
        print("  objects:")
    for j, o in enumerate(res.objects, 1):
        b = o["box"]
        print(f"  {j:2d}. {o['label']}  relative {o['relative_score']:.3f}  centroid "
              f"{v3(o['centroid'])}  box {v3(b['min'])}..{v3(b['max'])}  "
              f"{o['point_count']} points")  # fmt: skip
    print("  top-k points:")
    for j, t in enumerate(res.top_k, 1):
        print(f"  {j:2d}. {v3(t['xyz'])}  {t['score']:.4f}")
    for w in written:
        print(f"wrote {w}", file=sys.stderr)


def run(args) -> int:
    if not args.text.strip():
        raise ClipFieldsError("the query is empty; ask for something, e.g. 'tissue box'")
    mem = load(args.run_dir, clip_encoder=clip_factory(args.clip))
    res = mem.query(
        args.text,
        mode=args.mode,
        top_k=args.top_k,
        nms_radius=args.nms_radius,
        weights=parse_weights(args.weights),
    )
    emit(mem, res, args)
    return 0
