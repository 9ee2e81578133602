"""Deterministic evaluation of a policy: ``ma2cl eval RUN --episodes N [--json] [--video PATH]``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tyro

from ma2cl.collect.registry import EnvOptions, make_env
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import eval_seeds
from ma2cl.core.video import check_video_path, write_video


def run_episodes(policy, env_cfg: EnvOptions, seeds: list[int], video: Path | None = None) -> dict:
    """Run one episode per seed, all in lockstep in this process.

    ``policy`` has ``act_batch(obs [K, N, ...], global_state [K, S]) -> actions``. Returns returns and
    lengths per episode and their mean. ``video`` writes the first episode's frames (.gif or .mp4).
    """
    if video is not None:
        video = check_video_path(video, "--video")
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
        write_video(video, frames, fps=min(int(envs[0].spec.control_hz), 60) or 30)
    return {
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std()),
        "returns": returns.tolist(),
        "lengths": lengths.tolist(),
        "seeds": list(seeds),
    }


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
    """Write the first episode as a video to this path (.mp4 or .gif)."""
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
    result = run_episodes(
        TrainedPolicy(policy, deterministic=not cfg.stochastic),
        train_cfg.env,
        eval_seeds(cfg.seed, cfg.episodes),
        video=cfg.video,
    )
    result["checkpoint"] = str(ckpt)
    result["env"] = train_cfg.env.env
    if cfg.json:
        print(json.dumps(result))
    else:
        print(
            f"{cfg.run}: mean return {result['mean_return']:.2f} +- {result['std_return']:.2f} over "
            f"{cfg.episodes} episodes ({train_cfg.env.env}, checkpoint {ckpt.name})"
        )
    return result
