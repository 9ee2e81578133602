"""Episode videos: a chase view above the drones' onboard cameras side by side, as GIF or MP4.

    python -m ma2cl.collect.drones.video drones/flock --agents 4 --out flock.gif --noise 0.1

Python: ``record_episode(DronesOptions(...), "flock.mp4", seed=0)`` flies the scripted policy (or any
``act(step) -> [N, A]`` callable) for one episode and writes the file.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from ma2cl.collect.drones.env import DroneTeamEnv
from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.drones.policy import ScriptedPolicy
from ma2cl.collect.drones.sim import IMAGE_H, IMAGE_W
from ma2cl.core.env import TeamStep
from ma2cl.core.errors import UserError
from ma2cl.core.video import check_video_path, write_video

ONBOARD_ZOOM = 3
"""Each 64 x 48 onboard image is shown at 192 x 144."""


def compose_frame(chase: np.ndarray, onboard: np.ndarray) -> np.ndarray:
    """chase: [H, W, 3] uint8; onboard: [N, 48, 64, >=3] uint8 -> [H', W', 3] uint8 frame with the
    chase view (scaled to the row's width) above the onboard RGB images side by side."""
    import cv2

    row = np.concatenate(
        [np.repeat(np.repeat(img[:, :, :3], ONBOARD_ZOOM, 0), ONBOARD_ZOOM, 1) for img in onboard], axis=1
    )
    width = row.shape[1]
    height = int(round(chase.shape[0] * width / chase.shape[1]))
    top = cv2.resize(chase, (width, height), interpolation=cv2.INTER_AREA)
    return np.concatenate([top, row], axis=0)


def record_episode(
    cfg: DronesOptions,
    path: Path,
    seed: int = 0,
    act: Callable[[TeamStep], np.ndarray] | None = None,
    noise: float = 0.1,
    every: int = 2,
    max_steps: int = 0,
) -> int:
    """Fly one episode and save it; returns the number of frames written.

    act: a policy ``act(step) -> [N, A]``; default the scripted policy with ``noise``.
    every: keep one frame every this many control steps (48 Hz / 2 = 24 fps).
    max_steps: stop after this many steps (0 = the episode's length).
    """
    if every < 1:
        raise UserError(f"--every {every}: expected >= 1")
    path = check_video_path(path, "--out")
    env = DroneTeamEnv(cfg)
    try:
        policy = None
        if act is None:
            policy = ScriptedPolicy(env.spec, noise, seed)
            act = policy.act
        step = env.reset(seed)
        if policy is not None:
            policy.reset(step)
        onboard = np.zeros((env.n, IMAGE_H, IMAGE_W, 4), dtype=np.uint8)
        frames, t = [], 0
        limit = max_steps or env.spec.max_steps
        while True:
            if t % every == 0:
                env.world.onboard_images(onboard, "alpha")
                frames.append(compose_frame(env.render(), onboard))
            if t >= limit or step.truncated or step.terminated:
                break
            step = env.step(act(step))
            t += 1
        write_video(path, frames, fps=cfg.control_hz / every)
        return len(frames)
    finally:
        env.close()


@dataclasses.dataclass
class VideoConfig:
    """Record one episode of a drones task as a GIF or MP4."""

    env: Annotated[DronesOptions, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=DronesOptions)
    out: Path = Path("episode.gif")
    """Output file (.gif or .mp4)."""
    seed: int = 0
    """Episode and policy seed."""
    noise: float = 0.1
    """Scripted policy noise (0 = clean formation flight)."""
    every: int = 2
    """Keep one frame every this many control steps."""


def main(argv: list[str] | None = None) -> None:
    from ma2cl.core.config import parse

    try:
        cfg = parse(VideoConfig, sys.argv[1:] if argv is None else argv, prog="python -m ma2cl.collect.drones.video")
        n = record_episode(cfg.env, cfg.out, cfg.seed, noise=cfg.noise, every=cfg.every)
    except UserError as e:
        print(f"ma2cl: error: {e}", file=sys.stderr)
        sys.exit(2)
    print(f"wrote {cfg.out} ({n} frames)")


if __name__ == "__main__":
    main()
