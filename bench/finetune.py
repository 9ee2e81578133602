"""Fine-tuning throughput next to the raw environment: ``ma2cl bench finetune``.

For each environment and algorithm: (1) the raw vectorised environment, E environments in W
worker processes stepped with zero actions, steps/s; (2) a short fine-tuning run with the same E
environments in the same W workers, steps/s over its rollouts and updates (from the run's
``perf/rollout_s``, ``perf/env_s`` and ``perf/update_s``, first update dropped as warm-up).
``learner_share`` = 1 - train/raw: the fraction of training time that is not environment stepping
(acting, GAE, PPO updates). Goal: <= 0.5.

By default E and the rollout length are the preset's (e.g. 40 x 100 = 4000 rows per update), so the
minibatches have the preset's size and the ratio of gradient steps to environment steps is the one
real training runs have.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from ma2cl.collect.registry import EnvOptions, env_options
from ma2cl.core.device import DeviceName
from ma2cl.core.errors import UserError
from ma2cl.finetune.algorithms import AlgoName, algorithm_names
from ma2cl.finetune.train import AuxName


@dataclass
class FinetuneBenchConfig:
    """Fine-tuning steps/s next to the raw environment with the same number of workers."""

    envs: list[str] = field(default_factory=lambda: ["mamujoco/HalfCheetah-6x1", "drones/leader_follower"])
    """Environment ids to measure (default options of each family)."""
    algos: list[AlgoName] = field(default_factory=lambda: list(algorithm_names()))
    """Algorithms to measure (default: every registered one)."""
    workers: int = 2
    """Environment worker processes W (the same for the raw loop and training)."""
    vec_envs: int | None = None
    """Environments E, split among the workers; unset = the preset's."""
    rollout: int | None = None
    """Steps per environment per update (batch = E x rollout); unset = the preset's batch / E."""
    updates: int = 3
    """Training updates to time (the first is dropped as warm-up)."""
    raw_steps: int = 4000
    """Team steps (all environments together) of the raw environment loop."""
    preset: Literal["auto", "default", "maqc", "mamujoco"] = "auto"
    """PPO epochs / minibatches etc. of this preset (auto = from the env id)."""
    device: DeviceName = "cpu"
    """Where the learner runs (ma2cl finetune --device)."""
    aux: AuxName = "none"
    """Auxiliary objective during training (ma2cl finetune --aux), e.g. ma2cl; none = PPO alone."""
    seed: int = 0
    """Seed (with --seeds S: seeds seed .. seed + S - 1)."""
    seeds: int = 0
    """S > 0: instead, aggregate steps/s of S seeds trained as one batched run (--seeds) against the same S seeds
    run one after another as single runs, with the same workers and presets (``speedup`` = their ratio;
    ``speedup_bound`` = raw environment steps/s of the batched run's environments / separate steps/s, the speedup
    if the batched learner took no time at all)."""
    json_out: Path | None = None
    """Also write the results as JSON here."""


def raw_env_sps(env: EnvOptions, n_envs: int, workers: int, steps: int, seed: int) -> float:
    """Steps/s of E environments in W workers stepped together with zero actions (all environments)."""
    from ma2cl.collect.vec import VecTeamEnv

    with VecTeamEnv(env, n_envs, seed=seed, workers=workers) as vec:
        vec.reset()
        spec = vec.spec
        shape = (n_envs, spec.n_agents) if spec.act_kind == "discrete" else (n_envs, spec.n_agents, spec.act_size)
        actions = np.zeros(shape, np.int64 if spec.act_kind == "discrete" else np.float32)
        for _ in range(10):
            vec.step(actions)
        t0 = time.perf_counter()
        n = max(steps // n_envs, 1)
        for _ in range(n):
            vec.step(actions)
        return n * n_envs / (time.perf_counter() - t0)


def bench_shape(env: EnvOptions, algo: str, cfg: FinetuneBenchConfig) -> tuple[int, int]:
    """(E environments, rollout steps per environment): the flags, else the preset's batch."""
    from ma2cl.finetune.train import FinetuneConfig, given, resolve

    preset = resolve(FinetuneConfig(env=env, algo=algo, preset=cfg.preset))
    envs, steps = given(preset.envs), given(preset.rollout)
    n_envs = cfg.vec_envs or envs
    rollout = cfg.rollout or max(envs * steps // n_envs, 1)
    return n_envs, rollout


def train_sps(env: EnvOptions, algo: str, cfg: FinetuneBenchConfig, seeds: tuple[int, ...] = ()) -> dict:
    """A short fine-tuning run with E environments in W workers; steps/s and where the time went. ``seeds``: the
    seed-batched run of these seeds (steps/s of all of them together)."""
    from ma2cl.core.runs import read_metrics
    from ma2cl.finetune.train import FinetuneConfig, finetune

    n_envs, rollout = bench_shape(env, algo, cfg)
    with tempfile.TemporaryDirectory() as tmp:
        run = finetune(
            FinetuneConfig(
                env=env,
                algo=algo,
                preset=cfg.preset,
                aux=cfg.aux,
                device=cfg.device,
                envs=n_envs,
                rollout=rollout,
                workers=cfg.workers,
                steps=cfg.updates * n_envs * rollout,
                seed=cfg.seed,
                seeds=seeds,
                out=Path(tmp) / "run",
                eval_every=0,
                final_eval=False,
                checkpoint_every=10**12,
                tensorboard=False,
                progress=False,
            )
        )
        rows = read_metrics(run / f"seed-{seeds[0]}" if seeds else run)
    batch = n_envs * rollout * max(len(seeds), 1)  # every seed's steps in the times each seed's row logs
    return {"envs": n_envs * max(len(seeds), 1), "batch": batch, **time_shares(rows, batch)}


def seeds_row(env_id: str, env: EnvOptions, algo: str, cfg: FinetuneBenchConfig) -> dict:
    """--seeds S: the batched run of S seeds and the same S seeds one after another, measured now."""
    seeds = tuple(range(cfg.seed, cfg.seed + cfg.seeds))
    batched = train_sps(env, algo, cfg, seeds)
    separate_s = 0.0
    for s in seeds:
        one = train_sps(env, algo, FinetuneBenchConfig(**{**vars(cfg), "seed": s}))
        separate_s += one["timed_s"]
    separate_sps = batched["batch"] * (cfg.updates - 1) / separate_s
    raw = raw_env_sps(env, batched["envs"], cfg.workers, cfg.raw_steps, cfg.seed)
    return {
        "env": env_id,
        "algo": algo,
        "aux": cfg.aux,
        "device": cfg.device,
        "seeds": cfg.seeds,
        "workers": cfg.workers,
        "batched_steps_per_s": batched["train_sps"],
        "separate_steps_per_s": separate_sps,
        "speedup": batched["train_sps"] / separate_sps,
        "learner_share": 1.0 - batched["train_sps"] / raw,
        "raw_sps": raw,
        "speedup_bound": raw / separate_sps,
    }


def bench_seeds(cfg: FinetuneBenchConfig) -> list[dict]:
    """``--seeds S``: one row per env x algorithm (printed; ``--json-out`` writes ``{"results": rows}``)."""
    print(
        f"{'env':<28} {'algo':<6} {'seeds':>5} {'batched/s':>10} {'separate/s':>11} {'speedup':>8} {'learner':>8} "
        f"{'bound':>7}"
    )
    results = []
    for env_id in cfg.envs:
        env = env_options(env_id)
        for algo in cfg.algos:
            row = seeds_row(env_id, env, algo, cfg)
            results.append(row)
            print(
                f"{env_id:<28} {algo:<6} {cfg.seeds:>5} {row['batched_steps_per_s']:>10.0f} "
                f"{row['separate_steps_per_s']:>11.0f} {row['speedup']:>7.2f}x {100 * row['learner_share']:>7.0f}% "
                f"{row['speedup_bound']:>6.2f}x",
                flush=True,
            )
    if cfg.json_out is not None:
        cfg.json_out.parent.mkdir(parents=True, exist_ok=True)
        cfg.json_out.write_text(json.dumps({"results": results}, indent=2) + "\n")
    return results


def time_shares(rows: list[dict], batch: int) -> dict:
    """Steps/s and where the time went, from a run's metric rows (``perf/*`` of each update), first update dropped.

    env_share = waiting for the environments, act_share = the rest of the rollout (policy, buffer, GAE),
    update_share = PPO epochs; all three are fractions of rollout + update time.
    """
    rows = [r for r in rows if "perf/rollout_s" in r][1:]
    if not rows:
        raise UserError("--updates: the run logged no update after the warm-up one")
    rollout_s = sum(r["perf/rollout_s"] for r in rows)
    env_s = sum(r["perf/env_s"] for r in rows)
    update_s = sum(r["perf/update_s"] for r in rows)
    total = rollout_s + update_s
    steps = len(rows) * batch
    return {
        "train_sps": steps / total,
        "rollout_sps": steps / rollout_s,
        "env_share": env_s / total,
        "act_share": (rollout_s - env_s) / total,
        "update_share": update_s / total,
        "timed_s": total,
    }


def bench_finetune(cfg: FinetuneBenchConfig) -> list[dict]:
    """Measure every env x algorithm of ``cfg``; prints a table, returns its rows (and writes --json-out)."""
    import torch

    if cfg.updates < 2:
        raise UserError(f"--updates {cfg.updates}: expected at least 2 (the first is warm-up)")
    for name in ("workers", "vec_envs", "rollout", "raw_steps"):
        v = getattr(cfg, name)
        if v is not None and v < 1:
            raise UserError(f"--{name.replace('_', '-')} {v}: expected a positive number")
    torch.set_num_threads(1)
    if cfg.seeds < 0:
        raise UserError(f"--seeds {cfg.seeds}: expected 0 (single runs) or more")
    if cfg.seeds:
        return bench_seeds(cfg)
    results = []
    print(
        f"{'env':<28} {'algo':<6} {'envs':>5} {'batch':>6} {'raw env/s':>10} {'train/s':>8} {'env wait':>9} "
        f"{'act+buf':>8} {'update':>7} {'learner':>8}"
    )
    for env_id in cfg.envs:
        env = env_options(env_id)
        raws: dict[int, float] = {}
        for algo in cfg.algos:
            t = train_sps(env, algo, cfg)
            if t["envs"] not in raws:  # the raw loop with the same environments and workers
                raws[t["envs"]] = raw_env_sps(env, t["envs"], cfg.workers, cfg.raw_steps, cfg.seed)
            raw = raws[t["envs"]]
            row = {
                "env": env_id,
                "algo": algo,
                "workers": cfg.workers,
                "raw_sps": raw,
                **t,
                "learner_share": 1.0 - t["train_sps"] / raw,
            }
            results.append(row)
            print(
                f"{env_id:<28} {algo:<6} {t['envs']:>5} {t['batch']:>6} {raw:>10.0f} {t['train_sps']:>8.0f} "
                f"{100 * t['env_share']:>8.0f}% {100 * t['act_share']:>7.0f}% {100 * t['update_share']:>6.0f}% "
                f"{100 * row['learner_share']:>7.0f}%",
                flush=True,
            )
    if cfg.json_out is not None:
        cfg.json_out.parent.mkdir(parents=True, exist_ok=True)
        cfg.json_out.write_text(json.dumps(results, indent=2) + "\n")
    return results
