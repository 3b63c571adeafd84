"""``clipfields demo``: labels, training, held-out segmentation and queries on the APC sample."""

from __future__ import annotations

from pathlib import Path

from clipfields.demo import DemoConfig, run_demo

HELP = "Run the whole pipeline on the APC shelf sample scene and write a report."


def add_arguments(parser) -> None:
    parser.add_argument(
        "-o", "--output", default="clipfields-demo", help="output folder (default clipfields-demo)"
    )
    parser.add_argument("--quick", action="store_true", help="40 training steps (smoke test)")
    parser.add_argument(
        "--steps", type=int, default=None, help="training steps (default 150; 40 with --quick)"
    )
    parser.add_argument(
        "--minutes", type=float, default=6.0, help="training time budget (default 6 min)"
    )
    parser.add_argument("--clip", default="none", help="a local CLIP model folder (default none)")
    parser.add_argument("--text-encoder", default="mpnet", help="mpnet (default) or minilm")


def run(args) -> int:
    cfg = DemoConfig(
        out_dir=Path(args.output),
        quick=args.quick,
        steps=args.steps,
        minutes=args.minutes,
        clip=args.clip,
        text_encoder=args.text_encoder,
    )
    run_demo(cfg)
    return 0
