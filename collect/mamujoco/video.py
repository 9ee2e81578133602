"""Render an episode of a MaMuJoCo env to MP4 or GIF, headless.

    MUJOCO_GL=egl python -m ma2cl.collect.mamujoco.video mamujoco/HalfCheetah-6x1 --out cheetah.mp4

Frames come from ``TeamEnv.render()`` ([H, W, 3] uint8); MuJoCo renders offscreen through EGL
(``MUJOCO_GL=egl``, the default this module sets), which works without a display.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable  # noqa: E402

import numpy as np  # noqa: E402

from ma2cl.collect.env import TeamEnv  # noqa: E402
from ma2cl.collect.registry import EnvConfig, make_env  # noqa: E402
from ma2cl.core.errors import UserError  # noqa: E402

Policy = Callable[[np.ndarray], np.ndarray]
"""obs [N, D] float32 -> actions [N, A] in [-1, 1]."""


def write_video(frames: list[np.ndarray], path: Path | str, fps: float) -> Path:
    """Write RGB frames [H, W, 3] uint8 to ``path``: ``.mp4`` (OpenCV, mp4v) or ``.gif`` (Pillow)."""
    path = Path(path)
    if not frames:
        raise UserError(f"{path}: no frames to write")
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise UserError(f"{path}: video file name must end in .mp4 or .gif")
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000 / fps)), loop=0)
        return path
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise UserError(f"{path}: OpenCV cannot open an MP4 writer here (try a .gif name)")
    try:
        for frame in frames:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    return path


def record_episode(env: TeamEnv, seed: int, steps: int, policy: Policy | None = None,
                   every: int = 1) -> tuple[list[np.ndarray], float]:
    """Run one episode (at most ``steps`` steps) and return (frames, team return).

    ``policy`` defaults to uniform random actions seeded by ``seed``; a frame is kept every
    ``every`` steps (plus the first).
    """
    rng = np.random.default_rng(seed)
    spec = env.spec
    if policy is None:
        def policy(obs):
            return rng.uniform(-1.0, 1.0, size=(spec.n_agents, spec.act_size)).astype(np.float32)
    step = env.reset(seed=seed)
    frames, ret = [env.render()], 0.0
    for t in range(1, steps + 1):
        step = env.step(policy(step.obs))
        ret += step.reward
        if t % every == 0:
            frames.append(env.render())
        if step.terminated or step.truncated:
            break
    return frames, ret


@dataclasses.dataclass
class VideoConfig:
    """Render one episode of random actions (or zeros) to a video file."""

    env: EnvConfig = dataclasses.field(default_factory=lambda: EnvConfig(env="mamujoco/HalfCheetah-6x1"))
    """The environment and its options."""
    out: Path = Path("episode.mp4")
    """Output file: .mp4 or .gif."""
    steps: int = 200
    """Longest episode to record (environment steps)."""
    seed: int = 0
    """Seed of the episode and of the random actions."""
    every: int = 1
    """Keep one frame every this many steps."""
    zero_actions: bool = False
    """Hold every action at 0 (mid-range) instead of random actions."""


def main(argv: list[str] | None = None) -> Path:
    from ma2cl.core.config import parse

    cfg = parse(VideoConfig, sys.argv[1:] if argv is None else argv, prog="python -m ma2cl.collect.mamujoco.video")
    if cfg.steps < 1 or cfg.every < 1:
        raise UserError("--steps and --every must be >= 1")
    with make_env(cfg.env) as env:
        policy = (lambda obs: np.zeros((env.spec.n_agents, env.spec.act_size), np.float32)) if cfg.zero_actions else None
        frames, ret = record_episode(env, cfg.seed, cfg.steps, policy, cfg.every)
        path = write_video(frames, cfg.out, fps=env.spec.control_hz / cfg.every)
    print(f"{path}: {len(frames)} frames, return {ret:.1f}")
    return path


if __name__ == "__main__":
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
