"""The ``clipfields`` command line.

Each sub-command lives in ``clipfields.commands.<name>`` (``build-many``: ``build_many``) and
exposes ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``, and optionally
``FLAGS``: the table from the library's names (config fields such as ``"TrainConfig.steps"``,
keyword arguments such as ``"overwrite=True"``) to the command's flags (``"--steps"``),
made by :func:`clipfields.commands._flags.add_config_flags` as it generates a flag for each
field of the config dataclasses a command takes (``tests/test_cli_flags.py`` checks that every
field has a flag and every flag a field); commands are thin wrappers over the library. User errors (:class:`~clipfields.errors.ClipFieldsError`) print one ``error:``
line, with the library's names rewritten into the flags the user typed (:func:`translate`),
and exit non-zero with no traceback. The library itself never names a flag
(``tests/test_cli_flags.py`` checks its sources).

Process-wide threading policy is set in one place, :func:`set_threading_policy`, which
:func:`main` calls before anything imports torch.

Ctrl-C or SIGTERM from a command's first instant (its imports take seconds) to its end
ends it with one ``interrupted:`` line and exit 130 / 143 (:func:`main`); the long commands
print a fuller line themselves (:mod:`clipfields.commands.stopping`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import signal
import sys
import threading
import warnings

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError, StoreNotCachedWarning

COMMANDS = [
    "ingest",
    "label",
    "train",
    "build",
    "build-many",
    "query",
    "segment",
    "localize",
    "goto",
    "export",
    "update",
    "demo",
    "serve",
    "view",
]


#: Library names every command rewrites: messages that point at another command.
COMMON_FLAGS = {
    "train(..., resume=True)": "`clipfields train -o RUN_DIR --resume`",
    "BuildConfig.clip='none'": "--clip none",
}


def set_threading_policy() -> None:
    """Set the process-wide threading policy; the only place that does, called first by
    :func:`main` (OpenMP reads it when torch loads, so it has no effect once torch is imported;
    child processes inherit it).

    ``OMP_WAIT_POLICY=PASSIVE``: OpenMP threads that wait passively instead of spinning. On a
    busy 2-core machine spinning threads made a training step up to 3.7x slower (wall) and
    burned 2-3x the CPU; on an idle one passive waiting costs ~2%. A user's own setting wins.
    """
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def translate(message: str, flags: dict[str, str]) -> str:
    """``message`` with each library name of ``flags`` (``"TrainConfig.steps"``) replaced by
    its flag (``"--steps"``); the longest name wins where one contains another."""
    if not flags:
        return message
    names = sorted(flags, key=len, reverse=True)
    pattern = re.compile(r"(?<![\w.])(?:" + "|".join(map(re.escape, names)) + r")(?!\w)")
    return pattern.sub(lambda m: flags[m.group(0)], message)


_FIELD = re.compile(r"[A-Z]\w*\.\w+")  # a config field, "TrainConfig.steps"


def typed_flags(
    table: dict[str, str], argv: list[str], aliases: dict[str, str] | None = None
) -> dict[str, str]:
    """What :func:`translate` rewrites for a command line ``argv``: :data:`COMMON_FLAGS`; the
    suggestions of a command's ``table`` (keyword arguments such as ``"overwrite=True"``); and
    its config fields (``"TrainConfig.steps"``) only where the user typed the flag (or a prefix
    of it, as argparse accepts): a value that came from elsewhere (a run's ``config.json``)
    keeps its field's name. ``aliases``: ``{flag: older spelling}`` the user typed instead
    (``{"--voxel-size": "--voxel"}``, the parsed options' ``_aliases_typed``): the field is
    named as typed."""
    typed = [a.split("=", 1)[0] for a in argv if a.startswith("--") and len(a) > 2]
    aliases = aliases or {}
    mine = {}
    for k, v in table.items():
        if not _FIELD.match(k):
            mine[k] = v
            continue
        flag, *rest = v.split(" ", 1)
        if flag in aliases:
            mine[k] = " ".join([aliases[flag], *rest])
        elif any(flag.startswith(t) for t in typed):
            mine[k] = v
    return {**COMMON_FLAGS, **mine}


def _load_commands(names=None):
    """``{name: module}`` of :data:`COMMANDS` (or of ``names``). A command module that fails to
    import is an error naming it (a broken install or a bug), never a command silently
    missing: no command module imports an optional dependency at import time (each does so in
    ``run``)."""
    mods = {}
    for name in names or COMMANDS:
        modname = f"clipfields.commands.{name.replace('-', '_')}"  # build-many: build_many
        try:
            mods[name] = importlib.import_module(modname)
        except Exception as e:
            raise ImportError(
                f"clipfields: the {name!r} command cannot be loaded: importing {modname} failed "
                f"with {type(e).__name__}: {e}"
            ) from e
    return mods


def command_of(argv: list[str]) -> str | None:
    """The command a command line names (its first word, when it is one of :data:`COMMANDS`),
    else None (``--help``, ``--version``, a typo)."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or of ``only`` that one: a one-shot ``clipfields query``
    then imports the query command's modules alone, not the server's, the trainer's or the
    labellers' (seconds of a cold start). ``--help`` and a mistyped command list them all."""
    parser = argparse.ArgumentParser(
        prog="clipfields", description="CLIP-Fields: a semantic spatial memory for robots."
    )
    parser.add_argument("--version", action="version", version=f"clipfields {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, mod in _load_commands([only] if only else None).items():
        p = sub.add_parser(
            name,
            help=mod.HELP,
            description=mod.HELP,
            conflict_handler=getattr(mod, "CONFLICT_HANDLER", "error"),
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run, _flags=getattr(mod, "FLAGS", {}),
                       _one_shot=getattr(mod, "ONE_SHOT", False))  # fmt: skip
    return parser


class Terminated(KeyboardInterrupt):
    """SIGTERM raised as an exception while a command runs (from its first instant: its
    imports take seconds), so that it ends as Ctrl-C does, with one ``interrupted:`` line;
    :class:`clipfields.train.Terminated` is the long commands' own (this module does not
    import the trainer, nor torch, before a command needs it)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


#: The signals :func:`main` turned into exceptions in this process, in order: a command whose
#: work turned the exception into another (a C extension whose initialisation it interrupted
#: raises ImportError) still ends with the ``interrupted:`` line.
_SIGNALLED: list[int] = []


def _raise_terminated(signum, frame):
    _SIGNALLED.append(signum)
    raise Terminated(signum)


def _raise_interrupt(signum, frame):
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt


def forget_interrupt() -> None:
    """Tell CPython that the KeyboardInterrupt being handled was handled. One that passed
    through ``exec``/``eval`` of a string (numpy's and scipy's imports run some) sets a flag
    that makes the interpreter kill itself with SIGINT at exit (exit status -2, whatever
    ``sys.exit`` said); every such evaluation clears it as it starts, so one more does."""
    exec("None")  # a string: the path that resets the flag (a code object does not)


def _interrupted(e: BaseException, when: str = "") -> int:
    """The ``interrupted:`` line of a signal the command did not report itself (the long
    commands print a fuller one: :mod:`clipfields.commands.stopping`); the exit code, 128 +
    the signal's number."""
    return _report_signal(getattr(e, "signum", None) or signal.SIGINT, when)


def _signalled(when: str = "") -> int:
    """The ``interrupted:`` line of the last signal :func:`main` raised, for an exception that
    the interrupted work made of it (an ImportError from a C extension whose initialisation
    the signal broke off); the exit code."""
    return _report_signal(_SIGNALLED[-1], when)


def _report_signal(signum: int, when: str) -> int:
    print(_interrupted_line(signum, when), file=sys.stderr)
    return 128 + int(signum)


def _interrupted_line(signum: int, when: str = "") -> str:
    return f"interrupted: {signal.Signals(signum).name}{when}"


def exit_on_signals_while_starting(module: str) -> None:
    """For ``python -m module`` (a script that ends in :func:`run_script`), called first thing
    in its package: until :func:`run_script` takes over, SIGINT or SIGTERM ends the process at
    once with one ``interrupted:`` line and exit 128 + its number, as a command's start does.
    A script's imports (torch, the library: seconds) write nothing, and a KeyboardInterrupt
    raised among them would be a traceback. Does nothing in any other process (the package
    imported by a test or another program: ``sys.orig_argv`` names the module run)."""
    argv = list(getattr(sys, "orig_argv", []))
    i = argv.index("-m") if "-m" in argv else -1
    if i < 0 or argv[i + 1 : i + 2] != [module]:
        return
    if threading.current_thread() is not threading.main_thread():
        return

    def stop(signum, frame):
        os.write(2, (_interrupted_line(signum, " (while starting)") + "\n").encode())
        os._exit(128 + signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, stop)


def run_script(body) -> int:
    """Run ``body()`` (a script's work: ``python -m benchmarks.runner``, ``python -m
    experiments``) as a command runs: SIGTERM raises :class:`Terminated` while it runs, a
    signal ends it with one ``interrupted:`` line and exit 128 + its number (what it wrote is
    the script's own to clean up: temp folders in ``with`` blocks, children killed by
    ``subprocess.run`` on the way out), a :class:`~clipfields.errors.ClipFieldsError` with one
    ``error:`` line and its exit code. Returns the exit code (``body``'s own when it ends)."""
    old = old_int = None
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, _raise_terminated)
        # Ctrl-C is KeyboardInterrupt again (exit_on_signals_while_starting's handler ends here)
        old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return int(body() or 0)
    except ClipFieldsError as e:
        msg = " ".join(part.strip() for part in str(e).splitlines() if part.strip())
        print(f"error: {msg}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt as e:
        return _interrupted(e)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
            signal.signal(signal.SIGINT, old_int)
        forget_interrupt()


def main(argv: list[str] | None = None) -> int:
    """Run the command line ``argv``; its exit code. SIGTERM raises :class:`Terminated` while
    it runs, as SIGINT raises KeyboardInterrupt (the handler it replaced is restored after;
    commands that report more install their own inside)."""
    set_threading_policy()
    argv = list(sys.argv[1:] if argv is None else argv)
    old = old_int = None
    del _SIGNALLED[:]
    if threading.current_thread() is threading.main_thread():
        old = signal.signal(signal.SIGTERM, _raise_terminated)
        old_int = signal.signal(signal.SIGINT, _raise_interrupt)
    try:
        return _main(argv)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)
            signal.signal(signal.SIGINT, old_int)
        forget_interrupt()  # a signal the command reported (one line) stays reported


def _main(argv: list[str]) -> int:
    try:
        parser = build_parser(command_of(argv))
        args = parser.parse_args(argv)
    except KeyboardInterrupt as e:  # SIGINT, SIGTERM while starting: nothing was done yet
        return _interrupted(e, " (while starting; nothing was done)")
    except Exception:
        if not _SIGNALLED:
            raise
        return _signalled(" (while starting; nothing was done)")
    args._argv = argv  # for "resume with:" lines
    if not getattr(args, "_run", None):
        parser.print_help()
        return 1
    flags = typed_flags(args._flags, args._argv, getattr(args, "_aliases_typed", None))
    show = warnings.showwarning

    def show_translated(message, category, *rest, **kw):  # library warnings speak flags too
        try:
            message = category(translate(str(message), flags))
        except Exception:  # a warning class with another constructor: as it is
            pass
        show(message, category, *rest, **kw)

    warnings.showwarning = show_translated
    try:
        with warnings.catch_warnings():
            if args._one_shot:  # without its cache each call would compute the store anew
                warnings.simplefilter("error", StoreNotCachedWarning)
            return int(args._run(args) or 0)
    except StoreNotCachedWarning as e:
        print(f"error: {e.reason}; the memory's feature cache could not be written: free some "
              "space and run the command again (without the cache, every call computes the "
              "whole feature store)", file=sys.stderr)  # fmt: skip
        return 2
    except ClipFieldsError as e:
        # one line, even when the message quotes a multi-line library error (torch's size
        # mismatch lists, for one)
        msg = " ".join(part.strip() for part in str(e).splitlines() if part.strip())
        print(f"error: {translate(msg, flags)}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt as e:  # the long commands print their own, fuller line
        return _interrupted(e)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception:
        if not _SIGNALLED:
            raise
        return _signalled()
    finally:
        if warnings.showwarning is show_translated:
            warnings.showwarning = show


if __name__ == "__main__":
    sys.exit(main())
