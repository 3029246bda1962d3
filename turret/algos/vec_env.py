"""Many environments stepped in one process as a batch, with exact save and restore.

On a machine with few cores, process-based vector envs lose to plain in-process stepping
(inter-process traffic costs more than a MuJoCo step). ``VecEnv`` keeps every env in this
process, writes observations into preallocated numpy buffers that the PPO loop wraps
without copying, and resets an env in the same step in which its episode ends (its final
observation is returned separately, for the truncation bootstrap). Optionally a thread pool
steps disjoint slices of the envs: MuJoCo releases the GIL inside ``mj_step``, which pays
for heavy models; results never depend on the number of threads.

``state_dict()`` captures everything that determines the future of every env: the full
MuJoCo state (``mj_getState(mjSTATE_INTEGRATION)`` plus every fixed-size ``MjData`` array,
so quantities that an env reads before its next ``mj_step`` are restored too), the env's
``np_random`` state, the ``TimeLimit`` step counter, the running episode return and length
and the current observations. An env may add its own state by defining ``state_dict()``
and ``load_state_dict(state)`` on its unwrapped class.
"""

from __future__ import annotations

import itertools
import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import gymnasium as gym
import mujoco
import numpy as np

from turret.errors import ConfigError, TurretError, UnknownEnvError

log = logging.getLogger(__name__)


def make_env(
    env_id: str, obs_mode: str = "flat", env_kwargs: dict[str, Any] | None = None
) -> gym.Env:
    """Builds one environment: ``turret.make``, else a plain gymnasium id (flat only).

    Gymnasium's passive env checker is left out: it only inspects the first reset and step,
    and its wrapper costs every step (the env tests run ``check_env`` on every robot).

    Args:
        env_kwargs: Constructor arguments (``healthy_z_range``, reward weights, ...).

    Raises:
        UnknownEnvError: neither turret nor gymnasium knows ``env_id``.
        ConfigError: the env's constructor does not take one of ``env_kwargs``.
    """
    import turret
    from turret.envs.registry import constructor_arguments

    kwargs = dict(env_kwargs or {})
    try:
        try:
            return turret.make(env_id, obs_mode=obs_mode, disable_env_checker=True, **kwargs)
        except UnknownEnvError:
            if obs_mode != "flat" or env_id not in gym.registry:
                raise
        return gym.make(env_id, disable_env_checker=True, **kwargs)
    except (TypeError, ValueError) as e:
        if not kwargs or isinstance(e, TurretError):
            raise
        accepted = constructor_arguments(env_id)
        bad = [k for k in kwargs if k not in accepted]
        if bad:
            raise ConfigError(
                f"{env_id} does not take the env argument(s) {', '.join(bad)} (--env-kwargs); "
                f"it takes: {', '.join(accepted) or 'none'}."
            ) from e
        raise ConfigError(f"{env_id}: the env rejected --env-kwargs {kwargs}: {e}") from e


class StepResult(NamedTuple):
    """One batched step. Arrays are the env's buffers, valid until the next ``step``."""

    obs: np.ndarray
    """``[E, *obs_shape]`` observation to act on next (first of a new episode where done)."""
    next_obs: np.ndarray
    """``[E, *obs_shape]`` observation reached by this step: the real final one where done."""
    rewards: np.ndarray
    """``[E]`` float64 raw rewards."""
    terminated: np.ndarray
    """``[E]`` bool: terminal state reached (no bootstrap)."""
    truncated: np.ndarray
    """``[E]`` bool: cut by the time limit (bootstrap from ``next_obs``)."""
    episode_returns: np.ndarray
    """``[k]`` undiscounted raw returns of the episodes that ended in this step."""
    episode_lengths: np.ndarray
    """``[k]`` lengths of those episodes."""
    episode_envs: np.ndarray
    """``[k]`` the indices of the envs whose episodes those are."""


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        env = env.env
    return None


_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
_DATA_FLAGS = ("flg_energypos", "flg_energyvel", "flg_rnepost", "flg_subtreevel")


def _fixed_size_fields(model: mujoco.MjModel, data: mujoco.MjData) -> list[str]:
    """Names of the non-empty ``MjData`` arrays whose size depends on the model only."""
    fresh = mujoco.MjData(model)
    names = []
    for name in dir(fresh):
        if name.startswith("_"):
            continue
        value = getattr(fresh, name)
        if (
            isinstance(value, np.ndarray)
            and value.size
            and value.shape == getattr(data, name).shape
        ):
            names.append(name)
    return names


def mujoco_state(env: gym.Env) -> dict[str, Any] | None:
    """The exact state of one env (see module docstring); ``None`` if it cannot be saved."""
    base = env.unwrapped
    state: dict[str, Any] = {}
    if hasattr(base, "model") and hasattr(base, "data"):
        model, data = base.model, base.data
        physics = np.empty(mujoco.mj_stateSize(model, _STATE_SPEC), dtype=np.float64)
        mujoco.mj_getState(model, data, physics, _STATE_SPEC)
        state["physics"] = physics
        state["data"] = {n: getattr(data, n).copy() for n in _fixed_size_fields(model, data)}
        state["flags"] = {n: int(getattr(data, n)) for n in _DATA_FLAGS if hasattr(data, n)}
    elif not hasattr(base, "state_dict"):
        return None
    if hasattr(base, "state_dict"):
        state["custom"] = base.state_dict()
    state["np_random"] = base.np_random.bit_generator.state
    limit = _time_limit(env)
    state["elapsed_steps"] = None if limit is None else int(limit._elapsed_steps)
    return state


def load_mujoco_state(env: gym.Env, state: dict[str, Any]) -> None:
    """Restores a state from ``mujoco_state`` into an env that has been reset once."""
    base = env.unwrapped
    if "physics" in state:
        model, data = base.model, base.data
        for name, value in state["data"].items():
            target = getattr(data, name)
            if target.shape != value.shape:
                raise TurretError(
                    f"saved MjData.{name} has shape {value.shape}, env has {target.shape}"
                )
            np.copyto(target, value)
        mujoco.mj_setState(model, data, np.asarray(state["physics"], dtype=np.float64), _STATE_SPEC)
        for name, value in state["flags"].items():
            setattr(data, name, value)
    if "custom" in state:
        base.load_state_dict(state["custom"])
    base.np_random.bit_generator.state = state["np_random"]
    limit = _time_limit(env)
    if limit is not None and state["elapsed_steps"] is not None:
        limit._elapsed_steps = state["elapsed_steps"]


class VecEnv:
    """``E`` envs stepped in this process as one batch, auto-reset in the step that ends them.

    Args:
        env_fns: One constructor per env.
        seed: Env ``i`` is reset with seed ``seed + i`` once; later resets continue its own
            random stream, so runs with one seed are identical.
        threads: Number of threads stepping disjoint slices of the envs (1 = none). ``0``
            chooses as it goes between one thread and ``min(cpu_count, num_envs, 4)``: it
            keeps a running mean of the step time of each and uses the faster, trying the
            other every ``EXPLORE_EVERY`` to ``EXPLORE_MAX`` steps (see ``_adaptive_step``).
            Threads never change results, only speed.
    """

    EXPLORE_EVERY = 32
    EXPLORE_MAX = 1024

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], seed: int, threads: int = 1):
        if not env_fns:
            raise ValueError("VecEnv needs at least one env")
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)
        self.seed = seed
        space = self.envs[0].observation_space
        self.obs_shape = tuple(space.shape)
        self.action_space = self.envs[0].action_space
        self.action_dim = int(np.prod(self.action_space.shape))
        self._low = np.broadcast_to(self.action_space.low, (self.num_envs, self.action_dim))
        self._high = np.broadcast_to(self.action_space.high, (self.num_envs, self.action_dim))
        e = self.num_envs
        self._obs = np.zeros((e, *self.obs_shape), dtype=np.float32)
        self._next_obs = np.zeros_like(self._obs)
        self._rewards = np.zeros(e, dtype=np.float64)
        self._terminated = np.zeros(e, dtype=bool)
        self._truncated = np.zeros(e, dtype=bool)
        self._ep_return = np.zeros(e, dtype=np.float64)
        self._ep_length = np.zeros(e, dtype=np.int64)
        self._final_return = np.zeros(e, dtype=np.float64)
        self._final_length = np.zeros(e, dtype=np.int64)
        if threads < 0:
            raise ValueError(f"threads must be >= 0, got {threads}")
        most = min(os.cpu_count() or 1, e, 4) if threads == 0 else min(int(threads), e)
        self._pool = ThreadPoolExecutor(most) if most > 1 else None
        self._slices = [
            range(a, b) for a, b in itertools.pairwise(np.linspace(0, e, most + 1).astype(int))
        ]
        self.threads = most
        self._max_threads = most
        self._adaptive = threads == 0 and most > 1
        self._step_time: dict[int, float | None] = {1: None, most: None}
        self._steps = 0
        self._explore_gap = self.EXPLORE_EVERY
        self._next_explore = self.EXPLORE_EVERY
        self._actions = np.zeros((e, self.action_dim), dtype=np.float64)
        self.infos: list[dict[str, Any]] = [{} for _ in range(e)]
        """Each env's ``info`` of the last step (before an automatic reset)."""
        self.robots: Any = None
        """The ``RobotSet`` of a batch of several robots (``make_vec_env``), else None."""
        self.env_robots: np.ndarray | None = None
        """``[E]`` each env's robot index in ``robots``, or None."""

    def reset(self) -> np.ndarray:
        """Seeds and resets every env; returns the ``[E, *obs_shape]`` observation buffer."""
        for i, env in enumerate(self.envs):
            obs, _ = env.reset(seed=self.seed + i)
            self._obs[i] = obs
        self._ep_return[:] = 0
        self._ep_length[:] = 0
        self._check_finite(self._obs, "reset observation")
        return self._obs

    def _step_slice(self, indices: range) -> None:
        for i in indices:
            env = self.envs[i]
            obs, reward, terminated, truncated, self.infos[i] = env.step(self._actions[i])
            self._next_obs[i] = obs
            self._rewards[i] = reward
            self._terminated[i] = terminated
            self._truncated[i] = truncated
            self._ep_return[i] += reward
            self._ep_length[i] += 1
            if terminated or truncated:
                self._final_return[i] = self._ep_return[i]
                self._final_length[i] = self._ep_length[i]
                self._ep_return[i] = 0.0
                self._ep_length[i] = 0
                obs, _ = env.reset()
            self._obs[i] = obs

    def step(self, actions: np.ndarray) -> StepResult:
        """Steps every env with ``actions [E, A]`` (clipped to the action space)."""
        np.clip(
            actions.reshape(self.num_envs, self.action_dim),
            self._low,
            self._high,
            out=self._actions,
        )
        if self._adaptive:
            self._adaptive_step()
        elif self.threads == 1:
            self._step_slice(range(self.num_envs))
        else:
            list(self._pool.map(self._step_slice, self._slices))
        self._check_finite(self._next_obs, "observation")
        self._check_finite(self._obs, "reset observation")
        self._check_finite(self._rewards, "reward")
        done = self._terminated | self._truncated
        return StepResult(
            obs=self._obs,
            next_obs=self._next_obs,
            rewards=self._rewards,
            terminated=self._terminated,
            truncated=self._truncated,
            episode_returns=self._final_return[done],
            episode_lengths=self._final_length[done],
            episode_envs=np.flatnonzero(done),
        )

    def _adaptive_step(self) -> None:
        """Steps with the mode (1 or many threads) of lower recent step time, trying the
        other one now and then: the load of a shared machine changes. The wait between
        tries starts at ``EXPLORE_EVERY`` steps and doubles, up to ``EXPLORE_MAX``, while
        the tries confirm the choice (each try in the slower mode costs time)."""
        ema = self._step_time
        self._steps += 1
        best = self.threads
        explore = self._steps >= self._next_explore or ema[self._other(best)] is None
        mode = self._other(best) if explore else best
        start = time.perf_counter()
        if mode == 1:
            self._step_slice(range(self.num_envs))
        else:
            list(self._pool.map(self._step_slice, self._slices))
        elapsed = time.perf_counter() - start
        ema[mode] = elapsed if ema[mode] is None else 0.8 * ema[mode] + 0.2 * elapsed
        known = {k: v for k, v in ema.items() if v is not None}
        self.threads = min(known, key=known.__getitem__)
        if self.threads != best:
            self._explore_gap = self.EXPLORE_EVERY
        elif explore:
            self._explore_gap = min(2 * self._explore_gap, self.EXPLORE_MAX)
        if explore or self.threads != best:
            self._next_explore = self._steps + self._explore_gap

    def _other(self, mode: int) -> int:
        return 1 if mode != 1 else self._max_threads

    def _check_finite(self, array: np.ndarray, what: str) -> None:
        if not np.isfinite(array).all():
            bad = np.flatnonzero(~np.isfinite(array.reshape(self.num_envs, -1)).all(axis=1))
            raise TurretError(
                f"non-finite {what} from env(s) {bad.tolist()} of {self.envs[0].spec.id if self.envs[0].spec else 'env'}"
                "; the simulation diverged (check the model's timestep, actuator gains and action scaling)"
            )

    @property
    def obs(self) -> np.ndarray:
        """The current ``[E, *obs_shape]`` observations."""
        return self._obs

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly where we are (arrays and JSON values)."""
        states = [mujoco_state(env) for env in self.envs]
        if any(s is None for s in states):
            log.warning("env state cannot be saved; a resumed run will reset its envs (not exact)")
            states = None
        return {
            "num_envs": self.num_envs,
            "obs": self._obs.copy(),
            "ep_return": self._ep_return.copy(),
            "ep_length": self._ep_length.copy(),
            "envs": states,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores ``state_dict()``; the envs are reset first so that wrappers are ready."""
        if int(state["num_envs"]) != self.num_envs:
            raise TurretError(
                f"saved state has {state['num_envs']} envs, this VecEnv has {self.num_envs}"
            )
        self.reset()
        if state["envs"] is None:
            return
        for env, env_state in zip(self.envs, state["envs"], strict=True):
            load_mujoco_state(env, env_state)
        self._obs[:] = state["obs"]
        self._ep_return[:] = state["ep_return"]
        self._ep_length[:] = state["ep_length"]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        for env in self.envs:
            env.close()
