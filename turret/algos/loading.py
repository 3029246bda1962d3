"""Rebuilding a saved policy from its files alone (``load_policy``), and what a source's
name means (``resolve_source``, ``recorded_source``).

A policy checkpoint (``turret.persist.checkpoint.save_policy``) names its method, model
config and env shapes; the method registry (``turret.algos.policy``) turns them back into
the network. It sits in ``algos``, above the persistence package, because it needs the
registry and, for old checkpoints without a stored morphology, the envs.

A source is a run directory or a zoo name: a zoo entry's folder name (``Hopper-pjl2m-tkl``)
or a plain robot name (``Hopper``), which names that robot's recommended entry. A run
records what each of its sources resolved to (``source_record``: the entry and its
checksum), so that it keeps meaning that policy when a plain name moves on (docs/zoo.md).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from torch import nn

from turret.errors import CheckpointError
from turret.persist.checkpoint import checkpoint_paths, load_checkpoint, read_checkpoint_meta

log = logging.getLogger(__name__)

#: The shipped source policies (``turret zoo``), one folder per entry (docs/zoo.md).
ZOO_DIR = Path(__file__).resolve().parent.parent / "zoo"

#: The plain robot names (``Hopper``): each names its robot's recommended entry, with what
#: it named before (``before``, oldest first, each with its ``tensors_sha256``).
ZOO_NAMES = ZOO_DIR / "names.json"

_noticed: set[str] = set()


def zoo_names() -> dict[str, dict[str, Any]]:
    """``{plain name: {"entry", "before": [{"entry", "tensors_sha256", "until"}, ...]}}``:
    the entry each name names, and those it named before (oldest first, each until a date)."""
    return json.loads(ZOO_NAMES.read_text()) if ZOO_NAMES.is_file() else {}


def zoo_entries() -> list[str]:
    """The zoo's entries (its folders), sorted by name."""
    if not ZOO_DIR.is_dir():
        return []
    return sorted(p.name for p in ZOO_DIR.iterdir() if (p / "model.json").is_file())


def resolve_source(source: str) -> Path:
    """A source's directory: a run directory, a zoo entry, or a plain robot name (its
    recommended entry; a name whose meaning changed logs a one-line notice, once).

    Raises:
        CheckpointError: none of these exists.
    """
    path = Path(source)
    if path.is_dir():
        return path
    if (ZOO_DIR / source / "model.json").is_file():
        return ZOO_DIR / source
    name = zoo_names().get(source)
    if name is not None:
        if name.get("before") and source not in _noticed:
            _noticed.add(source)
            last = name["before"][-1]
            log.warning(
                "zoo name %r is %s since %s; before, it named %s (docs/zoo.md)",
                source, name["entry"], last["until"], last["entry"],
            )  # fmt: skip
        return ZOO_DIR / name["entry"]
    raise CheckpointError(
        f"source {source!r} is neither a run directory nor a zoo policy; pass the run "
        "directory of a `turret train` run or a zoo name: "
        f"{', '.join(zoo_names()) or '(none)'} (`turret zoo --all` lists every entry)."
    )


def source_meta(source: str) -> dict[str, Any]:
    """A source's ``model.json`` metadata (``resolve_source``'s names), without its tensors."""
    return read_checkpoint_meta(resolve_source(source) / "model")


def source_record(source: str) -> dict[str, Any]:
    """What ``source`` resolves to now, as a run records it (``config.json``'s
    ``resolved_sources``): ``{"entry": the zoo entry, or the run directory as given,
    "zoo": whether it is a zoo entry, "tensors_sha256": its model.safetensors' checksum}``."""
    path = resolve_source(source)
    zoo = not Path(source).is_dir()
    sha = read_checkpoint_meta(path / "model").get("tensors_sha256")
    return {"entry": path.name if zoo else source, "zoo": zoo, "tensors_sha256": sha}


def recorded_source(source: str, record: dict[str, Any] | None) -> dict[str, Any]:
    """What ``source`` meant to a saved run, in ``source_record``'s form.

    With the run's ``record``: the zoo entry holding the recorded weights (a run directory:
    as recorded, its checkpoint holds the weights the run uses). Without one (a run saved
    before runs recorded their sources): a plain robot name meant the entry it named first
    (``zoo_names()[source]["before"][0]``), any other name what it names now.

    Raises:
        CheckpointError: no zoo entry holds the weights the run recorded.
    """
    if record is None:
        before = zoo_names().get(source, {}).get("before")
        if not before:
            return source_record(source)
        record = {
            "entry": before[0]["entry"],
            "zoo": True,
            "tensors_sha256": before[0]["tensors_sha256"],
        }
    if not record.get("zoo", True):
        return dict(record)
    sha = record["tensors_sha256"]
    for entry in dict.fromkeys([record["entry"], *zoo_entries()]):
        if (ZOO_DIR / entry / "model.json").is_file() and _zoo_sha(entry) == sha:
            return {"entry": entry, "zoo": True, "tensors_sha256": sha}
    raise CheckpointError(
        f"source {source!r}: this run started from zoo entry {record['entry']!r} (tensors "
        f"sha256 {str(sha)[:12]}...), and no zoo entry holds those weights now; the run cannot "
        "continue from the policy it started from: start it afresh in a new run directory"
    )


def _zoo_sha(entry: str) -> str | None:
    return read_checkpoint_meta(ZOO_DIR / entry / "model").get("tensors_sha256")


def _resolve_policy_stem(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.is_dir():
        return path / "model"
    return checkpoint_paths(path)[1].with_suffix("")


def load_policy(path: str | os.PathLike) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuilds a saved policy from its files alone; returns ``(policy, meta)``.

    Args:
        path: A run directory (its ``model.*``), a checkpoint stem, or either file's path.

    Raises:
        CheckpointError: missing/corrupt files or weights that do not fit the network.
    """
    from turret.algos.policy import EnvInfo, get_method
    from turret.envs.robot_set import RobotSet
    from turret.persist.config import from_dict

    state, meta = load_checkpoint(_resolve_policy_stem(path))
    try:
        spec = get_method(meta["method"])
        model_cfg = from_dict(spec.config_cls, meta["model_config"])
        env = meta["env"]
    except KeyError as e:
        raise CheckpointError(f"checkpoint {path} lacks {e}; it is not a policy checkpoint") from e
    morphology = _morphology(env) if spec.obs_mode == "graph" else None
    robots = RobotSet.from_dict(env["robots"]) if env.get("robots") else None
    info = EnvInfo(
        env["env_id"],
        tuple(env["obs_shape"]),
        int(env["action_dim"]),
        morphology,
        dict(env.get("env_kwargs", {})),
        robots,
    )
    policy = spec.factory(info, model_cfg)
    try:
        policy.load_state_dict(state["policy"], strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"weights in {path} do not fit method {spec.name!r}: {e}") from e
    policy.eval()
    return policy, meta


def _morphology(env: dict[str, Any]) -> Any:
    """The env's morphology: from the JSON if ``Morphology.from_dict`` exists, else the env."""
    from turret.envs.morphology import Morphology

    if env.get("morphology") is not None and hasattr(Morphology, "from_dict"):
        return Morphology.from_dict(env["morphology"])
    from turret.algos.vec_env import make_env

    made = make_env(env["env_id"], env.get("obs_mode", "graph"), env.get("env_kwargs"))
    try:
        return made.unwrapped.morphology
    finally:
        made.close()
