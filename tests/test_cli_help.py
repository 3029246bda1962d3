"""`turret SUBCOMMAND --help`: every option's help is its field docstring, without stray breaks."""

from __future__ import annotations

import dataclasses
import typing

import docstring_parser
import pytest
import tyro

from turret.cli import COMMANDS, main


def _field_docstrings(cls: type) -> dict[str, str]:
    """Field docstrings of ``cls`` and of the dataclasses nested in it, by dotted name."""
    docs = {p.arg_name: p.description for p in docstring_parser.parse_from_object(cls).params}
    out = {}
    for name, hint in typing.get_type_hints(cls, include_extras=True).items():
        if typing.get_origin(hint) is typing.Annotated and tyro.conf.Suppress in hint.__metadata__:
            continue  # not an option (e.g. CATConfig.sources, which --source fills)
        if name in docs:
            out[name] = docs[name]
        for tp in (hint, *typing.get_args(hint)):
            if isinstance(tp, type) and dataclasses.is_dataclass(tp):
                out |= {f"{name}.{k}": v for k, v in _field_docstrings(tp).items()}
    return out


WITH_OPTIONS = sorted(name for name, (cls, _) in COMMANDS.items() if dataclasses.fields(cls))


@pytest.mark.parametrize("name", WITH_OPTIONS)
def test_every_option_help_is_a_one_line_docstring_that_help_shows(name, monkeypatch, capsys):
    # tyro (1.0.x) removes single line breaks *before* dedenting a field docstring, so each
    # indented continuation line keeps its break, and --help shows a ragged break wherever the
    # first line ends short of the help column (session 3-6 notes). One-line docstrings avoid it.
    docs = _field_docstrings(COMMANDS[name][0])
    assert docs, "found no field docstrings to check"
    multi_line = [field for field, doc in docs.items() if "\n" in doc]
    assert not multi_line, f"write these field docstrings on one line: {multi_line}"

    # The docstring is the help text: each one appears in --help, on a terminal wide enough
    # that the first 40 characters of any help are not wrapped.
    monkeypatch.setenv("COLUMNS", "1000")
    with pytest.raises(SystemExit) as stop:
        main([name, "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    missing = [field for field, doc in docs.items() if doc[:40] not in out]
    assert not missing, f"docstrings not shown by --help: {missing}"
