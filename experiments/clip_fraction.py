"""Share of PPO ratios outside the clip range after one update, per-dimension vs joint ratio (docs/finetune.md).

One rollout of MAT with the MA-MuJoCo preset (40 environments x 100 steps), then from the same weights one
update (10 epochs x 40 minibatches) with each ``--ratio``; afterwards every rollout entry is scored again and
the ratios outside [1 - clip, 1 + clip] are counted: per agent for the joint ratio, per action dimension for
the per-dimension one (each mode's own ratios, plus the other mode's for comparison).

    python experiments/clip_fraction.py [--env mamujoco/HalfCheetah-2x3] [--clip 0.05] [--seed 0] [--lr 5e-5]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import tempfile
from pathlib import Path

import torch

from ma2cl.collect.registry import EnvConfig
from ma2cl.finetune.train import FinetuneConfig, FinetuneJob, PhaseTimes, resolve


def outside(job: FinetuneJob, learner, clip: float) -> dict[str, float]:
    """Fractions of joint (per agent) and per-dimension ratios of the rollout outside the clip range."""
    data = job.buf.flat()
    with torch.no_grad():
        log_prob, _, _ = learner.policy.evaluate_actions(data["obs"], data["global_state"], data["actions"])
    per_dim = (log_prob - data["log_prob"]).exp()  # [B, N, A]
    joint = (log_prob.sum(-1) - data["log_prob"].sum(-1)).exp()  # [B, N]
    real = learner.dims.expand_as(per_dim)
    return {
        "joint": float(((joint - 1).abs() > clip).float().mean()),
        "per-dim": float((((per_dim - 1).abs() > clip).float() * real).sum() / real.sum()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mamujoco/HalfCheetah-2x3")
    parser.add_argument("--clip", type=float, default=0.05)
    parser.add_argument("--lr", type=float, default=None, help="default: the preset's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cfg = resolve(
            FinetuneConfig(
                env=EnvConfig(env=args.env),
                algo="mat",
                clip=args.clip,
                lr=args.lr,
                seed=args.seed,
                workers=args.workers,
                out=Path(tmp) / "run",
                progress=False,
                tensorboard=False,
            )
        )
        job = FinetuneJob(cfg)
        try:
            job.start_envs()
            job.rollout(PhaseTimes())
        finally:
            job.close()
        result = {
            "env": args.env,
            "clip": args.clip,
            "lr": cfg.lr,
            "epochs": cfg.epochs,
            "minibatches": cfg.minibatches,
            "rows": job.per_update,
        }
        for mode in ("joint", "per-dim"):
            learner = copy.deepcopy(job.learner)
            learner.cfg = dataclasses.replace(cfg, ratio=mode)
            torch.manual_seed(args.seed)
            metrics = learner.update(job.buf)
            result[f"trained {mode}"] = {
                "outside after": outside(job, learner, args.clip),
                "mean clip_frac during update": metrics["clip_frac"],
                "approx_kl": metrics["approx_kl"],
            }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
