"""Environment speed next to a bare simulator loop: ``ma2cl bench env``.

    ma2cl bench env drones/flock --obs kin --act rpm --agents 4 --steps 2000 --json

The environment is stepped with zero actions (drones: hover rpm, or hold position under the PID)
so that it runs the same physics as the family's bare loop (``bare_steps_per_s`` in the family
module: for drones the same bodies, forces and stepping at hover rpm with no environment logic).
Episode resets are included in the environment's time. Environment and bare loop run
alternately ``repeats`` times; the medians of their rates are reported, and ratio = the median
over repeats of env / bare of one repeat (a run and the bare run right after it see the same
machine, which on a shared machine makes the ratio steadier than a ratio of medians). Families
whose bare loop takes ``zero_actions`` / ``cpu_time`` keywords get them (zero actions always;
CPU time with ``--cpu-time``).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import statistics
import time
from typing import Annotated

import numpy as np
import tyro

from ma2cl.collect.registry import EnvConfig, _family, make_env
from ma2cl.core.errors import UserError


@dataclasses.dataclass
class EnvBenchConfig:
    """Environment steps/s next to a bare simulator loop."""

    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=EnvConfig)
    steps: int = 2000
    """Timed environment steps per repeat (the bare loop runs as many)."""
    seed: int = 0
    """Reset seed of the first episode (later episodes use seed + k)."""
    repeats: int = 3
    """Alternating environment / bare-loop measurements; the medians are reported."""
    cpu_time: bool = False
    """Measure this process's CPU time instead of wall time (steadier on a shared machine)."""
    json: bool = False
    """Print one JSON object instead of a readable line."""


def env_steps_per_s(cfg: EnvConfig, steps: int, seed: int, cpu_time: bool = False) -> float:
    """Steps per second of ``make_env(cfg)`` under zero actions, resets included."""
    clock = time.process_time if cpu_time else time.perf_counter
    env = make_env(cfg)
    try:
        spec = env.spec
        shape = (spec.n_agents,) if spec.act_kind == "discrete" else (spec.n_agents, spec.act_size)
        actions = np.zeros(shape, dtype=np.int64 if spec.act_kind == "discrete" else np.float32)
        env.reset(seed)
        for _ in range(5):  # warm caches outside the timed loop
            env.step(actions)
        episode = 0
        env.reset(seed)
        start = clock()
        for _ in range(steps):
            step = env.step(actions)
            if step.terminated or step.truncated:
                episode += 1
                env.reset(seed + episode)
        return steps / (clock() - start)
    finally:
        env.close()


def bench_env(cfg: EnvBenchConfig) -> dict:
    """Measure and print; returns {env, steps_per_s, bare_steps_per_s, ratio, ...}."""
    if cfg.steps < 1 or cfg.repeats < 1:
        raise UserError(f"--steps {cfg.steps} / --repeats {cfg.repeats}: expected positive integers")
    family = _family(cfg.env.env)
    if not hasattr(family, "bare_steps_per_s"):
        raise UserError(f"environment family of '{cfg.env.env}' has no bare loop to compare with")
    accepted = inspect.signature(family.bare_steps_per_s).parameters
    if cfg.cpu_time and "cpu_time" not in accepted:
        raise UserError(f"--cpu-time: the bare loop of '{cfg.env.env}' measures wall time only")
    extra = {k: val for k, val in (("zero_actions", True), ("cpu_time", cfg.cpu_time)) if k in accepted}
    env_rates, bare_rates = [], []
    for _ in range(cfg.repeats):
        env_rates.append(env_steps_per_s(cfg.env, cfg.steps, cfg.seed, cfg.cpu_time))
        bare_rates.append(float(family.bare_steps_per_s(cfg.env, cfg.steps, cfg.seed, **extra)))
    steps_per_s, bare = statistics.median(env_rates), statistics.median(bare_rates)
    result = {
        "env": cfg.env.env, "obs": cfg.env.obs, "act": cfg.env.act, "agents": cfg.env.agents,
        "steps": cfg.steps, "repeats": cfg.repeats, "clock": "cpu" if cfg.cpu_time else "wall",
        "steps_per_s": round(steps_per_s, 1), "bare_steps_per_s": round(bare, 1),
        "ratio": round(statistics.median(e / b for e, b in zip(env_rates, bare_rates)), 3),
        "env_rates": [round(e, 1) for e in env_rates], "bare_rates": [round(b, 1) for b in bare_rates],
    }
    if cfg.json:
        print(json.dumps(result))
    else:
        print(f"{cfg.env.env}: {steps_per_s:.0f} steps/s, bare loop {bare:.0f} steps/s, "
              f"ratio {result['ratio']:.2f} (median of {cfg.repeats} x {cfg.steps} steps, "
              f"{'CPU' if cfg.cpu_time else 'wall'} time)")
    return result
