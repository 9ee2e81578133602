"""``ma2cl tiers RUN``: a fine-tuning run's checkpoints with their evaluation returns, and the two that make the
``expert`` and ``medium`` data tiers (with the ``ma2cl collect`` commands that collect them).

D4RL names its datasets by the policy that made them: ``expert`` a trained policy, ``medium`` one stopped at
about a third of the expert's return, measured as the normalised score
``(R - R_random) / (R_expert - R_random)`` (0 = a uniformly random policy, 1 = the expert). Here:

- a checkpoint's return R is the ``eval/mean_return`` the run logged at the checkpoint's step
  (deterministic episodes on the run's fixed evaluation seeds); checkpoints without an evaluation at their
  step are listed but not picked (train with ``--eval-every`` dividing ``--checkpoint-every``);
- the expert is the checkpoint with the best return (``RUN/checkpoints/best`` names it in ``--policy``);
- medium is the checkpoint whose score is closest to ``--fraction`` (default 0.33); ``--random-return`` is
  R_random, e.g. ``ma2cl info DATA_RANDOM --json`` -> ``behaviour.mean_return`` of a random dataset of the
  same task (without it R_random = 0, i.e. the score is R / R_expert).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
from dataclasses import dataclass
from pathlib import Path

import tyro

from ma2cl.core.errors import UserError


@dataclass
class TiersConfig:
    """List a fine-tuning run's checkpoints with their eval returns; pick the expert and medium checkpoints."""

    run: tyro.conf.Positional[Path]
    """Fine-tuning run directory (written by 'ma2cl finetune')."""
    fraction: float = 0.33
    """Normalised score of the medium tier: (R - R_random) / (R_expert - R_random) (D4RL: about a third)."""
    random_return: float | None = None
    """Mean return of a random policy on the task (R_random); unset = 0."""
    json: bool = False
    """Print the result as JSON instead of text."""


def pick_tiers(checkpoints: list[dict], fraction: float = 0.33, random_return: float | None = None) -> dict:
    """{checkpoints (each with its normalised ``score``), expert, medium}: the expert is the checkpoint with the
    best eval return, medium the one whose score (R - R_random) / (R_expert - R_random) is closest to
    ``fraction`` (the earlier one on a tie). UserError when no checkpoint has an eval return, or the best does
    not exceed ``random_return``."""
    if not math.isfinite(fraction) or not 0.0 <= fraction <= 1.0:
        raise UserError(f"--fraction {fraction}: expected a number in [0, 1]")
    from ma2cl.core.runs import best_checkpoint

    expert = best_checkpoint(checkpoints)
    r_random = 0.0 if random_return is None else float(random_return)
    span = expert["eval_return"] - r_random
    if not span > 0:
        raise UserError(
            f"--random-return {r_random:g}: the best checkpoint's eval return {expert['eval_return']:g} (step "
            f"{expert['step']}) is not above it, so no checkpoint is better than random"
        )
    scored = [
        {**c, "score": None if c["eval_return"] is None else (c["eval_return"] - r_random) / span} for c in checkpoints
    ]
    candidates = [c for c in scored if c["score"] is not None]
    medium = min(candidates, key=lambda c: (abs(c["score"] - fraction), c["step"]))
    by_step = {c["step"]: c for c in scored}
    return {
        "fraction": fraction,
        "random_return": random_return,
        "checkpoints": scored,
        "expert": by_step[expert["step"]],
        "medium": medium,
    }


def env_flags(env: dict) -> list[str]:
    """The ``ma2cl collect`` arguments that rebuild the environment of a run's saved ``env`` options: the id,
    then a flag for each option that differs from its family's default."""
    from ma2cl.collect.registry import options_from_json

    options = options_from_json(env, "config.json: env")
    default = type(options)(env=options.env)
    args = [options.env]
    for f in dataclasses.fields(options):
        value, flag = getattr(options, f.name), "--" + f.name.replace("_", "-")
        if f.name == "env" or value == getattr(default, f.name) or value is None:
            continue
        if isinstance(value, bool):
            args.append(flag if value else "--no-" + f.name.replace("_", "-"))
        elif isinstance(value, (list, tuple)):
            args += [flag, *(str(v) for v in value)]
        else:
            args += [flag, str(value)]
    return args


def collect_command(run: Path, checkpoint: str, tier: str) -> str:
    """The command that collects the ``tier`` dataset from ``checkpoint`` of ``run`` (its environment options)."""
    from ma2cl.core.jsonio import read_json

    env = read_json(Path(run) / "config.json")["env"]
    args = ["ma2cl", "collect", *env_flags(env), "--policy", checkpoint, "--episodes", "100", "--out", f"data/{tier}"]
    return shlex.join(args)


def tiers(cfg: TiersConfig) -> dict:
    """List the checkpoints and the picks (text, or JSON with ``--json``); returns the JSON-able result."""
    from ma2cl.core.runs import checkpoint_returns

    result = {"run": str(cfg.run), **pick_tiers(checkpoint_returns(cfg.run), cfg.fraction, cfg.random_return)}
    for tier in ("expert", "medium"):
        result[tier] = {**result[tier], "collect": collect_command(cfg.run, result[tier]["checkpoint"], tier)}
    if cfg.json:
        print(json.dumps(result, indent=2))
        return result
    print(f"{cfg.run}: {len(result['checkpoints'])} checkpoints (R_random = {cfg.random_return or 0:g})")
    print(f"  {'step':>10}  {'eval return':>12}  {'score':>6}")
    for c in result["checkpoints"]:
        ret = f"{c['eval_return']:12.4g}" if c["eval_return"] is not None else f"{'-':>12}"
        score = f"{c['score']:6.2f}" if c["score"] is not None else f"{'-':>6}"
        mark = "".join(f"  {tier}" for tier in ("expert", "medium") if result[tier]["step"] == c["step"])
        print(f"  {c['step']:>10}  {ret}  {score}{mark}")
    for tier in ("expert", "medium"):
        print(f"{tier}: {result[tier]['collect']}")
    return result
