"""`turret --help`, `--version` and each command's `--help`: the options are the config
fields, each once, with a help that fits a screen; deprecated spellings still work."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

import turret
from turret.cli import COMMANDS, main
from turret.cli.options import field_help, help_text, rewrite

METHODS = ("mlp", "turret", "nervenet", "snowflake", "swat")


def _help(capsys, monkeypatch, *argv: str, columns: int = 100) -> str:
    monkeypatch.setenv("COLUMNS", str(columns))
    with pytest.raises(SystemExit) as stop:
        main([*argv, "--help"])
    assert stop.value.code == 0
    return capsys.readouterr().out


def _options(text: str) -> dict[str, str]:
    """``{option column: help}`` of a one-column ``--help`` (boxed or plain text)."""
    out: dict[str, str] = {}
    current = None
    for line in text.splitlines():
        raw = (line[1:] if line.startswith("│") else line).rstrip("│ ")
        if re.match(r"^ {1,2}--?[a-z]", raw):
            current, _, rest = raw.strip().partition("  ")
            out[current] = rest.strip()
        elif current and raw.startswith("    ") and raw.strip():
            out[current] += " " + raw.strip()
        else:
            current = None
    tyro_default = r"\s*\((default: (?:(?!\(default: ).)*|required)\)$"  # the last one
    return {k: re.sub(tyro_default, "", v).strip() for k, v in out.items()}


def _flags(option: str) -> set[str]:
    return set(re.findall(r"--[a-z][\w.-]*", option))


def _command_lines() -> list[list[str]]:
    lines = [[name] for name in COMMANDS if name != "train"]
    return lines + [["train", "--method", m] for m in METHODS]


@pytest.mark.parametrize("argv", _command_lines(), ids=" ".join)
def test_every_option_help_is_short_and_shown(argv, capsys, monkeypatch):
    options = _options(_help(capsys, monkeypatch, *argv))
    assert len(options) > 1 or argv == ["zoo"], "found no options"
    long = {o: len(h.split()) for o, h in options.items() if len(h.split()) > 60}
    assert not long, f"help over 60 words (move the evidence to a second paragraph): {long}"
    missing = [o for o, h in options.items() if not h]
    assert not missing, f"options without help: {missing}"


def test_a_docstring_wraps_as_one_paragraph_and_its_second_paragraph_stays_out():
    doc = """First line that
        goes on ``here``.

        Evidence for the code's reader."""
    assert help_text(doc) == "First line that goes on `here`."
    from turret.persist.config import PPOConfig

    # a real field whose docstring has two paragraphs: --help shows the first one
    assert field_help(PPOConfig)["target_kl"].endswith("counts the epochs run.")


def _expected(cls: type, prefix: str = "", renames: dict | None = None) -> list[str]:
    """The flag of every field of config class ``cls`` and its nested config classes."""
    out = []
    for f in dataclasses.fields(cls):
        name = (renames or {}).get(f.name, f.name)
        if name is None:
            continue
        value = f.default_factory() if f.default_factory is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(value):
            out += _expected(type(value), f"{prefix}{name}.")
        else:
            out.append(f"--{prefix}{name}".replace("_", "-"))
    return out


def _groups(method: str) -> list[str]:
    from turret.algos.policy import get_method
    from turret.persist.config import RunConfig

    group = {"mlp": "mlp", "turret": "model", "snowflake": "nervenet"}.get(method, method)
    network = get_method(method).config_cls
    return _expected(RunConfig, renames={"run_dir": "out"}) + _expected(network, f"{group}.")


def _transfer_flags() -> list[str]:
    from turret.persist.config import RunConfig
    from turret.transfer.cat import CATConfig
    from turret.transfer.config import TransferConfig

    transfer = _expected(TransferConfig, renames={"sources": "source", "target": "model"})
    cat = _expected(CATConfig, "cat.", renames={"sources": None})  # --source fills it
    return _expected(RunConfig, renames={"run_dir": "out"}) + transfer + cat


@pytest.mark.parametrize("argv", [*(["train", "--method", m] for m in METHODS), ["transfer"]])
def test_every_config_field_is_exactly_one_option(argv, capsys, monkeypatch):
    options = _options(_help(capsys, monkeypatch, *argv))
    expected = _transfer_flags() if argv == ["transfer"] else _groups(argv[-1])
    counts = {flag: sum(flag in _flags(o) for o in options) for flag in expected}
    assert {f: n for f, n in counts.items() if n != 1} == {}
    assert len(options) == len(expected) + 1  # and nothing else but --help


def test_train_help_shows_the_chosen_methods_network_only(capsys, monkeypatch):
    groups = {"mlp": "--mlp.", "turret": "--model.", "nervenet": "--nervenet.", "swat": "--swat."}
    for method, mine in groups.items():
        flags = set().union(
            *map(_flags, _options(_help(capsys, monkeypatch, "train", "--method", method)))
        )
        assert any(f.startswith(mine) for f in flags), method
        others = [g for g in groups.values() if g != mine]
        assert not [f for f in flags if f.startswith(tuple(others))], method
    default = _help(capsys, monkeypatch, "train")
    assert "--mlp.hidden-sizes" in default and "--model.hidden" not in default


def test_an_options_help_is_its_fields_docstring(capsys, monkeypatch):
    from turret.nn.config import StructuredConfig
    from turret.persist.config import PPOConfig

    by_flag = {
        f: h
        for o, h in _options(_help(capsys, monkeypatch, "train", "--method", "turret")).items()
        for f in _flags(o)
    }
    for cls, group in ((StructuredConfig, "model"), (PPOConfig, "ppo")):
        for name, text in field_help(cls).items():
            assert by_flag[f"--{group}.{name}".replace("_", "-")] == text


def test_deprecated_spellings_rewrite_to_the_new_options():
    argv, warnings = rewrite(
        ["--run-dir=a", "--snowflake.frozen", "--seed", "--run-dir"],
        {"--run-dir": "--out", "--snowflake.": "--nervenet."},
    )
    # values are never rewritten, flags with "=" are; one warning per spelling
    assert argv == ["--out=a", "--nervenet.frozen", "--seed", "--out"]
    assert warnings == [
        "--run-dir is deprecated; use --out",
        "--snowflake.* is deprecated; use --nervenet.*",
    ]
    argv, warnings = rewrite(["runs/grid", "--out", "r"], {"": "--run"})
    assert argv == ["--run", "runs/grid", "--out", "r"] and len(warnings) == 1
    assert rewrite(["--own-robot-kl", "0"], {}, {"--own-robot-kl": "--ppo.adaptive-kl"}) == (
        ["--own-robot-kl", "0"],
        ["--own-robot-kl is deprecated (it goes in the next release); use --ppo.adaptive-kl"],
    )


@pytest.mark.parametrize(
    "argv, attribute, value",
    [
        (["train", "--run-dir", "r"], "out", Path("r")),
        (["train", "--method", "snowflake", "--snowflake.propagation-steps", "2"], "nervenet.propagation_steps", 2),
        (["transfer", "--env", "Hopper", "--run-dir", "r"], "out", Path("r")),
        (["transfer", "--env", "Hopper", "--own-robot-kl", "0.02"], "own_robot_kl", 0.02),
        (["transfer", "--env", "Hopper", "--new-robot-std-scale", "0.5"], "new_robot_std_scale", 0.5),
        (["untrained", "--env", "Hopper", "--run-dir", "r"], "out", Path("r")),
        (["demo", "--out-dir", "d"], "out", Path("d")),
        (["curves", "--group", "A=a"], "run", ("A=a",)),
        (["report", "runs/grid"], "run", Path("runs/grid")),
    ],
)  # fmt: skip
def test_a_deprecated_option_reaches_the_new_one_and_warns(argv, attribute, value, capsys):
    from turret.cli import _parse

    parsed, _ = _parse(argv[0], argv[1:])
    for part in attribute.split("."):
        parsed = getattr(parsed, part)
    assert parsed == value
    assert "deprecated" in capsys.readouterr().err


def test_mlp_and_ppo_are_one_method():
    from turret.algos.policy import get_method

    assert get_method("mlp") is get_method("ppo") and get_method("mlp").name == "ppo"


def test_version_prints_the_package_version(capsys):
    main(["--version"])
    assert capsys.readouterr().out.strip() == f"turret {turret.__version__}"
    assert turret.__version__ == metadata.version("turret")


def test_turret_help_lists_every_command_and_imports_no_torch():
    # `turret --help` reads no network code: torch alone takes seconds to import
    code = "import sys; from turret.cli import main\ntry: main(['--help'])\nexcept SystemExit: pass\nprint('torch' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    lines = out.splitlines()
    assert lines[-1] == "False"
    for name in COMMANDS:
        assert any(line.startswith(f"  {name} ") for line in lines), name


def test_an_unknown_command_is_a_clear_error(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["trian"])
    assert stop.value.code == 2 and "did you mean 'train'?" in capsys.readouterr().err
