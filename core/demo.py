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


def demo(cfg: DemoConfig) -> dict:
    out = cfg.out
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise UserError(f"--out {out}: exists and is not a previous demo; choose another directory")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by ma2cl demo\n")
    data, pre, probe_dir, ft = out / "data", out / "pretrain", out / "probe", out / "finetune"
    seed = ["--seed", str(cfg.seed)]
    env = [cfg.env, "--episode-steps", str(cfg.episode_steps)]
    if cfg.env.startswith("drones/"):  # the drones options of the default (other families have their own)
        env[1:1] = ["--obs", "kin", "--act", "pid", "--agents", "4"]
    log: list = []
    t0 = time.perf_counter()

    _stage(
        "collect",
        "ma2cl.collect.collector",
        "CollectConfig",
        "collect",
        [
            *env,
            "--policy",
            "scripted",
            "--episodes",
            str(cfg.episodes),
            "--workers",
            str(cfg.workers),
            "--out",
            str(data),
            *seed,
        ],
        log,
    )
    _stage(
        "pretrain",
        "ma2cl.pretrain.train",
        "PretrainConfig",
        "pretrain",
        [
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
            "--out",
            str(pre),
            *seed,
        ],
        log,
    )
    report = _stage(
        "probe",
        "ma2cl.pretrain.probe",
        "ProbeConfig",
        "probe",
        [str(pre), "--data", str(data), "--baseline", "random", "--baseline", "raw", "--out", str(probe_dir), *seed],
        log,
    )
    _stage(
        "finetune",
        "ma2cl.finetune.train",
        "FinetuneConfig",
        "finetune",
        [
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
            "--out",
            str(ft),
            *seed,
        ],
        log,
    )
    result = _stage(
        "eval",
        "ma2cl.finetune.evaluate",
        "EvalConfig",
        "evaluate",
        [str(ft), "--episodes", str(cfg.eval_episodes), *seed],
        log,
    )
    total = time.perf_counter() - t0

    enc = report["encoders"]
    names = list(enc)
    print("\n=== summary")
    for title, cmd, seconds in log:
        print(f"  {title:<9} {seconds:7.1f} s   {cmd}")
    print(f"  total     {total:7.1f} s")
    print("  probe R^2 (own / teammates / global / mean):")
    for name in names:
        c = enc[name]["categories"]
        print(
            f"    {name:<10} "
            + " / ".join(f"{c.get(k, float('nan')):.3f}" for k in ("own", "teammates", "global"))
            + f" / {enc[name]['mean']:.3f}"
        )
    print(f"  fine-tuned MAPPO mean return over {cfg.eval_episodes} episodes: {result['mean_return']:.2f}")
    print(f"  outputs: dataset {data}, encoder {pre}, probe report {probe_dir}, policy {ft}")
    summary = {
        "seconds": total,
        "stages": {t: s for t, _, s in log},
        "commands": [c for _, c, _ in log],
        "probe": {n: {"categories": enc[n]["categories"], "mean": enc[n]["mean"]} for n in names},
        "mean_return": result["mean_return"],
        "out": str(out),
        "config": to_dict(cfg),
    }
    write_json(out / "summary.json", summary)
    print(f"  summary: {out / 'summary.json'}")
    return summary
