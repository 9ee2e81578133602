"""Adapter steps/s next to the raw Gymnasium-Robotics ``parallel_env`` loop, for every MaMuJoCo id.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_env_mamujoco.py [--steps 3000] [--repeats 3] [--ids ...]

Both loops step random actions (drawn before timing) on one core and reset when an episode ends;
the adapter loop includes everything a TeamStep carries (padded obs with ids, global state, labels).
The machine is shared, so the loops are timed by this process's CPU time (``--wall`` for wall
time), alternately, and each number is the best of ``--repeats`` runs. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from ma2cl.bench.env import bare_steps_per_s
from ma2cl.collect.mamujoco.env import ids, make
from ma2cl.collect.mamujoco.options import MamujocoOptions


def adapter_steps_per_s(cfg: MamujocoOptions, steps: int, seed: int, cpu_time: bool = False) -> float:
    clock = time.process_time if cpu_time else time.perf_counter
    env = make(cfg)
    spec = env.spec
    actions = np.random.default_rng(seed).uniform(-1, 1, size=(steps, spec.n_agents, spec.act_size)).astype(np.float32)
    env.reset(seed=seed)
    start = clock()
    for t in range(steps):
        step = env.step(actions[t])
        if step.terminated or step.truncated:
            env.reset()
    elapsed = clock() - start
    env.close()
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="steps per timed run")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per loop; the best is reported")
    parser.add_argument("--ids", nargs="*", default=None, help="environment ids (default: all)")
    parser.add_argument("--wall", action="store_true", help="time by wall clock instead of CPU time")
    parser.add_argument("--json", action="store_true", help="also print the rows as one JSON line")
    args = parser.parse_args()
    rows: list[dict] = []
    for env_id in args.ids or ids():
        cfg = MamujocoOptions(env=env_id)
        raw, ours = 0.0, 0.0
        for rep in range(args.repeats):  # alternate, so both loops see the same machine load
            raw = max(raw, bare_steps_per_s(cfg, args.steps, seed=rep, cpu_time=not args.wall))
            ours = max(ours, adapter_steps_per_s(cfg, args.steps, seed=rep, cpu_time=not args.wall))
        rows.append({"env": env_id, "raw_steps_per_s": raw, "adapter_steps_per_s": ours, "ratio": ours / raw})
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, 1 core per loop, "
        f"{'wall' if args.wall else 'CPU'} time, {args.steps} steps x best of {args.repeats}, "
        f"agent_obsk=1, agent_id on, obs_norm off\n"
    )
    print("| env | raw parallel_env steps/s | adapter steps/s | adapter / raw |")
    print("| --- | ---: | ---: | ---: |")
    for row in rows:
        name = row["env"].replace("|", "\\|")  # Markdown cells cannot hold a bare |
        print(f"| {name} | {row['raw_steps_per_s']:,.0f} | {row['adapter_steps_per_s']:,.0f} | {row['ratio']:.2f}x |")
    if args.json:
        print(json.dumps(rows))


if __name__ == "__main__":
    main()
