"""The ``clipfields`` command line.

Each sub-command lives in ``clipfields.commands.<name>`` and exposes ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``; commands are thin wrappers over the library.
User errors (:class:`~clipfields.errors.ClipFieldsError`) print one ``error:`` line and exit
non-zero with no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

# Before torch is imported: OpenMP threads that wait passively instead of spinning. On a busy
# 2-core machine spinning threads made a training step up to 3.7x slower (wall) and burned 2-3x
# the CPU; on an idle one passive waiting costs ~2%. A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError

COMMANDS = [
    "ingest",
    "label",
    "train",
    "build",
    "query",
    "segment",
    "localize",
    "goto",
    "export",
    "demo",
    "eval",
    "bench",
    "serve",
    "view",
]


def _load_commands():
    mods = {}
    for name in COMMANDS:
        modname = f"clipfields.commands.{name}"
        try:
            mods[name] = importlib.import_module(modname)
        except ModuleNotFoundError as e:
            if e.name != modname:  # a real missing dependency: surface it
                raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="clipfields", description="CLIP-Fields: a semantic spatial memory for robots."
    )
    parser.add_argument("--version", action="version", version=f"clipfields {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _load_commands().items():
        p = sub.add_parser(
            name,
            help=mod.HELP,
            description=mod.HELP,
            conflict_handler=getattr(mod, "CONFLICT_HANDLER", "error"),
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args._argv = list(sys.argv[1:] if argv is None else argv)  # for "resume with:" lines
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    try:
        return int(args._run(args) or 0)
    except ClipFieldsError as e:
        # one line, even when the message quotes a multi-line library error (torch's size
        # mismatch lists, for one)
        msg = " ".join(part.strip() for part in str(e).splitlines() if part.strip())
        print(f"error: {msg}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt as e:  # the long commands print their own, fuller line
        signum = getattr(e, "signum", None) or 2
        print(f"interrupted: {signal.Signals(signum).name}", file=sys.stderr)
        return 128 + int(signum)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
