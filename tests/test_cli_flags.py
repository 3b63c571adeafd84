"""Only the CLI speaks in flags: library messages name config fields (``TrainConfig.steps``),
the CLI rewrites them into the flag the user typed (``clipfields.cli.translate``); and the CLI's
process-wide set-up (threading policy, loading the commands) happens in one place, loudly."""

from __future__ import annotations

import ast
import io
import os
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

from clipfields import cli

SRC = Path(cli.__file__).resolve().parent

#: Modules that are command lines themselves: ``cli.py`` and ``commands/``; and the script
#: with its own argparse ``main`` (``python -m clipfields.eval.queries``), whose flags are its
#: own. The benchmarks and the experiments (``python -m benchmarks.NAME``, ``python -m
#: experiments``) live beside the package, outside ``src/clipfields``, so this scan never sees
#: them (issue 26).
CLI_MODULES = ("cli.py", "__main__.py", "commands/", "eval/queries/")

FLAG = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")
#: Not a mention: a cited command line of a script (``python -m clipfields.x --flag``, the
#: command that prints a documented number) and pip's own options (install hints).
CITED = re.compile(r"`+python\s+-m\s[^`]*`+|pip install(?:\s+--[\w-]+)+")


def _texts(source: str):
    """``(line, text)`` of every string constant (implicit concatenations and f-strings
    joined) and every comment of a Python source."""
    tree = ast.parse(source)
    inner = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):
            inner.update(id(v) for v in node.values)
            text = "".join(v.value if isinstance(v, ast.Constant) else "{}" for v in node.values)
            yield node.lineno, text
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in inner:
            yield node.lineno, node.value
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            yield tok.start[0], tok.string


def flag_mentions(source: str) -> list[tuple[int, str]]:
    """``(line, flag)`` for each command-line flag a Python source's strings or comments name."""
    found = []
    for line, text in _texts(source):
        for m in FLAG.finditer(CITED.sub(" ", text)):
            found.append((line, m.group(0)))
    return sorted(set(found))


def test_the_scan_finds_flags_in_messages_docstrings_and_comments():
    src = '''
"""Module doc: set ``--voxel-size``."""
def f(x):
    # pass --overwrite to replace it
    raise ValueError(f"{x}: bad, try "
                     "--steps 10")
'''
    assert sorted(f for _, f in flag_mentions(src)) == ["--overwrite", "--steps", "--voxel-size"]
    cited = '''
"""Chosen by ``python -m clipfields.eval.queries
--select``; a table row |---|, a range 1--2, an option TrainConfig.steps."""
HINT = "pip install --no-deps some-model"
'''
    assert flag_mentions(cited) == []


def test_no_library_module_mentions_a_cli_flag():
    offenders = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        if rel.startswith(CLI_MODULES):
            continue
        for line, flag in flag_mentions(path.read_text(encoding="utf-8")):
            offenders.append(f"src/clipfields/{rel}:{line}: {flag}")
    assert not offenders, "library modules name CLI flags (name config fields instead):\n" + (
        "\n".join(offenders)
    )


def test_translate_rewrites_library_names_longest_first():
    flags = {
        "TrainConfig.precision": "--precision",
        "TrainConfig.precision='bf16'": "--precision bf16",
        "overwrite=True": "--overwrite",
    }
    assert (
        cli.translate("TrainConfig.precision='bf16' needs bf16 units", flags)
        == "--precision bf16 needs bf16 units"
    )
    assert (
        cli.translate("TrainConfig.precision must be one of auto; or pass overwrite=True", flags)
        == "--precision must be one of auto; or pass --overwrite"
    )
    # a longer name that merely starts like a known one is left alone
    assert cli.translate("XTrainConfig.precisions", flags) == "XTrainConfig.precisions"


def test_only_typed_flags_replace_config_fields_but_suggestions_always_do():
    table = {"FieldConfig.hidden": "--hidden", "TrainConfig.steps": "--steps",
             "resume=True": "--resume"}  # fmt: skip
    got = cli.typed_flags(table, ["train", "-o", "run", "--step=5", "--", "x"])
    assert got == {**cli.COMMON_FLAGS, "TrainConfig.steps": "--steps", "resume=True": "--resume"}
    msg = "config.json: FieldConfig.hidden must be an integer; pass resume=True"
    assert (
        cli.translate(msg, got)
        == "config.json: FieldConfig.hidden must be an integer; pass --resume"
    )


def test_each_command_table_names_its_own_flags():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    checked = 0
    for name, mod in cli._load_commands().items():
        options = {s for a in sub.choices[name]._actions for s in a.option_strings}
        for field, flag in getattr(mod, "FLAGS", {}).items():
            assert flag.split()[0] in options, (name, field, flag)
            checked += 1
    assert checked > 40


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--steps", "-1"], "--steps"),
        (["--grid-levels", "0"], "--grid-levels"),
        (["--hidden", "0"], "--hidden"),
        (["--lr", "0"], "--lr"),
        (["--checkpoint-every", "-2"], "--checkpoint-every"),
    ],
)
def test_train_errors_name_the_flag_typed(tmp_path, capsys, args, flag):
    rc = cli.main(["train", str(tmp_path / "ds"), "-o", str(tmp_path / "run"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"error: {flag} must be "), err
    assert "Config." not in err[0], err
    assert not (tmp_path / "run").exists()


def test_library_warnings_and_errors_reach_the_user_in_flags(monkeypatch, capsys):
    import warnings

    from clipfields.commands import export
    from clipfields.errors import ClipFieldsError

    def run(args):
        warnings.warn("StoreConfig.dims 3 keeps little of the energy", UserWarning, stacklevel=1)
        raise ClipFieldsError("out: exists; choose a new folder or pass overwrite=True")

    monkeypatch.setattr(export, "run", run)
    with pytest.warns(UserWarning, match=r"^--dims 3 keeps little"):
        rc = cli.main(["export", "run", "-o", "out", "--dims", "3"])
    assert rc == 2
    assert (
        capsys.readouterr().err == "error: out: exists; choose a new folder or pass --overwrite\n"
    )


def test_a_command_module_that_fails_to_import_is_an_error_naming_it(monkeypatch):
    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, "no_such_command"])
    with pytest.raises(ImportError, match=r"'no_such_command'.*clipfields\.commands\.no_such"):
        cli._load_commands()


def test_threading_policy_is_set_by_main_not_by_importing_the_cli():
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["PYTHONPATH"] = str(SRC.parent) + os.pathsep + env.get("PYTHONPATH", "")
    code = (
        "import os, clipfields.cli as c; a = os.environ.get('OMP_WAIT_POLICY'); "
        "c.set_threading_policy(); print(a, os.environ.get('OMP_WAIT_POLICY'))"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", "PASSIVE"]
    env["OMP_WAIT_POLICY"] = "ACTIVE"  # the user's own setting wins
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["ACTIVE", "ACTIVE"]


def test_only_the_cli_sets_process_wide_threading_policy():
    setters = re.compile(r"environ(?:\.setdefault\(|\[)\s*['\"](?:OMP|MKL|OPENBLAS)_")
    places = [
        p.relative_to(SRC).as_posix()
        for p in SRC.rglob("*.py")
        if setters.search(p.read_text(encoding="utf-8"))
    ]
    assert places == ["cli.py"]


def test_a_one_shot_command_imports_its_own_command_module_only():
    """``clipfields query`` (a cold start) loads the query command, not the server, the
    trainer or the labellers; ``--help`` and a mistyped command still see every command."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC.parent) + os.pathsep + env.get("PYTHONPATH", "")
    code = (
        "import sys, clipfields.cli as c\n"
        "rc = c.main(['query', '/no/such/run', 'sofa'])\n"
        "mods = sorted(m for m in sys.modules if m.startswith('clipfields.commands.'))\n"
        "print(rc, ' '.join(mods), 'fastapi' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    rc, mods, fastapi = out.stdout.split()
    assert rc == "2" and "no such run folder" in out.stderr
    assert mods == "clipfields.commands.query" and fastapi == "False"
    assert cli.command_of(["query", "run", "x"]) == "query"
    assert cli.command_of(["--help"]) is None and cli.command_of(["qurey", "x"]) is None
    assert set(cli.build_parser()._subparsers._group_actions[0].choices) == set(cli.COMMANDS)
