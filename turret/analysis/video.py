"""Rollout videos: policies driving robots, rendered offscreen by a camera that follows them.

Rendering needs an OpenGL context without a display. MuJoCo offers two for that, picked
with ``MUJOCO_GL``: EGL (Debian: ``libegl1 libegl-mesa0``, with ``libgl1-mesa-dri`` for
software rendering on a machine without a GPU) and OSMesa (``libosmesa6``). ``mujoco.Renderer``
takes its backend from ``MUJOCO_GL`` once, when mujoco is first imported, which turret does
before any command runs; so ``FrameRenderer`` opens a context of the backend ``gl_backend``
picks and makes ``mujoco.Renderer``'s calls itself (update the scene, render, read pixels).

The camera is an ``mjvCamera`` of type TRACKING on the robot's root body (the morphology's),
not a camera of the MJCF, so every robot, user MJCFs included, is filmed alike: from the
side (azimuth 90 degrees: travel along +x runs left to right), 30 degrees above, at a distance
proportional to the robot's size. The camera follows the robot, so on a floor without a
texture lines across it every metre show that it moves.

Frames: one after every env step (``every = k``: after every k-th step), so an episode of
``T`` steps gives ``T`` frames. Several policies film side by side, one panel each, stepped
in lockstep; a panel whose episode has ended holds its last frame.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import dataclasses
import importlib
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from turret.errors import ConfigError, TurretError

#: Debian packages that provide each headless backend's libraries.
BACKEND_PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri", "osmesa": "libosmesa6"}
_LIBRARY = {"egl": "EGL", "osmesa": "OSMesa"}
VIDEO_SUFFIXES = (".mp4", ".gif")


@contextlib.contextmanager
def torch_threads(n: int):
    """Runs the block with ``n`` torch threads: a rollout acts on one sample at a time, and
    more threads only add synchronisation (on a busy 2-core machine, about 100x slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class RenderBackendError(TurretError, RuntimeError):
    """No OpenGL backend for offscreen rendering; the message names the package to install."""


def gl_backend() -> str:
    """``MUJOCO_GL`` if it names ``egl`` or ``osmesa``, else the first whose library exists.

    Raises:
        RenderBackendError: neither libEGL nor libOSMesa is installed.
    """
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested in _LIBRARY:
        return requested
    for backend, library in _LIBRARY.items():
        if ctypes.util.find_library(library):
            return backend
    raise RenderBackendError(
        "offscreen rendering needs EGL or OSMesa and neither library is installed; on Debian "
        f"`apt-get install {BACKEND_PACKAGES['egl']}` (EGL), or `apt-get install "
        f"{BACKEND_PACKAGES['osmesa']}` and MUJOCO_GL=osmesa"
    )


def open_gl_context(width: int, height: int) -> Any:
    """A current offscreen OpenGL context of ``gl_backend()`` (``mujoco.egl`` / ``.osmesa``).

    Raises:
        RenderBackendError: the backend's library is missing or cannot open a context.
    """
    backend = gl_backend()
    try:
        context = importlib.import_module(f"mujoco.{backend}").GLContext(width, height)
        context.make_current()
    # ImportError, OSError, PyOpenGL's errors: whatever the library raises means the same
    except Exception as e:
        other = "osmesa" if backend == "egl" else "egl"
        raise RenderBackendError(
            f"could not open an offscreen OpenGL context with MUJOCO_GL={backend} "
            f"({type(e).__name__}: {e}); on Debian `apt-get install {BACKEND_PACKAGES[backend]}`, "
            f"or install {BACKEND_PACKAGES[other]} and set MUJOCO_GL={other}"
        ) from e
    return context


def robot_radius(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> float:
    """Radius of the robot under root ``body``: its farthest geom surface from its CoM."""
    geoms = np.flatnonzero(model.body_rootid[model.geom_bodyid] == model.body_rootid[body])
    if geoms.size == 0:
        return 1.0
    offsets = np.linalg.norm(data.geom_xpos[geoms] - data.subtree_com[body], axis=1)
    return float(np.max(offsets + model.geom_rbound[geoms]))


def tracking_camera(model: mujoco.MjModel, data: mujoco.MjData, body: int) -> mujoco.MjvCamera:
    """A side view that follows ``body``'s subtree CoM, framing the whole robot."""
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.trackbodyid = body
    camera.distance = 2.8 * robot_radius(model, data, body)
    camera.azimuth, camera.elevation = 90.0, -30.0
    return camera


def _untextured_floor(model: mujoco.MjModel) -> float | None:
    """The height of the world's first plane if it has no texture (else None)."""
    for g in range(model.ngeom):
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE and model.geom_bodyid[g] == 0:
            mat = model.geom_matid[g]
            textured = mat >= 0 and bool((np.asarray(model.mat_texid[mat]) >= 0).any())
            return None if textured else float(model.geom_pos[g, 2])
    return None


class FrameRenderer:
    """RGB frames ``[H, W, 3]`` uint8 of one model, from a camera tracking ``body``.

    The rollout is the same with or without it: it only reads ``data``.
    """

    def __init__(self, model: mujoco.MjModel, body: int, width: int, height: int, label: str = ""):
        global_ = model.vis.global_  # the offscreen buffer must hold the frame
        global_.offwidth, global_.offheight = max(global_.offwidth, width), max(global_.offheight, height)  # fmt: skip
        if model.nlight == 0:  # a user MJCF without lights: the default headlight is dim
            model.vis.headlight.ambient[:] = 0.3
            model.vis.headlight.diffuse[:] = 0.7
        self.model, self.body, self.label = model, body, label
        self.width, self.height = width, height
        self._gl = open_gl_context(width, height)
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 64)
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._floor = _untextured_floor(model)
        self._camera: mujoco.MjvCamera | None = None

    def render(self, data: mujoco.MjData) -> np.ndarray:
        """The current state of ``data`` as an RGB frame ``[H, W, 3]``."""
        if self._camera is None:  # framed on the first state seen
            self._camera = tracking_camera(self.model, data, self.body)
        self._gl.make_current()  # several renderers may share the thread
        mujoco.mjv_updateScene(
            self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )  # fmt: skip
        if self._floor is not None:
            self._add_floor_lines(data.subtree_com[self.body])
        mujoco.mjr_render(self._rect, self._scene, self._context)
        if self.label:
            mujoco.mjr_overlay(
                mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, self._rect,
                self.label, "", self._context,
            )  # fmt: skip
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_readPixels(rgb, None, self._rect, self._context)
        return np.flipud(rgb)

    def _add_floor_lines(self, centre: np.ndarray, half_count: int = 8) -> None:
        """Grey lines across the floor at whole metres of x around ``centre``."""
        size, mat = np.array([0.02, 1.5, 0.001]), np.eye(3).ravel()
        rgba = np.array([0.35, 0.35, 0.35, 1.0], np.float32)
        for k in range(-half_count, half_count + 1):
            if self._scene.ngeom >= self._scene.maxgeom:
                return
            pos = np.array([math.floor(centre[0]) + k, centre[1], self._floor + 0.002])
            geom = self._scene.geoms[self._scene.ngeom]
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_BOX, size, pos, mat, rgba)
            self._scene.ngeom += 1

    def close(self) -> None:
        self._context.free()
        self._gl.free()


@dataclasses.dataclass
class Panel:
    """One policy in its env, filmed by its renderer, one episode at a time."""

    policy: torch.nn.Module
    env: Any
    renderer: FrameRenderer
    deterministic: bool = True
    obs: np.ndarray | None = None
    done: bool = True
    frame: np.ndarray | None = None
    steps: int = 0
    episode_return: float = 0.0

    def reset(self, seed: int) -> None:
        self.obs, _ = self.env.reset(seed=seed)
        self.done, self.steps, self.episode_return = False, 0, 0.0

    @torch.no_grad()
    def step(self) -> None:
        """One action of the policy (its mean, or a sample); ends the episode at its end."""
        dist = self.policy.distribution(torch.as_tensor(self.obs).unsqueeze(0))
        action = (dist.mean if self.deterministic else dist.sample())[0].numpy()
        self.obs, reward, terminated, truncated, _ = self.env.step(action)
        self.steps += 1
        self.episode_return += float(reward)
        self.done = bool(terminated or truncated)


def film_episode(
    panels: list[Panel], seed: int, max_steps: int, every: int
) -> Iterator[np.ndarray]:
    """Yields frames ``[H, W_total, 3]`` of one episode of every panel, side by side.

    Each panel's env resets with ``seed``; all step in lockstep until every episode has
    ended or ``max_steps`` steps; a frame follows every ``every``-th step and each episode's
    last step.
    """
    for panel in panels:
        panel.reset(seed)
    for t in range(1, max_steps + 1):
        for panel in panels:
            if not panel.done:
                panel.step()
                if panel.steps % every == 0 or panel.done or t == max_steps:
                    panel.frame = panel.renderer.render(panel.env.unwrapped.data)
        if t % every == 0 or all(p.done for p in panels) or t == max_steps:
            yield np.concatenate([p.frame for p in panels], axis=1)
        if all(p.done for p in panels):
            return


def check_video_path(path: Path, width: int, height: int) -> None:
    """Raises ``ConfigError`` for a suffix other than .mp4/.gif, or odd mp4 sizes."""
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise ConfigError(
            f"--out {path}: write a .mp4 or a .gif (got {path.suffix or 'no suffix'!r})"
        )
    if path.suffix.lower() == ".mp4" and (width % 2 or height % 2):
        raise ConfigError(
            f"an mp4 needs even frame sizes (H.264, yuv420p), got {width}x{height}: pass even "
            "--width and --height"
        )


class VideoWriter:
    """Frames to an mp4 (ffmpeg via imageio-ffmpeg) or a GIF, written atomically on close."""

    def __init__(self, path: str | Path, fps: float):
        import imageio.v2 as imageio

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.stem}.tmp{os.getpid()}{self.path.suffix}")
        if self.path.suffix.lower() == ".gif":  # Pillow: frame durations in ms, loop forever
            self._writer = imageio.get_writer(self._tmp, duration=1000.0 / fps, loop=0)
        else:  # the caller checked the sizes are even; no rescaling to 16-pixel blocks
            self._writer = imageio.get_writer(self._tmp, fps=fps, macro_block_size=1)
        self.frames = 0

    def append(self, frame: np.ndarray) -> None:
        self._writer.append_data(frame)
        self.frames += 1

    def close(self) -> Path:
        self._writer.close()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        self._writer.close()
        self._tmp.unlink(missing_ok=True)


@dataclasses.dataclass(frozen=True)
class VideoResult:
    """What ``record_video`` wrote."""

    path: Path
    frames: int
    """Frames in the file."""
    fps: float
    steps: list[list[int]]
    """``[panel][episode]`` steps rolled out."""
    returns: list[list[float]]
    """``[panel][episode]`` undiscounted returns."""


def policy_on_env(
    policy: torch.nn.Module, meta: dict[str, Any], env: Any, own: bool
) -> torch.nn.Module:
    """``policy`` able to act in ``env``: itself on its own robot (``own``); on another,
    rebound where the method can (``for_morphology``: per-joint TURRET, NerveNet), else
    itself if the shapes fit.

    Raises:
        ConfigError: the policy cannot drive that robot.
    """
    if own:
        return policy
    morphology = env.unwrapped.morphology
    if hasattr(policy, "for_morphology"):
        return policy.for_morphology(morphology)
    shapes = (env.observation_space.shape, env.action_space.shape)
    if shapes == (tuple(meta["env"]["obs_shape"]), (int(meta["env"]["action_dim"]),)):
        return policy
    raise ConfigError(
        f"a {meta['method']!r} policy trained on {meta['env']['env_id']} cannot drive "
        f"{morphology.name}: it reads observations {tuple(meta['env']['obs_shape'])} and writes "
        f"{meta['env']['action_dim']} actions; film it on its own robot (no --env), or film a "
        "policy that drives any robot (turret with a per-joint decoder, NerveNet)"
    )


def record_video(
    runs: list[str | Path],
    out: str | Path,
    env_id: str | None = None,
    episodes: int = 1,
    seed: int = 0,
    max_steps: int = 1000,
    width: int = 320,
    height: int = 240,
    fps: float | None = None,
    every: int = 1,
    deterministic: bool = True,
    labels: list[str] | None = None,
) -> VideoResult:
    """Films ``episodes`` episodes of each policy (side by side) into ``out`` (.mp4 / .gif).

    Args:
        runs: Run directories or zoo names; each policy drives ``env_id`` or its own robot.
        env_id: The robot every panel drives (default: each policy's own, with the env
            arguments it trained with).
        seed: Episode ``e``'s envs reset with ``seed + e``.
        fps: Frames per second (default: real time, ``1 / (env.dt * every)`` of the first).
        every: Render every ``every``-th step (shorter files).
        labels: One text per panel, drawn top left (default: none).

    Raises:
        ConfigError: bad sizes or counts, a policy that cannot drive the robot.
        RenderBackendError: no EGL / OSMesa (names the package).
    """
    import turret
    from turret.algos.loading import load_policy, resolve_source

    if not runs or episodes < 1 or max_steps < 1 or every < 1 or width < 16 or height < 16:
        raise ConfigError(
            f"video: need at least one run, --episodes, --max-steps and --every >= 1 and frames "
            f"of 16 pixels or more (got {len(runs)} runs, {episodes}, {max_steps}, {every}, "
            f"{width}x{height})"
        )
    if labels is not None and len(labels) != len(runs):
        raise ConfigError(f"video: {len(labels)} labels for {len(runs)} runs; give one each")
    path = Path(out)
    check_video_path(path, width * len(runs), height)
    panels = []
    try:
        for i, run in enumerate(runs):
            policy, meta = load_policy(
                Path(run) if Path(run).is_dir() else resolve_source(str(run))
            )
            own = env_id is None or env_id == meta["env"]["env_id"]
            kwargs = meta["env"].get("env_kwargs", {}) if own else {}
            env = turret.make(
                env_id or meta["env"]["env_id"], obs_mode=meta["env"]["obs_mode"], **kwargs
            )
            try:
                policy = policy_on_env(policy, meta, env, own).eval()
                u, label = env.unwrapped, labels[i] if labels else ""
                renderer = FrameRenderer(u.model, u.morphology.root_body, width, height, label)
            except BaseException:
                env.close()
                raise
            panels.append(Panel(policy, env, renderer, deterministic))
        fps = fps or 1.0 / (panels[0].env.unwrapped.dt * every)
        with torch_threads(1):
            return _write(panels, path, fps, episodes, seed, max_steps, every)
    finally:
        for panel in panels:
            panel.renderer.close()
            panel.env.close()


def _write(
    panels: list[Panel],
    path: Path,
    fps: float,
    episodes: int,
    seed: int,
    max_steps: int,
    every: int,
) -> VideoResult:
    writer = VideoWriter(path, fps)
    steps: list[list[int]] = [[] for _ in panels]
    returns: list[list[float]] = [[] for _ in panels]
    try:
        for e in range(episodes):
            for frame in film_episode(panels, seed + e, max_steps, every):
                writer.append(frame)
            for i, panel in enumerate(panels):
                steps[i].append(panel.steps)
                returns[i].append(panel.episode_return)
    except BaseException:
        writer.abort()
        raise
    return VideoResult(writer.close(), writer.frames, fps, steps, returns)
