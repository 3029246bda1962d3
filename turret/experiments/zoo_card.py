"""Model cards of the zoo's entries: ``card_markdown(entry)`` renders an entry's ``zoo.json``
as its ``card.md``, which ``turret zoo NAME`` prints.

A card says what the entry is, the command that trained it, its evaluation (mean and std of
the return over 16 mean-action and 16 sampled episodes on its own robot), the robots it
drives and its limits. Every number on a card comes from ``zoo.json``, so a test rewrites
each card and compares (``tests/test_zoo.py``).
"""

from __future__ import annotations

import re
from typing import Any

from turret.algos.loading import zoo_names

_KINDS = {
    "turret": "A TURRET structured policy",
    "ppo": "An MLP policy (PPO on the flat observation), a teacher of the CAT baseline,",
    "nervenet": "A NerveNet policy (message passing, one network per node and edge type)",
    "snowflake": "A Snowflake policy (NerveNet with all but its GRUs frozen at initialisation)",
}

_DECODERS = {
    "global": "the global action decoder (one output per action of its robot)",
    "per_joint": "the per-joint action decoder (each joint's action from its node's "
    "embedding and the graph's s_emb)",
    "per_joint_local": "the per-joint local action decoder (each joint's action from its "
    "node's embedding alone)",
}


def card_markdown(entry: dict[str, Any]) -> str:
    """The model card of ``entry`` (a ``zoo.json``), as Markdown."""
    name = entry["name"]
    lines = [f"# {name}", "", _what(entry), ""]
    lines += _naming(name)
    lines += ["## Training", "", f"    {entry['command']}", ""]
    lines += [_trained(entry), ""]
    lines += ["## Evaluation", "", *_evaluation(entry), ""]
    drives = entry.get("drives")
    lines += ["## Robots it drives", ""]
    lines += [", ".join(drives) + "." if drives else "Not checked yet.", ""]
    lines += ["## Limits", "", *[f"- {limit}" for limit in limits(entry)], ""]
    return "\n".join(lines)


def _what(entry: dict[str, Any]) -> str:
    method = entry["method"]
    robots = entry.get("robots")
    what = f"the robots {', '.join(robots)} at once" if robots else entry["env"]
    text = f"{_KINDS.get(method, f'A `{method}` policy')} for {what}, trained "
    text += f"{entry['steps']:,} steps"
    if method == "turret":
        decoder = entry.get("action_decoder") or "global"
        text += f": the `{entry['preset']}` network with {_DECODERS[decoder]}"
    return text + "."


def _naming(name: str) -> list[str]:
    lines = []
    for plain, alias in zoo_names().items():
        if alias["entry"] == name:
            lines += [f"The recommended {plain} source: `{plain}` names it.", ""]
        for before in alias.get("before", []):
            if before["entry"] == name:
                text = f"Named `{plain}` until {before['until']}; `{plain}` now names "
                lines += [text + f"{alias['entry']}.", ""]
    return lines


def _trained(entry: dict[str, Any]) -> str:
    code = entry.get("code_version") or {}
    commit = code.get("git_commit")
    text = f"Trained at commit {commit[:7]}" if commit else "Trained at an unrecorded commit"
    if code.get("git_dirty"):
        text += " with uncommitted changes"
    libraries = code.get("libraries") or {}
    if libraries:
        text += " (" + ", ".join(f"{k} {v}" for k, v in libraries.items()) + ")"
    return (
        f"{text}. Its training return at the end (the mean over the last tenth of its "
        f"steps, `metrics.csv`): {entry['final_return']:.1f}."
    )


#: The two rows of an evaluation: ``zoo.json``'s key and the card's label.
_MODES = (("deterministic", "mean action"), ("sampled", "sampled"))


def _mode_rows(modes: dict[str, Any], first: str = "") -> list[str]:
    """One table row per mode of ``modes`` (``first``: the cells before the label)."""
    return [
        f"| {first}{label} | {r['mean']:.1f} ± {r['std']:.1f} | {min(r['returns']):.1f} | "
        f"{max(r['returns']):.1f} | {r['mean_length']:.0f} |"
        for mode, label in _MODES
        for r in (modes[mode],)
    ]


def _evaluation(entry: dict[str, Any]) -> list[str]:
    """The card's evaluation: a row per mode, for a robot set's policy per robot too."""
    ev = entry.get("eval")
    if not ev:
        return [
            f"Not evaluated yet: `python -m turret.experiments.zoo --evaluate {entry['name']}`."
        ]
    code = ev.get("code_version") or {}
    commit = (code.get("git_commit") or "unrecorded")[:7]
    commit += " with uncommitted changes" if code.get("git_dirty") else ""
    robots = ev.get("robots")
    where = "per robot of the set and row" if robots else f"on {entry['env']} per row"
    lines = [
        f"{ev['episodes']} whole episodes {where}, env seeds from "
        f"{ev['seed']}, of `model.safetensors` with sha256 {ev['tensors_sha256'][:12]}...: "
        f"`{ev['command']}` ({ev['date']}, commit {commit}):",
        "",
    ]
    if robots:
        lines += ["| robot | actions | return, mean ± std | min | max | mean length |"]
        lines += ["|---|---|---:|---:|---:|---:|"]
        lines += [
            row for robot, modes in robots.items() for row in _mode_rows(modes, f"{robot} | ")
        ]
        same = f"`turret eval --run {entry['name']} --env ROBOT --episodes {ev['episodes']}`"
        return [*lines, "", f"A mean-action row is also {same}."]
    lines += [
        "| actions | return, mean ± std | min | max | mean length |",
        "|---|---:|---:|---:|---:|",
    ]
    lines += _mode_rows(ev)
    same = f"`turret eval --run {entry['name']} --episodes {ev['episodes']}`"
    return [*lines, "", f"The mean-action row is also {same}."]


def limits(entry: dict[str, Any]) -> list[str]:
    """What a user of ``entry`` should know before relying on it: its own notes
    (``zoo.json``'s ``notes``), then what follows from its method, network and record."""
    out = list(entry.get("notes", []))
    method, decoder = entry["method"], entry.get("action_decoder") or "global"
    if method == "turret" and decoder == "global":
        out.append(
            f"Acts only on robots with as many actions as {entry['env']} (the global "
            "decoder has one output per action); as a transfer source it mixes into targets "
            "with the global decoder (`--model.action-decoder global`)."
        )
    elif method == "turret":
        out.append(
            f"Acts on any robot's graph (`turret eval --run {entry['name']} --env ROBOT`); how "
            "far it walks there is another matter (docs/baselines.md, zero-shot tables)."
        )
    elif method == "ppo":
        out.append(
            f"Acts on {entry['env']}'s flat observation only: a teacher for "
            "`turret transfer --method cat`, not a TURRET source."
        )
    else:
        out.append(
            f"A source for fine-tuning its own method (`turret train --method {method} "
            f"--init-from {entry['name']}`), not a TURRET source."
        )
    seed = re.search(r"--seed (\S+)", entry["command"])
    out.append(
        f"One training run (seed {seed.group(1) if seed else '?'}): another seed of the same command can score far "
        "from these numbers."
    )
    if (entry.get("code_version") or {}).get("git_dirty"):
        out.append(
            "Trained from a working tree with uncommitted changes, so the commit alone does "
            "not pin the code that trained it: the command reproduces the recipe, not these "
            "weights."
        )
    ev = entry.get("eval") or {}
    cpu = (ev.get("code_version") or {}).get("cpu") or {}
    if cpu:
        out.append(
            f"Evaluated on {cpu.get('model')} ({cpu.get('torch_capability')}); another CPU or "
            "library version can move single episodes (docs/zoo.md)."
        )
    return out
