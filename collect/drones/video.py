"""Episode videos: a chase view above the drones' onboard cameras side by side, as GIF or MP4.

    python -m ma2cl.collect.drones.video drones/flock --agents 4 --out flock.gif --noise 0.1

Python: ``record_episode(EnvConfig(...), "flock.mp4", seed=0)`` flies the scripted policy (or any
``act(step) -> [N, A]`` callable) for one episode and writes the file.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated, Callable

import numpy as np
import tyro

from ma2cl.collect.drones.env import DroneTeamEnv
from ma2cl.collect.drones.policy import ScriptedPolicy
from ma2cl.collect.drones.sim import IMAGE_H, IMAGE_W
from ma2cl.collect.env import TeamStep
from ma2cl.collect.registry import EnvConfig
from ma2cl.core.errors import UserError

ONBOARD_ZOOM = 3
"""Each 64 x 48 onboard image is shown at 192 x 144."""


def compose_frame(chase: np.ndarray, onboard: np.ndarray) -> np.ndarray:
    """chase: [H, W, 3] uint8; onboard: [N, 48, 64, >=3] uint8 -> [H', W', 3] uint8 frame with the
    chase view (scaled to the row's width) above the onboard RGB images side by side."""
    import cv2

    row = np.concatenate([np.repeat(np.repeat(img[:, :, :3], ONBOARD_ZOOM, 0), ONBOARD_ZOOM, 1)
                          for img in onboard], axis=1)
    width = row.shape[1]
    height = int(round(chase.shape[0] * width / chase.shape[1]))
    top = cv2.resize(chase, (width, height), interpolation=cv2.INTER_AREA)
    frame = np.concatenate([top, row], axis=0)
    # even sizes keep MP4 encoders happy
    return np.ascontiguousarray(frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2])


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> None:
    """Write [H, W, 3] uint8 frames to ``path`` (.gif via imageio, .mp4 via OpenCV)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        import imageio.v2 as imageio

        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    elif suffix == ".mp4":
        import cv2

        h, w = frames[0].shape[:2]
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        if not writer.isOpened():
            raise UserError(f"{path}: OpenCV cannot open an MP4 writer here; use a .gif path")
        for f in frames:
            writer.write(f[:, :, ::-1])
        writer.release()
    else:
        raise UserError(f"{path}: unknown video format '{suffix}'; expected .gif or .mp4")


def record_episode(cfg: EnvConfig, path: Path, seed: int = 0, act: Callable[[TeamStep], np.ndarray] | None = None,
                   noise: float = 0.1, every: int = 2, max_steps: int = 0) -> int:
    """Fly one episode and save it; returns the number of frames written.

    act: a policy ``act(step) -> [N, A]``; default the scripted policy with ``noise``.
    every: keep one frame every this many control steps (48 Hz / 2 = 24 fps).
    max_steps: stop after this many steps (0 = the episode's length).
    """
    if every < 1:
        raise UserError(f"--every {every}: expected >= 1")
    if Path(path).suffix.lower() not in (".gif", ".mp4"):
        raise UserError(f"--out {path}: expected a .gif or .mp4 path")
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
        write_video(frames, Path(path), fps=cfg.control_hz / every)
        return len(frames)
    finally:
        env.close()


@dataclasses.dataclass
class VideoConfig:
    """Record one episode of a drones task as a GIF or MP4."""

    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=EnvConfig)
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
