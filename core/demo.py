"""``ma2cl demo``: the whole pipeline on a small built-in default, each stage through its own job.

collect (4 drones, Flock, kinematic observations, PID actions, scripted behaviour policy)
-> pretrain (MA2CL, MLP encoder) -> probe (against a random encoder and the raw observation)
-> fine-tune (MAPPO from the pretrained encoder) -> evaluate, then a short summary.
Every stage is the same call the command line makes, so the printed commands repeat it.
"""

from __future__ import annotations

import shlex
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from ma2cl.core.config import parse, to_dict
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import write_json

MARKER = ".ma2cl-demo"


@dataclass
class DemoConfig:
    """Run collect -> pretrain -> probe -> fine-tune -> eval on a small default."""

    out: Path = Path("demo_out")
    """Output directory (a previous demo there is replaced; any other non-empty directory is refused)."""
    env: str = "drones/flock"
    """Environment id for collection and fine-tuning."""
    episodes: int = 40
    """Episodes to collect (240 steps each for drones)."""
    episode_steps: int = 0
    """Episode length in steps (0 = the environment's default: 240 = 5 s for drones)."""
    workers: int = 2
    """Collection worker processes."""
    pretrain_steps: int = 1000
    """MA2CL update steps."""
    finetune_steps: int = 24_000
    """Environment steps of MAPPO fine-tuning."""
    envs: int = 4
    """Parallel environments for fine-tuning."""
    eval_episodes: int = 5
    """Evaluation episodes at the end."""
    seed: int = 0
    """Seed of every stage."""


def _stage(title: str, module: str, cls: str, fn: str, args: list[str], log: list):
    import importlib

    m = importlib.import_module(module)
    cmd = "ma2cl " + title + " " + shlex.join(args)
    print(f"\n=== {cmd}", flush=True)
    t0 = time.perf_counter()
    result = getattr(m, fn)(parse(getattr(m, cls), args, prog=f"ma2cl {title}"))
    log.append((title, cmd, time.perf_counter() - t0))
    return result


def _fresh_out(out: Path) -> None:
    """Create ``out``, replacing an earlier demo's output (never anything else)."""
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise UserError(f"--out {out}: exists and is not a previous demo; choose another directory")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by ma2cl demo\n")


def _commands(
    cfg: DemoConfig, data: Path, pre: Path, probe_dir: Path, ft: Path
) -> list[tuple[str, str, str, str, list]]:
    """The pipeline: (title, module, config class, function, command-line arguments) per stage."""
    seed = ["--seed", str(cfg.seed)]
    env = [cfg.env, "--episode-steps", str(cfg.episode_steps)]
    if cfg.env.startswith("drones/"):  # the drones options of the default (other families have their own)
        env[1:1] = ["--obs", "kin", "--act", "pid", "--agents", "4"]
    collect = [*env, "--policy", "scripted", "--episodes", str(cfg.episodes), "--workers", str(cfg.workers)]
    pretrain = [
        str(data),
        "--objective",
        "ma2cl",
        "--encoder",
        "mlp",
        "--steps",
        str(cfg.pretrain_steps),
        "--batch",
        "128",
        "--val-every",
        str(max(cfg.pretrain_steps // 2, 1)),
    ]
    probe = [str(pre), "--data", str(data), "--baseline", "random", "--baseline", "raw"]
    finetune = [
        *env,
        "--algo",
        "mappo",
        "--encoder",
        str(pre),
        "--steps",
        str(cfg.finetune_steps),
        "--envs",
        str(cfg.envs),
        "--eval-every",
        str(max(cfg.finetune_steps // 4, 1)),
        "--eval-episodes",
        "2",
    ]
    return [
        ("collect", "ma2cl.collect.collector", "CollectConfig", "collect", [*collect, "--out", str(data), *seed]),
        ("pretrain", "ma2cl.pretrain.train", "PretrainConfig", "pretrain", [*pretrain, "--out", str(pre), *seed]),
        ("probe", "ma2cl.pretrain.probe", "ProbeConfig", "probe", [*probe, "--out", str(probe_dir), *seed]),
        ("finetune", "ma2cl.finetune.train", "FinetuneConfig", "finetune", [*finetune, "--out", str(ft), *seed]),
        (
            "eval",
            "ma2cl.finetune.evaluate",
            "EvalConfig",
            "evaluate",
            [str(ft), "--episodes", str(cfg.eval_episodes), *seed],
        ),
    ]


def _print_summary(log: list, total: float, enc: dict, cfg: DemoConfig, result: dict, outputs: str) -> None:
    print("\n=== summary")
    for title, cmd, seconds in log:
        print(f"  {title:<9} {seconds:7.1f} s   {cmd}")
    print(f"  total     {total:7.1f} s")
    print("  probe R^2 (own / teammates / global / mean):")
    for name, e in enc.items():
        c = e["categories"]
        shares = " / ".join(f"{c.get(k, float('nan')):.3f}" for k in ("own", "teammates", "global"))
        print(f"    {name:<10} {shares} / {e['mean']:.3f}")
    print(f"  fine-tuned MAPPO mean return over {cfg.eval_episodes} episodes: {result['mean_return']:.2f}")
    print(f"  outputs: {outputs}")


def demo(cfg: DemoConfig) -> dict:
    """Collect -> pretrain -> probe -> fine-tune -> eval on a small default; writes OUT/summary.json."""
    out = cfg.out
    _fresh_out(out)
    data, pre, probe_dir, ft = out / "data", out / "pretrain", out / "probe", out / "finetune"
    log: list = []
    t0 = time.perf_counter()
    results = {
        title: _stage(title, module, cls, fn, args, log)
        for title, module, cls, fn, args in _commands(cfg, data, pre, probe_dir, ft)
    }
    total = time.perf_counter() - t0
    enc, result = results["probe"]["encoders"], results["eval"]
    _print_summary(
        log, total, enc, cfg, result, f"dataset {data}, encoder {pre}, probe report {probe_dir}, policy {ft}"
    )
    summary = {
        "seconds": total,
        "stages": {t: s for t, _, s in log},
        "commands": [c for _, c, _ in log],
        "probe": {n: {"categories": e["categories"], "mean": e["mean"]} for n, e in enc.items()},
        "mean_return": result["mean_return"],
        "out": str(out),
        "config": to_dict(cfg),
    }
    write_json(out / "summary.json", summary)
    print(f"  summary: {out / 'summary.json'}")
    return summary
