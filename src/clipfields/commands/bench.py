"""``clipfields bench``: run the performance suite."""

from __future__ import annotations

from clipfields.bench.runner import ratios, to_markdown
from clipfields.bench.runner import run as run_bench
from clipfields.errors import ClipFieldsError

HELP = "run the performance suite (writes bench.json and bench.md, prints the table)"


def add_arguments(p):
    p.add_argument("--quick", action="store_true", help="small sizes; a smoke test for CI")
    p.add_argument(
        "--only", action="append", metavar="PART", help="run only this part (repeatable)"
    )
    p.add_argument("-o", "--output", default="bench-out", help="output folder")
    p.add_argument(
        "--report",
        metavar="BENCH_JSON",
        help="re-render the table (ratios included) of an earlier run's bench.json; runs nothing",
    )


def run(args) -> int:
    if args.report:
        import json
        from pathlib import Path

        try:
            result = json.loads(Path(args.report).read_text())
        except (OSError, ValueError) as e:
            raise ClipFieldsError(f"{args.report}: cannot read a bench.json ({e})") from None
        result["ratios"] = ratios(result)
        print(to_markdown(result))
        return 0

    _, md, ok = run_bench(quick=args.quick, only=args.only, out_dir=args.output)
    print(md)
    print(f"wrote {args.output}/bench.json and {args.output}/bench.md")
    return 0 if ok else 1
