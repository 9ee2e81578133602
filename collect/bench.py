"""Environment speed next to a bare simulator loop: ``ma2cl bench env``.

    ma2cl bench env drones/flock --obs kin --act rpm --agents 4 --steps 2000 --json

The environment is stepped with zero actions (drones: hover rpm, or hold position under the PID)
so that it runs the same physics as the family's bare loop (``BareLoop`` in the family module: for
drones the same bodies, forces and stepping at hover rpm with no environment logic). Episode
resets are included in the environment's time. The two loops run interleaved in the same process,
``--block`` steps of one, then ``--block`` steps of the other, each clocked on its own: both see
the same machine at every moment, so the ratio holds steady where a shared machine's speed drifts
by tens of percent within a minute. Each of ``--repeats`` measurements times ``--steps`` steps of
each loop; rates and the ratio env / bare are the medians over the repeats.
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
    """Measurements of ``steps`` steps of each loop; the medians are reported."""
    block: int = 25
    """Steps of one loop before switching to the other."""
    cpu_time: bool = False
    """Measure this process's CPU time instead of wall time (steadier on a shared machine)."""
    json: bool = False
    """Print one JSON object instead of a readable line."""


class EnvLoop:
    """``make_env(cfg)`` stepped with zero actions, resetting (seed + k) when an episode ends."""

    def __init__(self, cfg: EnvConfig, seed: int):
        self.env = make_env(cfg)
        spec = self.env.spec
        shape = (spec.n_agents,) if spec.act_kind == "discrete" else (spec.n_agents, spec.act_size)
        self.actions = np.zeros(shape, dtype=np.int64 if spec.act_kind == "discrete" else np.float32)
        self.seed, self.episode = seed, 0
        self.env.reset(seed)

    def run(self, steps: int) -> None:
        env, actions = self.env, self.actions
        for _ in range(steps):
            step = env.step(actions)
            if step.terminated or step.truncated:
                self.episode += 1
                env.reset(self.seed + self.episode)

    def close(self) -> None:
        self.env.close()


def interleaved_rates(a, b, steps: int, block: int, clock) -> tuple[float, float]:
    """Steps/s of loops ``a`` and ``b`` (objects with ``run(steps)``), run alternately ``block``
    steps at a time until each has run ``steps``, each timed on its own."""
    time_a = time_b = 0.0
    done = 0
    while done < steps:
        k = min(block, steps - done)
        t0 = clock()
        a.run(k)
        t1 = clock()
        b.run(k)
        t2 = clock()
        time_a += t1 - t0
        time_b += t2 - t1
        done += k
    return steps / time_a, steps / time_b


def bench_env(cfg: EnvBenchConfig) -> dict:
    """Measure and print; returns {env, steps_per_s, bare_steps_per_s, ratio, ...}."""
    if cfg.steps < 1 or cfg.repeats < 1 or cfg.block < 1:
        raise UserError(f"--steps {cfg.steps} / --repeats {cfg.repeats} / --block {cfg.block}: "
                        f"expected positive integers")
    family = _family(cfg.env.env)
    if not hasattr(family, "BareLoop"):
        raise UserError(f"environment family of '{cfg.env.env}' has no bare loop to compare with")
    extra = {"zero_actions": True} if "zero_actions" in inspect.signature(family.BareLoop).parameters else {}
    clock = time.process_time if cfg.cpu_time else time.perf_counter
    env_loop, bare_loop = EnvLoop(cfg.env, cfg.seed), family.BareLoop(cfg.env, cfg.seed, **extra)
    try:
        env_loop.run(5)  # warm caches outside the timed loops
        bare_loop.run(5)
        rates = [interleaved_rates(env_loop, bare_loop, cfg.steps, cfg.block, clock) for _ in range(cfg.repeats)]
    finally:
        env_loop.close()
        bare_loop.close()
    env_rates, bare_rates = [e for e, _ in rates], [b for _, b in rates]
    steps_per_s, bare = statistics.median(env_rates), statistics.median(bare_rates)
    result = {
        "env": cfg.env.env, "obs": cfg.env.obs, "act": cfg.env.act, "agents": cfg.env.agents,
        "steps": cfg.steps, "repeats": cfg.repeats, "block": cfg.block, "clock": "cpu" if cfg.cpu_time else "wall",
        "steps_per_s": round(steps_per_s, 1), "bare_steps_per_s": round(bare, 1),
        "ratio": round(statistics.median(e / b for e, b in rates), 3),
        "env_rates": [round(e, 1) for e in env_rates], "bare_rates": [round(b, 1) for b in bare_rates],
    }
    if cfg.json:
        print(json.dumps(result))
    else:
        print(f"{cfg.env.env}: {steps_per_s:.0f} steps/s, bare loop {bare:.0f} steps/s, "
              f"ratio {result['ratio']:.2f} (median of {cfg.repeats} x {cfg.steps} steps interleaved "
              f"every {cfg.block}, {'CPU' if cfg.cpu_time else 'wall'} time)")
    return result
