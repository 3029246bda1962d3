"""`turret video`: one decoded frame per step rolled out, a camera that follows the robot on
every robot, rendering that leaves the rollout unchanged, and clear errors (a missing GL
backend names its Debian package). Tests that render skip, naming the backend, without one."""

from __future__ import annotations

import ctypes.util
import math
import warnings
from pathlib import Path

import imageio.v3 as iio
import mujoco
import numpy as np
import pytest

from tests.test_tsne import _saved
from turret.analysis import video
from turret.analysis.video import (
    FrameRenderer,
    RenderBackendError,
    gl_backend,
    record_video,
)
from turret.errors import ConfigError

CRAWLER = str(Path(__file__).parent / "assets" / "crawler.xml")


@pytest.fixture(scope="module")
def gl():
    """Skips the test, saying which backend and package are missing, where none renders."""
    try:
        video.open_gl_context(16, 16).free()
    except RenderBackendError as e:
        pytest.skip(f"no offscreen OpenGL: {e}")


def _env(name: str):
    import turret

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = turret.make(name)
    env.reset(seed=0)
    return env


def _decoded_frames(path: Path) -> int:
    return sum(1 for _ in iio.imiter(path))


# ----------------------------------------------------------------------------- files
@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_the_file_holds_one_frame_per_step_rolled_out(tmp_path, gl, suffix):
    run = _saved(tmp_path, "turret", "Centipede-4")
    out = tmp_path / f"clip{suffix}"
    result = record_video([run], out, episodes=2, max_steps=4, width=48, height=32)
    steps = result.steps[0]
    assert len(steps) == 2 and all(1 <= s <= 4 for s in steps)
    assert _decoded_frames(out) == result.frames == sum(steps)
    assert iio.improps(out, index=0).shape[:2] == (32, 48)


def test_every_kth_step_and_side_by_side_panels(tmp_path, gl):
    a = _saved(tmp_path, "turret", "Centipede-4", seed=1)
    b = _saved(tmp_path, "nervenet", "Centipede-4", seed=2)
    out = tmp_path / "pair.mp4"
    result = record_video([a, b], out, max_steps=5, every=2, width=32, height=32, labels=["a", "b"])
    longest = max(s[0] for s in result.steps)
    assert _decoded_frames(out) == result.frames == math.ceil(longest / 2)
    assert iio.improps(out, index=0).shape[:2] == (32, 64)
    assert result.fps == pytest.approx(1 / (0.05 * 2))  # real time: Centipede's dt is 0.05 s


def test_filming_leaves_the_episode_unchanged(tmp_path, gl):
    from turret.algos.loading import load_policy
    from turret.analysis.tsne import rollout

    run = _saved(tmp_path, "turret", "Centipede-4")
    result = record_video([run], tmp_path / "v.gif", seed=3, max_steps=30, width=32, height=32)
    obs, episode_return = rollout(*load_policy(run), seed=3, max_steps=30)
    assert result.steps == [[len(obs)]]
    assert result.returns[0][0] == episode_return


# ----------------------------------------------------------------------------- camera
@pytest.mark.parametrize("robot", ["Centipede-4", "Hopper", "Humanoid", CRAWLER])
def test_every_robot_renders_with_the_tracking_camera(gl, robot):
    env = _env(robot)
    u = env.unwrapped
    renderer = FrameRenderer(u.model, u.morphology.root_body, 40, 30)
    frame = renderer.render(u.data)
    renderer.close()
    assert frame.shape == (30, 40, 3) and frame.dtype == np.uint8
    assert frame.std() > 5  # a robot and a floor, not a blank buffer


def test_the_camera_follows_the_robot(gl):
    """Moved by whole metres along x (the floor lines' period), the frame stays the same."""
    env = _env("Centipede-4")
    u = env.unwrapped
    renderer = FrameRenderer(u.model, u.morphology.root_body, 64, 48)
    before = renderer.render(u.data).astype(float)
    u.data.qpos[0] += 5.0
    mujoco.mj_forward(u.model, u.data)
    moved = renderer.render(u.data).astype(float)
    u.data.qpos[0] += 0.5  # half a metre: the floor lines move across the frame
    mujoco.mj_forward(u.model, u.data)
    between = renderer.render(u.data).astype(float)
    renderer.close()
    assert np.abs(moved - before).mean() < 3
    assert np.abs(between - before).mean() > 2 * np.abs(moved - before).mean()


# ----------------------------------------------------------------------------- errors
def test_a_missing_backend_names_the_packages(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    with pytest.raises(RenderBackendError, match=r"apt-get install libegl1.*libosmesa6"):
        gl_backend()


def test_a_backend_that_fails_to_open_names_its_package(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl_backend() == "osmesa"

    def fail(name):
        raise ImportError(f"{name}: libOSMesa.so.8: cannot open shared object file")

    monkeypatch.setattr(video.importlib, "import_module", fail)
    with pytest.raises(RenderBackendError, match="apt-get install libosmesa6"):
        video.open_gl_context(16, 16)


@pytest.mark.parametrize(
    ("out", "width", "match"),
    [("clip.avi", 32, r"\.mp4 or a \.gif"), ("clip.mp4", 33, "even frame sizes")],
)
def test_bad_output_files_fail_before_any_rollout(tmp_path, out, width, match):
    run = _saved(tmp_path, "ppo", "Hopper")
    with pytest.raises(ConfigError, match=match):
        record_video([run], tmp_path / out, width=width, height=32)


def test_a_policy_that_cannot_drive_the_robot_fails_clearly(tmp_path):
    run = _saved(tmp_path, "ppo", "Hopper")
    with pytest.raises(ConfigError, match="cannot drive Walker2d"):
        record_video([run], tmp_path / "v.mp4", env_id="Walker2d", width=32, height=32)
