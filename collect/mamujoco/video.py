"""Render an episode of a MaMuJoCo env to MP4 or GIF (``ma2cl.core.video.write_video``), headless.

    MUJOCO_GL=egl python -m ma2cl.collect.mamujoco.video mamujoco/HalfCheetah-6x1 --out cheetah.mp4

Frames come from ``TeamEnv.render()`` ([H, W, 3] uint8); MuJoCo renders offscreen through EGL
(``MUJOCO_GL=egl``, the default this module sets), which works without a display.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses  # noqa: E402
import sys  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from ma2cl.collect.mamujoco.options import MamujocoOptions  # noqa: E402
from ma2cl.collect.registry import make_env  # noqa: E402
from ma2cl.core.env import TeamEnv  # noqa: E402
from ma2cl.core.errors import UserError  # noqa: E402
from ma2cl.core.video import check_video_path, write_video  # noqa: E402

Policy = Callable[[np.ndarray], np.ndarray]
"""obs [N, D] float32 -> actions [N, A] in [-1, 1]."""


def record_episode(
    env: TeamEnv, seed: int, steps: int, policy: Policy | None = None, every: int = 1
) -> tuple[list[np.ndarray], float]:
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

    env: MamujocoOptions = dataclasses.field(default_factory=MamujocoOptions)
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
    check_video_path(cfg.out, "--out")
    with make_env(cfg.env) as env:
        policy = None
        if cfg.zero_actions:

            def policy(obs):
                return np.zeros((env.spec.n_agents, env.spec.act_size), np.float32)

        frames, ret = record_episode(env, cfg.seed, cfg.steps, policy, cfg.every)
        path = write_video(cfg.out, frames, fps=env.spec.control_hz / cfg.every)
    print(f"{path}: {len(frames)} frames, return {ret:.1f}")
    return path


if __name__ == "__main__":
    try:
        main()
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
