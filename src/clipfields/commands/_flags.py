"""Command-line flags generated from the config dataclasses (issue 26): one flag per field, so a
new config field is a new flag, with its docstring as help, and nothing else to edit.

:func:`add_config_flags` adds a config class's flags to a parser (or an argument group) and
returns the :data:`clipfields.cli.translate` table of what it made (``{"TrainConfig.steps":
"--steps"}``), so the commands' ``FLAGS`` tables are no longer written by hand;
:func:`config_from_args` builds the config back from the parsed options, taking only the
fields the user gave over a ``base`` (a preset, say).

How a field becomes a flag:

- name: ``--`` + prefix + the field's name in kebab case (``batch_size`` -> ``--batch-size``),
  or ``rename[field]``; ``aliases[field]``: older spellings that still work, hidden from the
  help (a library error then names the spelling the user typed);
- type from the annotation: ``bool`` -> ``--x/--no-x`` (:class:`argparse.BooleanOptionalAction`),
  ``Literal[...]`` and enums -> ``choices``, ``X | None`` -> ``X`` (None is "not given"),
  ``int``, ``float``, ``str``, ``Path``; any other type (tuples, dicts, nested configs) must be
  skipped, explicitly, by the caller;
- help: the field's entry in the class docstring's ``Attributes:`` section (its first
  sentence, reST markup dropped), or ``help[field]``, then the default (``defaults[field]``
  where the command's differs from the dataclass's, e.g. a preset's);
- the parsed value is None unless the user gave the flag (argparse's default is None), which
  is how :func:`config_from_args` tells a given value from a default one.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import inspect
import re
import types
import typing
from pathlib import Path

#: The parsed options' ``{flag: alias typed}`` of the older spellings a command line used.
ALIASES_TYPED = "_aliases_typed"


class _Alias(argparse.Action):
    """An older spelling of a flag: sets the flag's ``dest`` (to ``const`` for a bool's) and
    records the spelling typed in ``args._aliases_typed`` (``{flag: alias}``), so that an error
    names the spelling the user typed (:func:`clipfields.cli.typed_flags`)."""

    def __init__(self, option_strings, dest, canonical: str, const=None, **kw):
        self.canonical = canonical
        super().__init__(option_strings, dest, nargs=0 if const is not None else None,
                         const=const, **kw)  # fmt: skip

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, self.const if self.nargs == 0 else values)
        typed = dict(getattr(namespace, ALIASES_TYPED, None) or {})
        typed[self.canonical] = option_string
        setattr(namespace, ALIASES_TYPED, typed)


_ROLE = re.compile(r":\w+:`~?(?:[\w.]*\.)?([^`]+)`")


def _plain(text: str) -> str:
    """reST markup of a docstring dropped: ``:func:`~a.b.c``` -> ``c``, double backquotes."""
    text = _ROLE.sub(lambda m: m.group(1), text)
    return text.replace("``", "")


def attribute_docs(cls) -> dict[str, str]:
    """``{field: description}`` from the Google-style ``Attributes:`` section of ``cls``'s
    docstring; an entry ``a, b: text`` describes both ``a`` and ``b``."""
    doc = inspect.getdoc(cls) or ""
    lines = doc.splitlines()
    out: dict[str, str] = {}
    try:
        start = next(i for i, x in enumerate(lines) if x.strip() == "Attributes:")
    except StopIteration:
        return out
    head = len(lines[start]) - len(lines[start].lstrip())
    names: list[str] = []
    indent = None
    for line in lines[start + 1 :]:
        if not line.strip():
            continue
        ind = len(line) - len(line.lstrip())
        if ind <= head:
            break
        m = re.match(r"\s*([\w]+(?:\s*,\s*\w+)*)\s*:\s(.*)$", line)
        if m and (indent is None or ind <= indent):
            indent = ind
            names = [n.strip() for n in m.group(1).split(",")]
            for n in names:
                out[n] = m.group(2).strip()
        elif names:
            for n in names:
                out[n] += " " + line.strip()
    return {k: " ".join(v.split()) for k, v in out.items()}


def first_sentence(text: str) -> str:
    """The first sentence of ``text`` (up to a full stop before a capital letter or the end)."""
    m = re.search(r"\.(?=\s+[A-Z(]|$)", text)
    return text[: m.end()] if m else text


def _base_type(tp):
    """``(type, choices, is_bool)`` of a field's annotation; TypeError for one with no flag."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return _base_type(args[0])
        raise TypeError(f"no flag for a union of {args}")
    if origin is typing.Literal:
        values = typing.get_args(tp)
        return type(values[0]), list(values), False
    if tp is bool:
        return bool, None, True
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return (lambda s, tp=tp: tp(s)), [e.value for e in tp], False
    if tp in (int, float, str, Path):
        return tp, None, False
    raise TypeError(f"no flag for a field of type {tp!r}")


def _show(v) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, enum.Enum):
        return str(v.value)
    return str(v)


def flag_of(name: str, prefix: str = "", rename: dict | None = None) -> str:
    """The flag of field ``name``."""
    return (rename or {}).get(name) or "--" + (prefix + name).replace("_", "-")


def dest_of(name: str, prefix: str = "", rename: dict | None = None) -> str:
    """The parsed options' attribute of field ``name``: its flag's name in snake case
    (``--grid-levels``: ``grid_levels``; a renamed ``vocabulary``, ``--vocab``: ``vocab``)."""
    return flag_of(name, prefix, rename).lstrip("-").replace("-", "_")


def add_config_flags(
    p,
    cls,
    *,
    prefix: str = "",
    rename: dict[str, str] | None = None,
    aliases: dict[str, list[str] | str] | None = None,
    skip=(),
    only=None,
    defaults: dict | None = None,
    help: dict[str, str] | None = None,  # noqa: A002 (argparse's word)
    metavar: dict[str, str] | None = None,
    choices: dict[str, list] | None = None,
    types: dict | None = None,
    required=(),
    show_default: bool = True,
) -> dict[str, str]:
    """Add one flag per field of the dataclass ``cls`` to ``p`` (a parser or an argument
    group; see the module docstring for how a field becomes a flag) and return the
    :func:`clipfields.cli.translate` table of what was added: ``{"Cls.field": "--flag"}``.

    Args:
        p: an :class:`argparse.ArgumentParser` or argument group.
        cls: the config dataclass.
        prefix: put before every field's name (``"grid-"``: ``--grid-levels``; the parsed
            attribute is ``grid_levels``).
        rename: ``{field: flag}`` for a flag not named after its field.
        aliases: ``{field: [flag, ...]}``: older spellings, still accepted, not in the help.
        skip: fields given no flag (the caller's exemptions, each with its reason).
        only: the fields to add, in this order (default: every field not skipped, in the
            class's order).
        defaults: ``{field: value}`` shown as the default where the command's differs from the
            dataclass's (the parsed value stays None when the flag is not given).
        help: ``{field: text}`` instead of the docstring's (``%`` is literal in both).
        metavar: ``{field: METAVAR}``.
        choices: ``{field: [values]}`` for a field whose annotation does not list them.
        types: ``{field: type}`` parsing a field's value where its annotation has no flag
            (``str`` for a list the command parses itself); :func:`config_from_args` must
            then be given that field's value.
        required: fields the command line must give.
        show_default: end the docstring's help with the default.
    """
    rename, aliases, defaults = rename or {}, aliases or {}, defaults or {}
    help, metavar, choices, types = help or {}, metavar or {}, choices or {}, types or {}
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    names = list(only) if only is not None else [n for n in fields if n not in skip]
    table = {}
    for name in names:
        f = fields[name]
        tp, opts, is_bool = (types[name], None, False) if name in types else _base_type(hints[name])
        opts = choices.get(name, opts)
        flag = flag_of(name, prefix, rename)
        dest = dest_of(name, prefix, rename)
        if name in defaults:
            default = defaults[name]
        elif f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        text = help.get(name)
        if text is None:
            text = first_sentence(_plain(docs.get(name, ""))).rstrip(".")
            if show_default and default is not None and "default" not in text:
                text += f" (default {_show(default)})"
            text = text.replace("%", "%%")
        kw: dict = {"dest": dest, "default": None, "help": text.strip() or None}
        if is_bool:
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = tp
            if opts is not None:
                kw["choices"] = opts
            if name in metavar:
                kw["metavar"] = metavar[name]
        if name in required:
            kw["required"] = True
        p.add_argument(flag, **kw)
        for alias in (
            [aliases[name]] if isinstance(aliases.get(name), str) else aliases.get(name, [])
        ):
            akw = {"dest": dest, "default": argparse.SUPPRESS, "canonical": flag,
                   "help": argparse.SUPPRESS}  # fmt: skip
            if is_bool:
                akw["const"] = not alias.startswith("--no-")
            else:
                akw["type"] = tp
                if opts is not None:
                    akw["choices"] = opts
            p.add_argument(alias, action=_Alias, **akw)
        table[f"{cls.__name__}.{name}"] = flag
    return table


def given(cls, args, *, prefix: str = "", rename: dict | None = None, skip=()) -> dict:
    """``{field: value}`` of the fields of ``cls`` whose flag the user gave (not None)."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        v = getattr(args, dest_of(f.name, prefix, rename), None)
        if v is not None:
            out[f.name] = v
    return out


def config_from_args(
    cls, args, *, prefix: str = "", rename: dict | None = None, base=None, skip=(), **overrides
):
    """The ``cls`` config of the parsed options ``args``: ``base`` (default ``cls()``) with the
    fields the user gave, then ``overrides``; fields in ``skip`` are never read from
    ``args`` (``prefix`` and ``rename`` as given to :func:`add_config_flags`)."""
    values = {**given(cls, args, prefix=prefix, rename=rename, skip=skip), **overrides}
    if base is None:
        return cls(**values)
    return dataclasses.replace(base, **values)
