"""Drones environment speed next to the bare PyBullet loop: 2, 4, 8 drones x KIN/RGB x RPM/PID.

    OMP_NUM_THREADS=1 python bench/bench_env_drones.py [--kin-steps 2000] [--rgb-steps 100] [--repeats 5] [--cpu-time]

Prints a Markdown table (the one in docs/drones.md). Each cell is ``ma2cl bench env``
(``ma2cl.bench.env.bench_env``): the environment (zero actions, resets included) and the bare loop
(``ma2cl.bench.env.DronesBareLoop``: same bodies, forces, stepping and, for RGB, the same camera
images; no controller, observations or rewards) run interleaved in one process, 25 steps of one
then 25 of the other, each timed on its own; rates and ratio are medians over ``repeats`` such
measurements. Real time = steps/s / 48 Hz.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform

from ma2cl.bench.env import EnvBenchConfig, bench_env
from ma2cl.collect.registry import EnvConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kin-steps", type=int, default=2000)
    parser.add_argument("--rgb-steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--cpu-time", action="store_true", help="time this process's CPU time (shared machines)")
    args = parser.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
        f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
        f"{'CPU' if args.cpu_time else 'wall'} time\n"
    )
    print("| drones | obs | act | env steps/s | bare steps/s | ratio | env x real time |")
    print("| ---: | --- | --- | ---: | ---: | ---: | ---: |")
    for obs, act in (("kin", "rpm"), ("kin", "pid"), ("rgb", "rpm"), ("rgb", "pid")):
        for n in args.agents:
            cfg = EnvBenchConfig(
                env=EnvConfig("drones/flock", obs=obs, act=act, agents=n),
                steps=args.kin_steps if obs == "kin" else args.rgb_steps,
                repeats=args.repeats,
                cpu_time=args.cpu_time,
            )
            with contextlib.redirect_stdout(io.StringIO()):
                r = bench_env(cfg)
            print(
                f"| {n} | {obs} | {act} | {r['steps_per_s']:.0f} | {r['bare_steps_per_s']:.0f} | "
                f"{r['ratio']:.2f} | {r['steps_per_s'] / 48:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
