"""Deterministic evaluation of a policy: ``ma2cl eval RUN --episodes N [--json] [--video PATH]``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

import numpy as np

from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.errors import UserError

EVAL_SEED_OFFSET = 1_000_003


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """Environment seeds of evaluation episodes: fixed for a run seed, disjoint from training seeds."""
    ss = np.random.SeedSequence([seed, EVAL_SEED_OFFSET])
    return [int(s) & 0x7FFFFFFF for s in ss.generate_state(episodes)]


def run_episodes(policy, env_cfg: EnvConfig, seeds: list[int], video: Path | None = None) -> dict:
    """Run one episode per seed, all in lockstep in this process.

    ``policy`` has ``act_batch(obs [K, N, ...], global_state [K, S]) -> actions``. Returns returns and
    lengths per episode and their mean. ``video`` writes the first episode's frames as MP4.
    """
    envs = [make_env(env_cfg) for _ in seeds]
    frames: list[np.ndarray] = []
    try:
        steps = [env.reset(seed) for env, seed in zip(envs, seeds)]
        returns = np.zeros(len(envs))
        lengths = np.zeros(len(envs), np.int64)
        running = np.ones(len(envs), bool)
        if video is not None:
            frames.append(envs[0].render())
        while running.any():
            live = np.flatnonzero(running)
            obs = np.stack([steps[i].obs for i in live])
            gs = np.stack([steps[i].global_state for i in live])
            actions = policy.act_batch(obs, gs)
            for j, i in enumerate(live):
                steps[i] = envs[i].step(actions[j])
                returns[i] += steps[i].reward
                lengths[i] += 1
                if steps[i].terminated or steps[i].truncated:
                    running[i] = False
            if video is not None and running[0]:
                frames.append(envs[0].render())
    finally:
        for env in envs:
            env.close()
    if video is not None:
        write_video(Path(video), frames, fps=min(int(envs[0].spec.control_hz), 60) or 30)
    return {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
            "returns": returns.tolist(), "lengths": lengths.tolist(), "seeds": list(seeds)}


def write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """RGB frames [H, W, 3] uint8 -> MP4 (mp4v) with OpenCV."""
    import cv2

    if not frames:
        raise UserError(f"--video {path}: the environment produced no frames")
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        raise UserError(f"--video {path}: OpenCV cannot write this file (expected a path ending in .mp4)")
    for f in frames:
        writer.write(cv2.cvtColor(np.ascontiguousarray(f[..., :3]), cv2.COLOR_RGB2BGR))
    writer.release()


@dataclass
class EvalConfig:
    """Evaluate a trained fine-tuning run with deterministic actions on fresh episodes."""

    run: tyro.conf.Positional[Path]
    """Run directory written by 'ma2cl finetune' (its last checkpoint is used)."""
    episodes: int = 10
    """Number of evaluation episodes."""
    seed: int = 0
    """Seed of the evaluation episodes (fixed seeds per value, disjoint from training)."""
    stochastic: bool = False
    """Sample actions instead of taking the mean / most likely action."""
    json: bool = False
    """Print the result as one JSON object (keys mean_return, std_return, returns, lengths, ...)."""
    video: Path | None = None
    """Write the first episode as an MP4 video to this path."""
    threads: int = 1
    """Torch CPU threads."""


def evaluate(cfg: EvalConfig) -> dict:
    import torch

    from ma2cl.finetune.policy import TrainedPolicy, load_trained

    if cfg.episodes < 1:
        raise UserError(f"--episodes {cfg.episodes}: expected at least 1")
    torch.set_num_threads(cfg.threads)
    train_cfg, policy, ckpt = load_trained(cfg.run)
    torch.manual_seed(cfg.seed)
    result = run_episodes(TrainedPolicy(policy, deterministic=not cfg.stochastic), train_cfg.env,
                          eval_seeds(cfg.seed, cfg.episodes), video=cfg.video)
    result["checkpoint"] = str(ckpt)
    result["env"] = train_cfg.env.env
    if cfg.json:
        print(json.dumps(result))
    else:
        print(f"{cfg.run}: mean return {result['mean_return']:.2f} +- {result['std_return']:.2f} over "
              f"{cfg.episodes} episodes ({train_cfg.env.env}, checkpoint {ckpt.name})")
    return result
