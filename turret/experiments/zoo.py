"""The zoo: small trained source policies shipped inside the package (``turret/zoo``).

Each entry is a folder named after its robot holding ``model.safetensors`` + ``model.json``
(the policy, its normaliser and config, as every run writes them), ``metrics.csv`` (its
learning curve) and ``zoo.json`` (how it was trained and where it got). Transfer takes
an entry by name: ``turret transfer --source Centipede-4 ...``.

Refresh an entry from a finished (or partly trained) run directory:

    python -m turret.experiments.zoo RUN_DIR NAME
"""

from __future__ import annotations

import csv
import json
import shutil
import sys
from pathlib import Path
from typing import Any

from turret.algos.loading import ZOO_DIR, source_meta
from turret.analysis.metrics import final_return, read_curve
from turret.errors import CheckpointError
from turret.persist.config import PPOConfig, field_defaults

_FILES = ("model.safetensors", "model.json", "metrics.csv")


def list_zoo() -> list[dict[str, Any]]:
    """One dict per shipped policy (name, env, method, steps, final return, command)."""
    if not ZOO_DIR.is_dir():
        return []
    return [
        json.loads((d / "zoo.json").read_text())
        for d in sorted(ZOO_DIR.iterdir())
        if (d / "zoo.json").is_file()
    ]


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
    """Copies a run's policy and learning curve into the zoo as ``name``."""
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
    flags = ppo_flags(run.get("ppo") or {}) + (f" --model.preset {preset}" if preset else "")
    flags += f" --model.action-decoder {decoder}" if decoder and decoder != "global" else ""
    entry = {
        "name": name,
        "env": meta["env"]["env_id"],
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


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m turret.experiments.zoo RUN_DIR NAME")
    print(export_run(sys.argv[1], sys.argv[2]))
