"""Checkpoints as ``NAME.safetensors`` (every tensor) + ``NAME.json`` (everything else). No pickle.

A checkpoint is a nested state (dicts, lists, numbers, strings, tensors, numpy arrays):
tensors and arrays go to the safetensors file under dotted keys, the rest goes to the JSON
file with ``{"__tensor__": key}`` markers, so optimizer states, RNG states and env states
round-trip exactly. The JSON also records the safetensors file's size and SHA-256; a
missing, truncated or corrupted pair raises ``CheckpointError`` on load. Both files are
written to a temporary name, synced and renamed into place (``os.replace``), so a crash
never leaves a half-written file under the final name.

``save_policy`` writes the same format for a policy alone; the JSON carries the method
name, the model config and the env's shapes, so ``turret.algos.loading.load_policy(path)``
rebuilds the network with nothing else (as brax's ``checkpoint.load_policy``). This module
is persistence only: it imports nothing of ``turret`` but ``errors`` and ``persist``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.torch
import torch
from torch import nn

from turret.errors import CheckpointError

FORMAT = "turret-checkpoint-v1"


# --------------------------------------------------------------------------- encoding


def encode_state(state: Any) -> tuple[dict[str, torch.Tensor], Any]:
    """Splits a nested state into ``(tensors, json_tree)``."""
    tensors: dict[str, torch.Tensor] = {}

    def enc(obj: Any, key: str) -> Any:
        if isinstance(obj, torch.Tensor):
            tensors[key] = obj.detach().cpu().contiguous().clone()
            return {"__tensor__": key}
        if isinstance(obj, np.ndarray):
            tensors[key] = torch.from_numpy(np.ascontiguousarray(obj).copy())
            return {"__ndarray__": key}
        if isinstance(obj, dict):
            items = {str(k): enc(v, f"{key}.{k}" if key else str(k)) for k, v in obj.items()}
            if all(isinstance(k, str) and not k.startswith("__") for k in obj):
                return items
            return {"__intdict__" if all(isinstance(k, int) for k in obj) else "__dict__": items}
        if isinstance(obj, (list, tuple)):
            return [enc(v, f"{key}.{i}") for i, v in enumerate(obj)]
        if isinstance(obj, (np.generic,)):
            obj = obj.item()
        if isinstance(obj, float) and not math.isfinite(obj):
            return {"__float__": repr(obj)}
        if obj is None or isinstance(obj, (bool, int, float, str)):
            return obj
        raise TypeError(f"cannot store {type(obj).__name__} at {key!r} in a checkpoint")

    return tensors, enc(state, "")


def decode_state(tensors: dict[str, torch.Tensor], tree: Any) -> Any:
    """Inverse of ``encode_state``."""

    def dec(obj: Any) -> Any:
        if isinstance(obj, dict):
            if "__tensor__" in obj:
                return tensors[obj["__tensor__"]]
            if "__ndarray__" in obj:
                return tensors[obj["__ndarray__"]].numpy()
            if "__float__" in obj:
                return float(obj["__float__"])
            if "__intdict__" in obj:
                return {int(k): dec(v) for k, v in obj["__intdict__"].items()}
            if "__dict__" in obj:
                return {k: dec(v) for k, v in obj["__dict__"].items()}
            return {k: dec(v) for k, v in obj.items()}
        if isinstance(obj, list):
            return [dec(v) for v in obj]
        return obj

    try:
        return dec(tree)
    except KeyError as e:
        raise CheckpointError(
            f"checkpoint JSON refers to tensor {e} that the safetensors file lacks"
        ) from e


# --------------------------------------------------------------------------- files


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` via a synced temporary file and ``os.replace``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, allow_nan=False) + "\n").encode())


def checkpoint_paths(stem: str | os.PathLike) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` for a stem, or for either file's path."""
    stem = Path(stem)
    if stem.suffix in (".json", ".safetensors"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + ".safetensors"), stem.with_name(stem.name + ".json")


def save_checkpoint(stem: str | os.PathLike, state: Any, meta: dict[str, Any]) -> Path:
    """Writes ``state`` and ``meta`` as ``stem.safetensors`` + ``stem.json``; returns the JSON path.

    The tensors file is replaced first; the JSON (with its SHA-256) last, so a reader sees
    either the old pair, or a new tensors file that fails the old JSON's hash check.
    """
    tensor_path, json_path = checkpoint_paths(stem)
    tensors, tree = encode_state(state)
    blob = safetensors.torch.save(tensors)
    atomic_write_bytes(tensor_path, blob)
    header = {
        "format": FORMAT,
        **meta,
        "tensors_file": tensor_path.name,
        "tensors_bytes": len(blob),
        "tensors_sha256": hashlib.sha256(blob).hexdigest(),
        "state": tree,
    }
    atomic_write_json(json_path, header)
    return json_path


def read_checkpoint_meta(stem: str | os.PathLike) -> dict[str, Any]:
    """The JSON half of a checkpoint, validated as far as it goes without the tensors."""
    _, json_path = checkpoint_paths(stem)
    if not json_path.is_file():
        raise CheckpointError(f"no checkpoint at {json_path} (file missing)")
    try:
        meta = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"{json_path} is not valid JSON ({e}); the checkpoint is truncated or corrupt"
        ) from e
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{json_path} is not a turret checkpoint (format != {FORMAT!r})")
    return meta


def load_checkpoint(stem: str | os.PathLike) -> tuple[Any, dict[str, Any]]:
    """Reads and verifies a checkpoint; returns ``(state, meta)``.

    Raises:
        CheckpointError: a file is missing, truncated, corrupt or the pair does not match.
    """
    tensor_path, json_path = checkpoint_paths(stem)
    meta = read_checkpoint_meta(stem)
    if not tensor_path.is_file():
        raise CheckpointError(f"checkpoint {json_path} has no tensors file {tensor_path}")
    blob = tensor_path.read_bytes()
    if len(blob) != meta.get("tensors_bytes") or hashlib.sha256(blob).hexdigest() != meta.get(
        "tensors_sha256"
    ):
        raise CheckpointError(
            f"{tensor_path} is truncated or corrupt ({len(blob)} bytes, expected "
            f"{meta.get('tensors_bytes')}, or its SHA-256 differs from {json_path.name}); "
            "restore it or resume from an earlier checkpoint"
        )
    try:
        tensors = safetensors.torch.load(blob)
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{tensor_path} cannot be read as safetensors: {e}") from e
    state = decode_state(tensors, meta.pop("state"))
    return state, meta


# --------------------------------------------------------------------------- policies


def save_policy(stem: str | os.PathLike, policy: nn.Module, meta: dict[str, Any]) -> Path:
    """Saves a policy's ``state_dict`` with ``meta`` (see ``policy_meta``)."""
    return save_checkpoint(stem, {"policy": policy.state_dict()}, {"kind": "policy", **meta})


def policy_meta(method: str, model_config: Any, env_info: Any, obs_mode: str) -> dict[str, Any]:
    """What ``load_policy`` needs to rebuild a policy, plus the code version."""
    from turret.persist.config import to_dict
    from turret.persist.provenance import code_version

    morphology = env_info.morphology
    return {
        "method": method,
        "model_config": to_dict(model_config),
        "env": {
            "env_id": env_info.env_id,
            "env_kwargs": dict(getattr(env_info, "env_kwargs", {})),
            "obs_mode": obs_mode,
            "obs_shape": list(env_info.obs_shape),
            "action_dim": env_info.action_dim,
            "morphology": None if morphology is None else morphology.to_dict(),
            **(
                {}
                if getattr(env_info, "robots", None) is None
                else {"robots": env_info.robots.to_dict()}
            ),
        },
        "code_version": code_version(),
    }
