"""``turret tsne`` and ``turret video``: what trained policies look like (docs/analysis.md)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Annotated

import tyro

from turret.errors import ConfigError


def _default_out(run: Path, name: str, suffix: str) -> Path:
    """``RUN/NAME.SUFFIX`` for a run directory; ``RUN-NAME.SUFFIX`` here for a zoo name."""
    return run / f"{name}{suffix}" if run.is_dir() else Path(f"{run.name}-{name}{suffix}")


@dataclasses.dataclass(frozen=True)
class TsneConfig:
    """``turret tsne --run TARGET_RUN --source SRC [--source SRC ...]``."""

    run: Path
    """Target run directory (or zoo name): its policy plays one episode on its own robot."""
    source: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Source run directories or zoo names, each played on its own robot; repeat the flag for several."""
    out: Path | None = None
    """PNG to write; the numbers go beside it as .json (default: RUN/tsne.png)."""
    seed: int = 0
    """Seed of every episode's env and of the t-SNE."""
    max_steps: int = 1000
    """Step cap of each episode."""
    perplexity: float = 30.0
    """t-SNE perplexity; compare D only between maps of equal perplexity and episode lengths."""


def tsne_command(cfg: TsneConfig) -> None:
    """Map source and target states with one 3-D t-SNE and print the paper's distance D."""
    from turret.analysis.tsne import plot_tsne, trajectory_tsne
    from turret.persist.checkpoint import atomic_write_json

    result = trajectory_tsne(cfg.run, cfg.source, cfg.seed, cfg.max_steps, cfg.perplexity)
    out = cfg.out or _default_out(cfg.run, "tsne", ".png")
    plot_tsne(result, out)
    report = result.to_json()
    atomic_write_json(out.with_suffix(".json"), report)
    for t in report["trajectories"]:
        print(
            f"{t['name']} ({t['method']}, {t['env']}): {t['steps']} steps, return {t['return']:.1f}"
        )
    print(f"{'source':<28} {'pairs':>5} {'D':>8} {'D_rel':>6} {'D_embedding_rel':>15}")
    for row in report["distances"]:
        print(
            f"{row['source']:<28} {row['pairs']:>5} {row['D']:>8.2f} {row['D_rel']:>6.3f} "
            f"{row['D_embedding_rel']:>15.3f}"
        )
    print(f"wrote {out} and {out.with_suffix('.json')}")


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """``turret video --run DIR [--env ROBOT] [--episodes N] [--out FILE.mp4|.gif]``."""

    run: Annotated[tuple[Path, ...], tyro.conf.UseAppendAction] = ()
    """Run directory or zoo name of the policy to film; repeat the flag to film several side by side."""
    env: str | None = None
    """Robot to drive instead of each policy's own (a per-joint TURRET or a NerveNet policy drives other robots; `turret robots`)."""
    episodes: int = 1
    """Episodes to film, one after the other (episode e resets with seed + e)."""
    out: Path | None = None
    """The .mp4 or .gif to write (default: RUN/video.mp4, or NAME-video.mp4 here for a zoo name)."""
    seed: int = 0
    """Seed of the first episode's env."""
    max_steps: int = 1000
    """Step cap of each episode."""
    width: int = 320
    """Width of each panel in pixels."""
    height: int = 240
    """Height in pixels."""
    fps: float | None = None
    """Frames per second (default: real time)."""
    every: int = 1
    """Keep every k-th step's frame: a smaller file, for a GIF."""
    stochastic: bool = False
    """Sample actions instead of taking the distribution's mean."""
    label: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Text in a panel's top left corner, one per --run, in their order."""


def video_command(cfg: VideoConfig) -> None:
    """Film policies driving their robot (or another) offscreen into an mp4 or a GIF."""
    from turret.analysis.video import record_video

    # PyOpenGL announces at INFO that its optional accelerator is absent: not news to a user
    logging.getLogger("OpenGL.acceleratesupport").setLevel(logging.WARNING)
    if not cfg.run:
        raise ConfigError("video: pass the policy to film with --run DIR (or a zoo name)")
    suffix = "" if cfg.env is None else f"-{Path(cfg.env).stem}"
    out = cfg.out or _default_out(cfg.run[0], f"video{suffix}", ".mp4")
    result = record_video(
        list(cfg.run),
        out,
        env_id=cfg.env,
        episodes=cfg.episodes,
        seed=cfg.seed,
        max_steps=cfg.max_steps,
        width=cfg.width,
        height=cfg.height,
        fps=cfg.fps,
        every=cfg.every,
        deterministic=not cfg.stochastic,
        labels=list(cfg.label) or None,
    )
    for run, steps, returns in zip(cfg.run, result.steps, result.returns, strict=True):
        episodes = ", ".join(
            f"{s} steps return {r:.1f}" for s, r in zip(steps, returns, strict=True)
        )
        print(f"{run.name}: {episodes}")
    print(f"wrote {result.path}: {result.frames} frames at {result.fps:g} fps")
