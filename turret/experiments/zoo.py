"""The zoo: small trained source policies shipped inside the package (``turret/zoo``).

Each entry is a folder holding ``model.safetensors`` + ``model.json`` (the policy, its
normaliser and config, as every run writes them), ``metrics.csv`` (its learning curve),
``zoo.json`` (how it was trained, its evaluation, the robots it drives) and ``card.md``
(its model card, written from ``zoo.json`` by ``turret.experiments.zoo_card``). An entry's
folder name describes it (``Hopper-pjl2m-tkl``); the plain robot names (``Hopper``) name
each robot's recommended entry (``turret/zoo/names.json``, docs/zoo.md). Transfer takes
either: ``turret transfer --source Centipede-6 ...``.

Add or refresh an entry from a finished (or partly trained) run directory, evaluate it
and write its card; re-evaluate entries; rewrite every card from its ``zoo.json``:

    python -m turret.experiments.zoo RUN_DIR NAME
    python -m turret.experiments.zoo --evaluate NAME [NAME ...]
    python -m turret.experiments.zoo --cards
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import shutil
from pathlib import Path
from typing import Any

from turret.algos.loading import ZOO_DIR, source_meta, zoo_names
from turret.analysis.metrics import final_return, read_curve
from turret.errors import CheckpointError, ConfigError
from turret.persist.config import PPOConfig, field_defaults

_FILES = ("model.safetensors", "model.json", "metrics.csv")

#: Episodes of each evaluation (one per env) and the first env's seed (``turret eval``'s).
EVAL_EPISODES = 16
EVAL_SEED = 12345


def list_zoo() -> list[dict[str, Any]]:
    """Every entry's ``zoo.json`` (name, env, method, steps, command, evaluation...), by name."""
    if not ZOO_DIR.is_dir():
        return []
    return [
        json.loads((d / "zoo.json").read_text())
        for d in sorted(ZOO_DIR.iterdir())
        if (d / "zoo.json").is_file()
    ]


def recommended() -> dict[str, str]:
    """``{plain robot name: the entry it names}``: the zoo's recommended source per robot."""
    return {name: alias["entry"] for name, alias in zoo_names().items()}


def zoo_entry(name: str) -> dict[str, Any]:
    """The ``zoo.json`` of an entry, by its folder name or a plain robot name.

    Raises:
        ConfigError: no such entry.
    """
    entry = recommended().get(name, name)
    path = ZOO_DIR / entry / "zoo.json"
    if not path.is_file():
        known = ", ".join(recommended())
        raise ConfigError(
            f"no zoo entry {name!r}; the robots' names are {known} (`turret zoo --all` lists "
            "every entry)"
        )
    return json.loads(path.read_text())


def table_lines(every: bool = False) -> list[str]:
    """What ``turret zoo`` prints: each robot's recommended entry with its evaluation, or
    with ``every`` every entry (the ``named`` column: the robot name that names it)."""
    if every:
        header = ("name", "env", "method", "preset", "decoder", "steps", "mean action")
        header, rows, numbers = (*header, "sampled", "named"), _every_rows(), range(5, 8)
    else:
        header = ("name", "entry", "steps", "mean action", "sampled", "drives")
        rows, numbers = _recommended_rows(), range(2, 6)
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header))]
    lines = [
        "  ".join(c.rjust(w) if i in numbers else c.ljust(w) for i, (c, w) in enumerate(cells))
        for cells in (zip(row, widths, strict=True) for row in (header, *rows))
    ]
    lines = [line.rstrip() for line in lines]
    lines.append(f"return: mean ± std of {EVAL_EPISODES} episodes on its own robot")
    if not every:
        more = len(list_zoo()) - len(rows)
        lines.append(f"{more} more (older sources, the baselines'): turret zoo --all")
    return [*lines, "a model card: turret zoo NAME"]


def _every_rows() -> list[tuple[str, ...]]:
    named = {entry: plain for plain, entry in recommended().items()}
    rows = []
    for e in list_zoo():
        decoder = e.get("action_decoder") or ("global" if e.get("preset") else "-")
        network = (e["method"], e.get("preset") or "-", decoder)
        returns = (_returns(e, "deterministic"), _returns(e, "sampled"))
        rows.append((e["name"], e["env"], *network, f"{e['steps']:,}", *returns))
        rows[-1] += (named.get(e["name"], ""),)
    return rows


def _recommended_rows() -> list[tuple[str, ...]]:
    rows = []
    for plain in recommended():
        e = zoo_entry(plain)
        returns = (_returns(e, "deterministic"), _returns(e, "sampled"))
        drives = len(e.get("drives") or [])
        drives_text = f"{drives} robots" if drives > 1 else "its own"
        rows.append((plain, e["name"], f"{e['steps'] / 1e6:.1f}M", *returns, drives_text))
    return rows


def _returns(entry: dict[str, Any], mode: str) -> str:
    ev = entry.get("eval")
    if ev and "robots" in ev:  # a robot set's policy: one row per robot on its card
        return "per robot"
    return f"{ev[mode]['mean']:.1f} ± {ev[mode]['std']:.1f}" if ev else "-"


def ppo_flags(ppo: dict[str, Any]) -> str:
    """The ``--ppo.*`` flags of a saved run's PPO settings that differ from today's defaults
    (PPOConfig's field order), each with a leading space; a key the config lacks is its
    default."""
    flags = ""
    for name, default in field_defaults(PPOConfig).items():
        value = ppo.get(name, default)
        if value == default:
            continue
        dashed = name.replace("_", "-")
        if isinstance(value, bool):  # tyro's pair: --ppo.norm-obs / --ppo.no-norm-obs
            flags += f" --ppo.{'' if value else 'no-'}{dashed}"
        else:
            flags += f" --ppo.{dashed} {value}"
    return flags


def network_config(meta: dict[str, Any]) -> dict[str, Any] | None:
    """The saved structured-network config of a policy's ``model.json`` (a transfer run's
    target network), or None for a policy that is not a structured one."""
    if meta.get("method") not in ("turret", "turret-transfer"):
        return None
    model = meta.get("model_config") or {}
    return (model.get("target") or {}) if meta["method"] == "turret-transfer" else model


def source_network_config(source: str) -> dict[str, Any] | None:
    """``network_config`` of a source given as a zoo name or run directory."""
    return network_config(source_meta(source))


def network_preset(meta: dict[str, Any]) -> str | None:
    """The structured-network preset a policy was trained with (None: not a structured one).

    A checkpoint written before presets existed has no ``preset`` key and was ``paper``.
    """
    model = network_config(meta)
    return None if model is None else model.get("preset", "paper")


def network_decoder(meta: dict[str, Any]) -> str | None:
    """The action decoder a structured policy was trained with (None: not a structured
    one); a checkpoint written before the per-joint decoder existed has the global one."""
    model = network_config(meta)
    return None if model is None else model.get("action_decoder", "global")


def export_run(run_dir: str | Path, name: str) -> Path:
    """Copies a run's policy and learning curve into the zoo as ``name`` (its ``zoo.json``
    without evaluation: ``evaluate_entry`` adds it)."""
    run_dir = Path(run_dir)
    missing = [f for f in _FILES if not (run_dir / f).is_file()]
    if missing:
        raise CheckpointError(f"{run_dir} lacks {missing}; is it a turret run directory?")
    meta = json.loads((run_dir / "model.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    dest = ZOO_DIR / name
    dest.mkdir(parents=True, exist_ok=True)
    for f in _FILES[:2]:
        shutil.copy2(run_dir / f, dest / f)
    # The curve stops where the policy was saved (a run killed between checkpoints has
    # logged a few updates more than its model holds).
    model_step = meta.get("global_step")
    with (
        (run_dir / "metrics.csv").open(newline="") as src,
        (dest / "metrics.csv").open("w", newline="") as out,
    ):
        rows = csv.DictReader(src)
        writer = csv.DictWriter(out, fieldnames=rows.fieldnames)
        writer.writeheader()
        writer.writerows(
            r for r in rows if model_step is None or int(r["global_step"]) <= model_step
        )
    steps, returns = read_curve(dest)
    run = config.get("run", config)
    preset = network_preset(meta)
    decoder = network_decoder(meta)
    flags = f" --env-kwargs '{run['env_kwargs']}'" if run.get("env_kwargs") else ""
    flags += ppo_flags(run.get("ppo") or {}) + (f" --model.preset {preset}" if preset else "")
    flags += f" --model.action-decoder {decoder}" if decoder and decoder != "global" else ""
    entry = {
        "name": name,
        "env": meta["env"]["env_id"],
        **({"robots": meta["env"]["robots"]["names"]} if meta["env"].get("robots") else {}),
        "method": meta["method"],
        "preset": preset,
        "action_decoder": decoder,
        "steps": int(model_step if model_step is not None else (steps[-1] if len(steps) else 0)),
        "planned_steps": int(run.get("total_timesteps", 0)),
        "final_return": round(final_return(steps, returns), 1),
        "command": (
            f"turret train --env {run.get('env')} --method {run.get('method')} "
            f"--total-timesteps {run.get('total_timesteps')} --seed {run.get('seed')} "
            f"--num-envs {run.get('num_envs')}{flags}"
        ),
        "code_version": meta.get("code_version"),
    }
    (dest / "zoo.json").write_text(json.dumps(entry, indent=2) + "\n")
    return dest


def evaluate_entry(name: str, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED) -> dict:
    """The evaluation a card shows: ``episodes`` whole episodes of the entry on its own
    robot with the mean action (``deterministic``) and ``episodes`` more sampling actions
    (``sampled``, torch seeded with ``seed``), the envs seeded from ``seed`` (env ``i``:
    ``seed + i``); one torch thread, so that the numbers repeat bit for bit on a CPU.

    Returns:
        ``{"episodes", "seed", "tensors_sha256", "deterministic": {"mean", "std", "returns",
        "mean_length"}, "sampled": {...}, "command", "date", "code_version"}``.
    """
    import numpy as np
    import torch

    from turret.algos.evaluate import evaluate_episodes
    from turret.algos.loading import load_policy
    from turret.persist.provenance import code_version

    policy, meta = load_policy(ZOO_DIR / name)
    env = meta["env"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out: dict[str, Any] = {"episodes": episodes, "seed": seed}
    out["tensors_sha256"] = meta.get("tensors_sha256")

    def both_modes(acting: Any, env_id: str) -> dict[str, Any]:
        modes = {}
        for mode in ("deterministic", "sampled"):
            torch.manual_seed(seed)
            result = evaluate_episodes(
                acting, env_id, env["obs_mode"], episodes, seed, mode == "deterministic",
                env.get("env_kwargs") or {},
            )  # fmt: skip
            returns = [round(float(r), 2) for r in result["return"]]
            modes[mode] = {
                "mean": round(float(np.mean(returns)), 1),
                "std": round(float(np.std(returns)), 1),
                "returns": returns,
                "mean_length": round(float(np.mean(result["length"])), 1),
            }
        return modes

    try:
        robots = getattr(policy, "robots", None)
        if robots is not None:  # a policy of several robots: each with its own plain policy
            out["robots"] = {
                robot: both_modes(policy.for_morphology(m), robot)
                for robot, m in zip(robots.names, robots.morphologies, strict=True)
            }
        else:
            out.update(both_modes(policy, env["env_id"]))
    finally:
        torch.set_num_threads(threads)
    out["command"] = f"python -m turret.experiments.zoo --evaluate {name}"
    out["date"] = datetime.date.today().isoformat()
    out["code_version"] = code_version()
    return out


def robots_driven(name: str) -> list[str]:
    """The built-in robots the entry acts on with its own weights: its own, and every other
    robot its method rebinds it to (``for_morphology``: a per-joint TURRET policy on any
    graph, a NerveNet on robots of the node and edge types it knows)."""
    import warnings

    from turret.algos.loading import load_policy
    from turret.algos.vec_env import make_env
    from turret.envs.registry import list_robots

    policy, meta = load_policy(ZOO_DIR / name)
    own = (meta["env"].get("robots") or {}).get("names") or [meta["env"]["env_id"]]
    drives = list(own)
    if not hasattr(policy, "for_morphology"):
        return drives
    features = (meta["env"].get("env_kwargs") or {}).get("features")
    kwargs = {} if features is None else {"features": features}  # the set it reads
    for robot, _ in list_robots():
        if robot in own:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = make_env(robot, "graph", kwargs)
        try:
            policy.for_morphology(env.unwrapped.morphology)
            drives.append(robot)
        except ConfigError:
            pass
        finally:
            env.close()
    return drives


def refresh_entry(name: str) -> Path:
    """Evaluates ``name``, finds the robots it drives, stores both in its ``zoo.json`` and
    writes its ``card.md``; returns the card's path."""
    path = ZOO_DIR / name / "zoo.json"
    entry = json.loads(path.read_text())
    entry["eval"] = evaluate_entry(name)
    entry["drives"] = robots_driven(name)
    path.write_text(json.dumps(entry, indent=2) + "\n")
    return write_card(name)


def write_card(name: str) -> Path:
    """Writes the entry's ``card.md`` from its ``zoo.json``; returns its path."""
    from turret.experiments.zoo_card import card_markdown

    card = ZOO_DIR / name / "card.md"
    card.write_text(card_markdown(zoo_entry(name)))
    return card


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m turret.experiments.zoo")
    parser.add_argument("run_and_name", nargs="*", help="RUN_DIR NAME: export a run as NAME")
    parser.add_argument("--evaluate", nargs="+", metavar="NAME", help="re-evaluate entries")
    parser.add_argument("--cards", action="store_true", help="rewrite every card.md")
    args = parser.parse_args(argv)
    if args.run_and_name:
        if len(args.run_and_name) != 2:
            parser.error("export takes RUN_DIR NAME")
        run_dir, name = args.run_and_name
        export_run(run_dir, name)
        print(refresh_entry(name))
    for name in args.evaluate or []:
        print(refresh_entry(name))
    if args.cards:
        for entry in list_zoo():
            print(write_card(entry["name"]))


if __name__ == "__main__":
    main()
