"""Adapter steps/s next to the raw Gymnasium-Robotics ``parallel_env`` loop, for every MaMuJoCo id.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_env_mamujoco.py [--steps 3000] [--repeats 3] [--ids ...]

Both loops step random actions (drawn before timing) on one core and reset when an episode ends;
the adapter loop includes everything a TeamStep carries (padded obs with ids, global state, labels).
Each number is the best of ``--repeats`` runs (the machine is shared). Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from ma2cl.collect.mamujoco.env import bare_steps_per_s, ids, make
from ma2cl.collect.registry import EnvConfig


def adapter_steps_per_s(cfg: EnvConfig, steps: int, seed: int) -> float:
    env = make(cfg)
    spec = env.spec
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(steps, spec.n_agents, spec.act_size)).astype(np.float32)
    env.reset(seed=seed)
    start = time.perf_counter()
    for t in range(steps):
        step = env.step(actions[t])
        if step.terminated or step.truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per loop; the best is reported")
    parser.add_argument("--ids", nargs="*", default=None, help="environment ids (default: all)")
    parser.add_argument("--json", action="store_true", help="also print the rows as one JSON line")
    args = parser.parse_args()
    rows = []
    for env_id in args.ids or ids():
        cfg = EnvConfig(env=env_id)
        raw = max(bare_steps_per_s(cfg, args.steps, seed=r) for r in range(args.repeats))
        ours = max(adapter_steps_per_s(cfg, args.steps, seed=r) for r in range(args.repeats))
        rows.append({"env": env_id, "raw_steps_per_s": raw, "adapter_steps_per_s": ours, "ratio": ours / raw})
    print(f"machine: {platform.processor() or platform.machine()}, 1 core per loop, "
          f"{args.steps} steps x best of {args.repeats}, agent_obsk=1, agent_id on, obs_norm off\n")
    print("| env | raw parallel_env steps/s | adapter steps/s | adapter / raw |")
    print("| --- | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['env']} | {r['raw_steps_per_s']:,.0f} | {r['adapter_steps_per_s']:,.0f} | {r['ratio']:.2f}x |")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
