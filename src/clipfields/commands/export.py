"""``clipfields export RUN_DIR -o MEMORY_DIR``: the small folder a robot needs to answer queries."""

from __future__ import annotations

import argparse
from pathlib import Path

from clipfields.commands import _flags, stopping
from clipfields.export import export_memory
from clipfields.store import DTYPES, StoreConfig

HELP = "export a run as a small memory to deploy (fp16 weights, scene, feature store; no optimizer)"


def _options(p) -> dict[str, str]:
    """A flag for each :class:`~clipfields.store.StoreConfig` field; their
    :func:`clipfields.cli.translate` table."""
    d = StoreConfig()
    keep = f"{d.energy:.1%}".replace("%", "%%")  # argparse formats help strings with %
    return _flags.add_config_flags(
        p,
        StoreConfig,
        choices={"dtype": sorted(DTYPES)},
        metavar={"dims": "K"},
        help={
            "dtype": f"feature store precision (default {d.dtype}, one scale per point)",
            "dims": f"projected feature dimensions (default: the fewest keeping {keep} of the "
            "features' energy)",
        },
    )


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = {**_options(argparse.ArgumentParser(add_help=False)), "overwrite=True": "--overwrite"}


def add_arguments(p):

    p.add_argument("run", metavar="RUN_DIR", help="run folder (`clipfields train`)")
    p.add_argument("-o", "--output", required=True, metavar="MEMORY_DIR",
                   help="the memory folder to write (must not exist)")  # fmt: skip
    _options(p)
    p.add_argument("--overwrite", action="store_true",
                   help="replace MEMORY_DIR when it holds an exported memory")  # fmt: skip


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def run(args) -> int:
    """Export, with SIGINT/SIGTERM ending it in one ``interrupted:`` line and no temp folder
    left (:func:`clipfields.commands.stopping.guarded`): the memory is written whole or not at
    all, and one that ``--overwrite`` replaces is kept until the new one takes its place."""
    out = Path(args.output)
    had = out.exists()

    def body() -> int:
        cfg = _flags.config_from_args(StoreConfig, args)
        res = export_memory(args.run, args.output, cfg, overwrite=args.overwrite)
        heads = ", ".join(
            f"{n} {h['dims']}/{h['dim']} dims {h['dtype']}"
            for n, h in res["store"]["heads"].items()
        )
        files = ", ".join(f"{n} {_mb(b)}" for n, b in res["files"].items())
        print(f"scene points: {res['points']:,}; feature store: {heads}")
        print(f"files: {files}")
        print(f"wrote {res['path']} ({_mb(res['bytes'])})")
        return 0

    def saved() -> str:
        if had:
            return f"{out} holds a whole memory (the one it held, unless the export had finished)"
        if out.exists():
            return f"{out} was written whole (the export had finished)"
        return f"nothing was written to {out}"

    return stopping.guarded(body, saved, lambda: stopping.command_line(args))
