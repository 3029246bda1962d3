"""The paper's visual analysis (its Fig. 4): source and target trajectories in one 3-D t-SNE,
and the distance ``D`` between them.

Each policy (the target run and every source) plays one deterministic episode on its own
robot from a fixed seed; each state ``s_t`` it acted in becomes the vector its network
reads the state as (``EMBEDDINGS``: TURRET's ``s_emb``, the GNN baselines' node states
averaged over nodes, the MLP's last hidden layer). All vectors, of every trajectory, go
into one t-SNE to 3 dimensions, ``y = tSNE(e)``; then for a source ``i`` and the target::

    T     = min(T_target, T_i)                          time-pairing: state t with state t
    D_i   = 1/T  sum_{t<T} || y_t^target - y_t^i ||_2   the paper's D, in t-SNE units
    r_i   = sqrt( 1/2T sum_{p in pair} || y_p - mean(y) ||^2 )   RMS radius of the 2T points
    D_rel = D_i / r_i

``D`` does not depend on the embeddings' scale: t-SNE sets each point's kernel width so that
its neighbour distribution has the given perplexity, so multiplying every vector by ``c``
multiplies the widths by ``c`` and leaves the affinities, and the map, unchanged (its PCA
start is rescaled to a fixed spread). It does depend on the number of points and the
perplexity, which fix the map's spread: compare ``D`` across methods at equal episode
lengths and perplexity, or compare ``D_rel``, which is also free of the map's spread.
``D_rel`` is 0 for identical trajectories, about sqrt(2) for two trajectories whose points
are drawn independently from one cloud (pairing means nothing), up to 2 for two far apart
clouds. ``D_embedding_rel`` is the same ratio computed on the vectors ``e`` themselves,
without t-SNE's distortion and randomness. Vectors of different spaces (``s_emb`` against
an MLP's hidden layer) or widths are refused: one map needs one space.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from turret.analysis.video import torch_threads
from turret.errors import ConfigError


# ----------------------------------------------------------------------------- distances
def paired_distance(a: np.ndarray, b: np.ndarray) -> float:
    """``D``: mean Euclidean distance between ``a[t]`` and ``b[t]``, ``t < min(T_a, T_b)``.

    Args:
        a: ``[T_a, d]`` points of one trajectory, in time order.
        b: ``[T_b, d]`` the other's.
    """
    a, b = _check_pair(a, b)
    T = min(len(a), len(b))
    return float(np.linalg.norm(a[:T] - b[:T], axis=1).mean())


def relative_paired_distance(a: np.ndarray, b: np.ndarray) -> float:
    """``D / r``: ``paired_distance`` over the RMS distance of the ``2T`` paired points
    from their centroid; free of the space's scale (0 for equal trajectories, about
    sqrt(2) for unrelated points of one cloud)."""
    a, b = _check_pair(a, b)
    T = min(len(a), len(b))
    both = np.concatenate([a[:T], b[:T]])
    radius = math.sqrt(float(((both - both.mean(0)) ** 2).sum(1).mean()))
    return paired_distance(a, b) / radius if radius > 0 else 0.0


def _check_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or not len(a) or not len(b):
        raise ConfigError(
            f"paired distance needs two non-empty trajectories [T, d] of one width d, got "
            f"{a.shape} and {b.shape}"
        )
    return a, b


# ----------------------------------------------------------------------------- t-SNE
def tsne_3d(points: np.ndarray, seed: int = 0, perplexity: float = 30.0) -> np.ndarray:
    """``[N, d]`` -> ``[N, 3]``: scikit-learn's Barnes-Hut t-SNE from a PCA start, seeded.

    Raises:
        ConfigError: ``points`` is not a finite ``[N, d]`` array with ``N > perplexity``.
    """
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] < 1:
        raise ConfigError(f"t-SNE needs points [N, d], got shape {points.shape}")
    if not perplexity > 0 or points.shape[0] <= perplexity:
        raise ConfigError(
            f"t-SNE's perplexity must be positive and below the number of points, got "
            f"{perplexity:g} for {points.shape[0]} points: lower --perplexity or roll out more steps"
        )
    if not np.isfinite(points).all():
        raise ConfigError("t-SNE got non-finite embeddings (a diverged policy?)")
    tsne = TSNE(n_components=3, perplexity=perplexity, init="pca", random_state=seed)
    # One thread: the gradient's OpenMP threads spin-wait, and on a busy machine that made a
    # 600-point map take 47 s instead of 9 s (2 cores, measured 2026-12).
    with threadpool_limits(limits=1):
        return tsne.fit_transform(points)


# ----------------------------------------------------------------------------- embeddings
@dataclasses.dataclass(frozen=True)
class Embedding:
    """How a method's network reads a state: ``fn(policy, raw_obs [B, ...]) -> [B, d]``."""

    space: str
    """What the vectors are; a source must be in its target's space."""
    fn: Callable[[nn.Module, Tensor], Tensor]


def _mlp_hidden(policy: nn.Module, obs: Tensor) -> Tensor:
    return policy.actor_mean[:-1](policy.obs_normalizer(obs).flatten(1))


def _s_emb(policy: nn.Module, obs: Tensor) -> Tensor:
    return policy.embed(policy.normalize(obs))


def _target_s_emb(policy: nn.Module, obs: Tensor) -> Tensor:
    return _s_emb(policy.target, obs)


def _nervenet_nodes(policy: nn.Module, obs: Tensor) -> Tensor:
    return policy.node_states(policy.obs_normalizer(obs)).mean(1)


def _swat_nodes(policy: nn.Module, obs: Tensor) -> Tensor:
    """The actor's node tokens after its transformer and final norm, averaged over nodes
    (read with a hook, so they are exactly what its decoder gets)."""
    seen: list[Tensor] = []
    handle = policy.actor.norm.register_forward_hook(lambda _m, _i, out: seen.append(out))
    try:
        policy.distribution(obs)
    finally:
        handle.remove()
    return seen[0].mean(1)


_NODES = "node states after message passing, averaged over nodes"
#: method -> its embedding.
EMBEDDINGS: dict[str, Embedding] = {
    "ppo": Embedding("the MLP actor's last hidden layer", _mlp_hidden),
    "turret": Embedding("s_emb", _s_emb),
    "turret-transfer": Embedding("s_emb", _target_s_emb),
    "nervenet": Embedding(f"NerveNet's {_NODES}", _nervenet_nodes),
    "snowflake": Embedding(f"NerveNet's {_NODES}", _nervenet_nodes),
    "swat": Embedding(f"SWAT's {_NODES}", _swat_nodes),
}


def embedding_of(method: str) -> Embedding:
    """The embedding of ``method``'s policies.

    Raises:
        ConfigError: no embedding is defined for that method.
    """
    if method not in EMBEDDINGS:
        raise ConfigError(
            f"no t-SNE embedding for method {method!r}; runs of {', '.join(EMBEDDINGS)} have one"
        )
    return EMBEDDINGS[method]


@torch.no_grad()
def embed_states(policy: nn.Module, method: str, obs: np.ndarray, chunk: int = 256) -> np.ndarray:
    """``[T, *obs_shape]`` raw observations -> ``[T, d]`` the policy's embeddings."""
    fn = embedding_of(method).fn
    x = torch.as_tensor(np.asarray(obs, np.float32))
    return torch.cat([fn(policy, part) for part in x.split(chunk)]).numpy()


# ----------------------------------------------------------------------------- rollouts
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One deterministic episode of one policy, as its network saw it."""

    name: str
    method: str
    env_id: str
    embeddings: np.ndarray
    """``[T, d]``: the embedding of every state acted in, ``s_0 .. s_{T-1}``."""
    episode_return: float


@torch.no_grad()
def rollout(
    policy: nn.Module, meta: dict[str, Any], seed: int, max_steps: int
) -> tuple[np.ndarray, float]:
    """One episode on the policy's own robot, acting with the mean action.

    Returns:
        ``(raw observations [T, *obs_shape], undiscounted return)``.
    """
    import turret

    env_meta = meta["env"]
    env = turret.make(
        env_meta["env_id"], obs_mode=env_meta["obs_mode"], **env_meta.get("env_kwargs", {})
    )
    obs, _ = env.reset(seed=seed)
    states, total = [], 0.0
    with torch_threads(1):
        for _ in range(max_steps):
            states.append(obs)
            action = policy.distribution(torch.as_tensor(obs).unsqueeze(0)).mean[0].numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
    env.close()
    return np.stack(states), total


def _load(name: str | Path) -> tuple[nn.Module, dict[str, Any], str]:
    """``(policy, meta, display name)``; the method is checked before the weights load."""
    from turret.algos.loading import load_policy, resolve_source
    from turret.persist.checkpoint import read_checkpoint_meta

    path = Path(name) if Path(name).is_dir() else resolve_source(str(name))
    embedding_of(read_checkpoint_meta(path / "model").get("method", "?"))
    policy, meta = load_policy(path)
    return policy, meta, Path(name).name


def _width(policy: nn.Module, meta: dict[str, Any]) -> int:
    zeros = np.zeros((1, *meta["env"]["obs_shape"]), np.float32)
    return embed_states(policy, meta["method"], zeros).shape[1]


def check_same_space(
    target: tuple[str, dict, int], sources: Sequence[tuple[str, dict, int]]
) -> None:
    """``(name, meta, width)`` of the target and each source: one space, one width.

    Raises:
        ConfigError: a source of another embedding space or width than the target.
    """
    name, meta, width = target
    space = embedding_of(meta["method"]).space
    for src_name, src_meta, src_width in sources:
        src_space = embedding_of(src_meta["method"]).space
        if src_space != space or src_width != width:
            raise ConfigError(
                f"source {src_name} ({src_meta['method']}) embeds states as {src_space} of "
                f"width {src_width}, the target {name} ({meta['method']}) as {space} of width "
                f"{width}: one t-SNE map needs one space; pass sources of the target's kind"
            )


# ----------------------------------------------------------------------------- analysis
@dataclasses.dataclass(frozen=True)
class TsneResult:
    """``trajectory_tsne``'s output: the target first, then the sources."""

    trajectories: list[Trajectory]
    coords: list[np.ndarray]
    """``[T_i, 3]`` t-SNE coordinates of each trajectory's states."""
    seed: int
    perplexity: float

    def distances(self) -> list[dict[str, Any]]:
        """One row per source: its name, env, pairs, ``D``, ``D_rel``, ``D_embedding_rel``."""
        target, y_target = self.trajectories[0], self.coords[0]
        return [
            {
                "source": src.name,
                "env": src.env_id,
                "pairs": min(len(target.embeddings), len(src.embeddings)),
                "D": paired_distance(y_target, y),
                "D_rel": relative_paired_distance(y_target, y),
                "D_embedding_rel": relative_paired_distance(target.embeddings, src.embeddings),
            }
            for src, y in zip(self.trajectories[1:], self.coords[1:], strict=True)
        ]

    def to_json(self) -> dict[str, Any]:
        """The numbers, and what they were measured on (``RUN/tsne.json``)."""
        return {
            "target": self.trajectories[0].name,
            "method": self.trajectories[0].method,
            "space": embedding_of(self.trajectories[0].method).space,
            "seed": self.seed,
            "perplexity": self.perplexity,
            "points": int(sum(len(c) for c in self.coords)),
            "trajectories": [
                {
                    "name": t.name,
                    "method": t.method,
                    "env": t.env_id,
                    "steps": len(t.embeddings),
                    "return": t.episode_return,
                }
                for t in self.trajectories
            ],
            "distances": self.distances(),
        }


def trajectory_tsne(
    run: str | Path,
    sources: Sequence[str | Path],
    seed: int = 0,
    max_steps: int = 1000,
    perplexity: float = 30.0,
) -> TsneResult:
    """Rolls out the target run and each source (one episode each, seed ``seed``, mean
    actions), embeds their states and maps them all with one seeded 3-D t-SNE.

    Args:
        run: The target's run directory (or a zoo name).
        sources: Run directories or zoo names, each played on its own robot.

    Raises:
        ConfigError: no source, a method without an embedding, or a source whose
            embedding space or width differs from the target's.
    """
    if not sources:
        raise ConfigError("t-SNE needs at least one --source to compare the target with")
    if max_steps < 1:
        raise ConfigError(f"--max-steps must be positive, got {max_steps}")
    loaded = [_load(run), *(_load(s) for s in sources)]
    described = [(name, meta, _width(policy, meta)) for policy, meta, name in loaded]
    check_same_space(described[0], described[1:])
    trajectories = []
    for policy, meta, name in loaded:
        obs, episode_return = rollout(policy, meta, seed, max_steps)
        embeddings = embed_states(policy, meta["method"], obs)
        trajectories.append(
            Trajectory(name, meta["method"], meta["env"]["env_id"], embeddings, episode_return)
        )
    coords = tsne_3d(np.concatenate([t.embeddings for t in trajectories]), seed, perplexity)
    split = np.cumsum([len(t.embeddings) for t in trajectories])[:-1]
    return TsneResult(trajectories, np.split(coords, split), seed, perplexity)


# ----------------------------------------------------------------------------- figure
_SOURCE_COLOURS = ("tab:blue", "tab:cyan", "tab:purple", "tab:green", "tab:olive")


def plot_tsne(result: TsneResult, out: str | Path) -> Path:
    """Fig. 4's view: the target's states in red, each source's in a blue or other cool
    colour, in the 3-D map; the legend gives each source's ``D``."""
    import matplotlib

    matplotlib.use("Agg")  # files only
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot(projection="3d")
    target, rows = result.trajectories[0], result.distances()
    for i, (traj, y) in enumerate(zip(result.trajectories, result.coords, strict=True)):
        colour = "tab:red" if i == 0 else _SOURCE_COLOURS[(i - 1) % len(_SOURCE_COLOURS)]
        label = f"target {traj.name} ({traj.env_id})"
        if i:
            row = rows[i - 1]
            label = (
                f"source {traj.name} ({traj.env_id}): D {row['D']:.2f}, D_rel {row['D_rel']:.2f}"
            )
        ax.scatter(*y.T, s=4, c=colour, alpha=0.6, depthshade=False, label=label)
    ax.set_title(
        f"{target.method}: {embedding_of(target.method).space}, t-SNE (perplexity {result.perplexity:g})",
        fontsize=9,
    )
    ax.legend(loc="upper left", fontsize=7, markerscale=3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
