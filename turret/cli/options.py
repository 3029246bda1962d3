"""Command-line options made from the config dataclasses: each field one option, declared once.

``options(cls)`` mirrors config dataclass ``cls`` for tyro: the same fields, types and
defaults (a nested config dataclass mirrored too, as a ``--name.*`` group), each annotated
with its help, the first paragraph of the field's docstring as one paragraph that wraps
normally (tyro keeps the line breaks of a docstring it reads itself). Later paragraphs of
a docstring are for the code's reader and the docs, not for ``--help``.

``command(name, *parts)`` merges the fields of several config classes into one command;
``Flag`` changes how one field shows there (another name or help, a type or default of the
command's own, repeatable). ``config(cls, parsed, flags)`` reads ``cls`` back out
of a parsed command, and ``cls`` checks the values as it does anywhere else.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import itertools
import re
import textwrap
import typing
from typing import Annotated, Any

import tyro

#: ``Flag.default`` of an option that has none (the command requires it).
REQUIRED: Any = dataclasses.MISSING
#: ``Flag.default`` of an option whose default is its field's.
FIELD: Any = object()


@dataclasses.dataclass(frozen=True)
class Flag:
    """How one config field shows on a command line; unset parts are the field's own."""

    name: str | None = None
    """The option's (and the parsed command's attribute's) name, e.g. ``out`` for ``run_dir``."""
    help: str | None = None
    """Help of this command (where the docstring speaks of another one)."""
    type: Any = None
    """Type of this command, e.g. a ``Literal`` of the methods it runs."""
    default: Any = FIELD
    """Default of this command (``REQUIRED``: none; ``FIELD``: the field's)."""
    append: bool = False
    """Repeat the flag for several values (a tuple field)."""


def _docstrings(cls: type) -> dict[str, str]:
    """``{field: docstring}`` of dataclass ``cls`` and its dataclass bases."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # made at run time: no source
            continue
        body = tree.body[0].body
        for node, after in itertools.pairwise(body):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                out[node.target.id] = after.value.value
    return out


def help_text(docstring: str) -> str:
    """A docstring's first paragraph as one line, ``code`` in single backticks."""
    first = inspect.cleandoc(docstring).split("\n\n")[0]
    return re.sub(r"\s+", " ", first).replace("``", "`").strip()


@functools.cache
def field_help(cls: type) -> dict[str, str]:
    """The ``--help`` text of every documented field of ``cls``."""
    return {name: help_text(doc) for name, doc in _docstrings(cls).items()}


def _base_type(tp: Any) -> tuple[Any, tuple[Any, ...]]:
    """``(type, annotations)`` of a possibly ``Annotated`` type."""
    if typing.get_origin(tp) is Annotated:
        return tp.__origin__, tp.__metadata__
    return tp, ()


def _is_config(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _option(cls: type, f: dataclasses.Field, hints: dict, flag: Flag, nested: dict) -> tuple:
    """``(name, type, field)`` of ``make_dataclass`` for config field ``f`` of ``cls``."""
    tp, marks = _base_type(flag.type if flag.type is not None else hints[f.name])
    help_ = flag.help if flag.help is not None else field_help(cls).get(f.name, "")
    if _is_config(tp):
        tp = options(tp, nested)
        default = dataclasses.field(default_factory=tp)
    elif flag.default is REQUIRED:
        default = dataclasses.field()
    elif flag.default is not FIELD:
        default = dataclasses.field(default=flag.default)
    elif f.default is not dataclasses.MISSING:
        default = dataclasses.field(default=f.default)
    else:
        default = dataclasses.field(default_factory=f.default_factory)
    extra = [tyro.conf.UseAppendAction] if flag.append else []
    return flag.name or f.name, Annotated[(tp, *marks, *extra, tyro.conf.arg(help=help_))], default


def _fields(cls: type, flags: dict[str, Flag], types: dict | None = None) -> list[tuple]:
    hints = typing.get_type_hints(cls, localns=types, include_extras=True)
    out = []
    for f in dataclasses.fields(cls):
        nested = {k.partition(".")[2]: v for k, v in flags.items() if k.startswith(f.name + ".")}
        out.append(_option(cls, f, hints, flags.get(f.name, Flag()), nested))
    return out


def options(
    cls: type, flags: dict[str, Flag] | None = None, types: dict[str, type] | None = None
) -> type:
    """The mirror of config dataclass ``cls`` that tyro parses (see the module docstring).

    Args:
        flags: ``{field: Flag}``; a dotted key (``"ppo.adaptive_kl"``) reaches a nested one.
        types: Names of the annotations that ``cls``'s module imports only when needed.
    """
    return command(cls.__name__, (cls, flags or {}), types=types)


def command(
    name: str, *parts: tuple[type, dict[str, Flag]], extra: tuple = (), types: dict | None = None
) -> type:
    """One command with the fields of every ``(config class, flags)`` of ``parts``.

    Args:
        extra: ``(name, type, field)`` of options that are the command's own.
    """
    fields = [option for cls, flags in parts for option in _fields(cls, flags, types)]
    made = dataclasses.make_dataclass(name, [*fields, *extra], frozen=True, kw_only=True)
    made.__doc__ = parts[0][0].__doc__ if len(parts) == 1 else None
    return made


def values(cls: type, parsed: Any, flags: dict[str, Flag] | None = None) -> dict[str, Any]:
    """``{field: value}`` of config class ``cls`` read from ``parsed`` (a ``command``).

    A field renamed by ``flags`` is read from its new name; a nested group becomes its
    config class, unless it already is one (a caller's own config).
    """
    flags = flags or {}
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        value = getattr(parsed, flags.get(f.name, Flag()).name or f.name)
        tp = hints[f.name]
        if _is_config(tp) and not isinstance(value, tp):
            nested = {
                k.partition(".")[2]: v for k, v in flags.items() if k.startswith(f.name + ".")
            }
            value = config(tp, value, nested)
        out[f.name] = value
    return out


def config(cls: type, parsed: Any, flags: dict[str, Flag] | None = None) -> Any:
    """``cls(**values(cls, parsed, flags))``: ``cls`` checks the values."""
    return cls(**values(cls, parsed, flags))


def rewrite(
    argv: list[str], aliases: dict[str, str], kept: dict[str, str] | None = None
) -> tuple[list[str], list[str]]:
    """``argv`` with each deprecated spelling replaced by the option it stands for.

    Args:
        aliases: ``{old: new}``; an old name ending in ``.`` is a group prefix
            (``--snowflake.`` -> ``--nervenet.``), and ``""`` a leading positional argument
            (``turret report DIR`` -> ``--run DIR``).
        kept: ``{old: new}`` of deprecated options that stay as they are (their meaning
            differs from the new one's); they only warn.

    Returns:
        The new argv and one warning per deprecated spelling used.
    """
    out, warnings = [], []
    if "" in aliases and argv and not argv[0].startswith("-"):
        argv = [aliases[""], *argv]
        warnings.append(f"a positional argument is deprecated; use {aliases['']}")
    for arg in argv:
        flag, eq, value = arg.partition("=")
        for old, new in aliases.items():
            group = old.endswith(".")
            if old and (flag == old or (group and flag.startswith(old))):
                flag = new + flag[len(old) :]
                star = "*" if group else ""
                warnings.append(f"{old}{star} is deprecated; use {new}{star}")
                break
        if flag in (kept or {}):
            warnings.append(f"{flag} is deprecated (it goes in the next release); use {kept[flag]}")
        out.append(flag + eq + value)
    return out, list(dict.fromkeys(warnings))


def join_repeated(argv: list[str], flag: str, sep: str) -> list[str]:
    """``argv`` with every ``flag VALUE`` (or ``flag=VALUE``) merged into one, in the first
    one's place, the values joined by ``sep``: ``--env A --env B`` -> ``--env A+B``.
    Unchanged where ``flag`` occurs once or not at all."""
    out, found, slot = [], [], None
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == flag and i + 1 < len(argv):
            value, i = argv[i + 1], i + 2
        elif arg.startswith(flag + "="):
            value, i = arg.partition("=")[2], i + 1
        else:
            out.append(arg)
            i += 1
            continue
        if slot is None:
            slot = len(out)
            out.append(None)
        found.append(value)
    if slot is None:
        return list(argv)
    out[slot : slot + 1] = [flag, sep.join(found)]
    return out
