"""Only the CLI speaks in flags: library messages name config fields (``TrainConfig.steps``),
the CLI rewrites them into the flag the user typed (``clipfields.cli.translate``); and the CLI's
process-wide set-up (threading policy, loading the commands) happens in one place, loudly."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import io
import os
import re
import subprocess
import sys
import tokenize
from pathlib import Path
from typing import Literal

import pytest

from clipfields import cli
from clipfields.dataset import BuildConfig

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


# ------------------------------------------------------------------ the flag generator
@dataclasses.dataclass
class ToyConfig:
    """A config.

    Attributes:
        size_m: the size, metres. What follows the first sentence is not help.
        mode: how (``a`` or ``b``; :func:`~x.y.z` says more).
        on: whether.
        count, label: shared text
            on two lines.
        pair: a tuple.
    """

    size_m: float = 0.5
    mode: Literal["a", "b"] = "a"
    on: bool = True
    count: int | None = None
    label: str = "x"
    pair: tuple[int, int] = (1, 2)


def test_generated_flags_follow_the_fields_and_only_given_ones_override():
    from clipfields.commands import _flags

    p = argparse.ArgumentParser()
    table = _flags.add_config_flags(p, ToyConfig, skip=("pair",), aliases={"size_m": "--size"})
    assert table == {"ToyConfig.size_m": "--size-m", "ToyConfig.mode": "--mode", "ToyConfig.on": "--on",
                     "ToyConfig.count": "--count", "ToyConfig.label": "--label"}  # fmt: skip
    helps = {a.option_strings[0]: a.help for a in p._actions if a.option_strings}
    assert helps["--size-m"] == "the size, metres (default 0.5)"
    assert helps["--mode"] == "how (a or b; z says more) (default a)"
    assert helps["--count"] == "shared text on two lines"
    assert helps["--on"] == "whether (default on)"
    args = p.parse_args(["--size", "2", "--no-on", "--mode", "b"])
    cfg = _flags.config_from_args(
        ToyConfig, args, base=ToyConfig(label="y", count=3), skip=("pair",)
    )
    assert cfg == ToyConfig(size_m=2.0, mode="b", on=False, count=3, label="y")
    assert _flags.config_from_args(ToyConfig, p.parse_args([]), skip=("pair",)) == ToyConfig()
    # an error about the field names the spelling typed, the older one included
    flags = cli.typed_flags(table, ["--size", "2"], args._aliases_typed)
    assert cli.translate("ToyConfig.size_m must be > 0", flags) == "--size must be > 0"
    with pytest.raises(SystemExit):
        p.parse_args(["--mode", "c"])
    with pytest.raises(TypeError, match="no flag"):
        _flags.add_config_flags(argparse.ArgumentParser(), ToyConfig)  # pair: skip it or flag it


# ------------------------------------------------------------------ flags <-> config fields
#: For each command, the config classes it takes and the fields of each that have no flag of
#: that command, with the reason (issue 26: every config field is a flag, every flag a field).
_FROM_DATASET = "set from the dataset (its encoders' dimensions, its instance ids)"
_TRAIN_EXEMPT = {
    "TrainConfig": {"betas": "a pair; set in Python only"},
    "FieldConfig": {
        "grid": "a nested config: its fields are the --grid-* flags (HashGridConfig)",
        "text_dim": _FROM_DATASET,
        "clip_dim": _FROM_DATASET,
        "num_instances": _FROM_DATASET,
    },
    "HashGridConfig": {},
}
_LABEL_EXEMPT = {"BuildConfig": {}, "RayConfig": {}}
_UPDATE_BUILD = ("labels", "format", "stride", "label_frames", "num_labelled", "seed")
CONFIGS = {
    "ingest": {
        "CaptureOptions": {"load_labels": "ingest fuses no labels"},
        "IngestConfig": {},
    },
    "label": _LABEL_EXEMPT,
    "train": _TRAIN_EXEMPT,
    "build": {**_LABEL_EXEMPT, **_TRAIN_EXEMPT},
    "update": {
        "UpdateConfig": {},
        # the new capture's labelling takes the run's own build settings but the frames'
        "BuildConfig": {
            f.name: "the run's own build's"
            for f in dataclasses.fields(BuildConfig)
            if f.name not in _UPDATE_BUILD
        },
    },
    "export": {"StoreConfig": {}},
    "demo": {"DemoConfig": {"queries": "the demo's query table, set in Python only"}},
    "goto": {"LookAtConfig": {}},
    "serve": {"ServerConfig": {}},
    "view": {"ServerConfig": {}},
    # options of one Memory call each (Memory.query, localize, segment), no config class
    "query": {},
    "localize": {},
    "segment": {},
    "build-many": {},
}

#: Options of a command that are no config field: where its input and output are, what it
#: prints, how it treats an existing output; and the arguments of one library call.
_OUTPUT = {"-o", "--output", "-h", "--help"}
_QUERY_OUT = {"--top-k", "--nms-radius", "--json", "--heatmap", "--png", "--up", "--clip"}
COMMAND_LEVEL = {
    "ingest": {"--format", "--format-option"},  # open_capture(format=), CaptureOptions' dict
    "label": {"--overwrite", "--no-background"},  # --no-background: BuildConfig.background None
    "train": {"--resume", "--preset", "--no-instance"},  # a preset is a TrainConfig base
    # --overwrite: label's, which build inherits and ignores (a build always resumes)
    "build": {"--dataset", "--no-background", "--preset", "--no-instance", "--overwrite"},
    "update": set(),
    "export": {"--overwrite"},
    "demo": set(),
    "goto": {"--xyz", "--mode", "--up", "--anyway", "--json"},  # Memory.look_at's
    "serve": set(),
    "view": set(),
    "query": {"--mode", "--weights", *_QUERY_OUT},  # Memory.query's, and what is printed
    "localize": _QUERY_OUT,
    "segment": {"--capture", "--frame", "--labels", "--method", "--unknown", "--json"},
    "build-many": {"--ray", "--parallel", "--num-cpus", "--num-gpus"},  # its Ray cluster
}


def _config_class(name):
    import clipfields.dataset
    import clipfields.demo
    import clipfields.field
    import clipfields.ingest
    import clipfields.io
    import clipfields.navigation
    import clipfields.server._config
    import clipfields.store
    import clipfields.train
    import clipfields.update

    for mod in (clipfields.train, clipfields.field, clipfields.dataset, clipfields.io,
                clipfields.ingest, clipfields.update, clipfields.store, clipfields.demo,
                clipfields.navigation, clipfields.server._config):  # fmt: skip
        if hasattr(mod, name):
            return getattr(mod, name)
    raise AssertionError(f"no config class {name}")


def test_every_command_is_listed_for_the_flag_coverage_check():
    assert set(CONFIGS) == set(cli.COMMANDS) == set(COMMAND_LEVEL)


@pytest.mark.parametrize("name", cli.COMMANDS)
def test_every_config_field_has_a_flag_and_every_flag_a_config_field(name):
    """Each field of the config classes a command takes is in its ``FLAGS`` table (so its
    errors name the flag) or exempt with a reason above; each of its options is a ``FLAGS``
    flag (``--x``/``--no-x`` of a bool field, an older spelling of one) or one of its few
    command-level options."""
    from clipfields.commands import _flags

    mod = cli._load_commands([name])[name]
    parser = cli.build_parser(name)
    sub = next(a for a in parser._actions if a.dest == "command").choices[name]
    table = getattr(mod, "FLAGS", {})
    missing = []
    for cls_name, exempt in CONFIGS[name].items():
        cls = _config_class(cls_name)
        for f in dataclasses.fields(cls):
            key = f"{cls_name}.{f.name}"
            if f.name in exempt:
                assert key not in table, f"{key} has a flag; drop its exemption"
            elif key not in table:
                missing.append(key)
    assert not missing, f"{name}: config fields with no flag: {missing}"
    flags = {v.split()[0] for v in table.values() if v.startswith("-")}
    stray = []
    for action in sub._actions:
        if not action.option_strings:
            continue  # a positional argument (where the input is)
        if isinstance(action, _flags._Alias):
            assert action.canonical in flags, (name, action.option_strings)
            assert action.help == argparse.SUPPRESS, (name, action.option_strings)
            continue
        if set(action.option_strings) & flags:
            continue
        stray += [s for s in action.option_strings if s not in COMMAND_LEVEL[name] | _OUTPUT]
    assert not stray, f"{name}: options that set no config field and are not listed: {stray}"
