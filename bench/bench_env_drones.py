"""Drones environment speed next to the bare PyBullet loop: 2, 4, 8 drones x KIN/RGB x RPM/PID.

    OMP_NUM_THREADS=1 python bench/bench_env_drones.py [--kin-steps 2000] [--rgb-steps 100] [--repeats 5] [--cpu-time]

Prints a Markdown table (the one in docs/drones.md). Each cell is ``ma2cl bench env``: the
environment (zero actions, resets included) and the bare loop (``ma2cl.collect.drones.env.BareLoop``:
same bodies, forces, stepping and, for RGB, the same camera images; no controller, observations
or rewards) run interleaved in one process, 25 steps of one then 25 of the other, each timed on
its own; rates and ratio are medians over ``repeats`` such measurements. Real time = steps/s /
48 Hz. The rows ``pid (vectorised)`` force the NumPy controller at every team size (the
environment runs the plain-float one up to ``control.SCALAR_MAX_DRONES`` drones).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import platform

from ma2cl.collect.drones import control
from ma2cl.collect.bench import EnvBenchConfig, bench_env
from ma2cl.collect.registry import EnvConfig


@contextlib.contextmanager
def vectorised_pid(enabled: bool):
    """Controllers built inside run the vectorised NumPy path whatever the team size."""
    saved = control.SCALAR_MAX_DRONES
    control.SCALAR_MAX_DRONES = 0 if enabled else saved
    try:
        yield
    finally:
        control.SCALAR_MAX_DRONES = saved


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kin-steps", type=int, default=2000)
    parser.add_argument("--rgb-steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--agents", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--cpu-time", action="store_true", help="time this process's CPU time (shared machines)")
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, "
          f"{'CPU' if args.cpu_time else 'wall'} time\n")
    print("| drones | obs | act | env steps/s | bare steps/s | ratio | env x real time |")
    print("| ---: | --- | --- | ---: | ---: | ---: | ---: |")
    rows = (("kin", "rpm", False), ("kin", "pid", False), ("kin", "pid", True), ("rgb", "rpm", False),
            ("rgb", "pid", False))
    for obs, act, vectorised in rows:
        for n in args.agents:
            cfg = EnvBenchConfig(env=EnvConfig("drones/flock", obs=obs, act=act, agents=n),
                                 steps=args.kin_steps if obs == "kin" else args.rgb_steps, repeats=args.repeats,
                                 cpu_time=args.cpu_time)
            with contextlib.redirect_stdout(io.StringIO()), vectorised_pid(vectorised):
                r = bench_env(cfg)
            label = f"{act} (vectorised)" if vectorised else act
            print(f"| {n} | {obs} | {label} | {r['steps_per_s']:.0f} | {r['bare_steps_per_s']:.0f} | "
                  f"{r['ratio']:.2f} | {r['steps_per_s'] / 48:.1f} |", flush=True)


if __name__ == "__main__":
    main()
