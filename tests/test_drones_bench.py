"""The environment and collection benchmarks (ma2cl.bench): command-line parsing and tiny runs."""

import json

import numpy as np
import pytest

from ma2cl.bench.env import EnvBenchConfig, bench_env
from ma2cl.collect.registry import EnvConfig
from ma2cl.core.config import parse
from ma2cl.core.errors import UserError


def test_bench_command_line_parses_env_options_without_prefix():
    cfg = parse(
        EnvBenchConfig,
        ["drones/leader_follower", "--obs", "kin", "--act", "rpm", "--agents", "3", "--steps", "50", "--json"],
        prog="ma2cl bench env",
    )
    parsed = (cfg.env.env, cfg.env.act, cfg.env.agents, cfg.steps, cfg.json)
    assert parsed == ("drones/leader_follower", "rpm", 3, 50, True)


def test_bench_env_reports_env_and_bare_rates(capsys):
    cfg = parse(
        EnvBenchConfig,
        [
            "drones/flock",
            "--act",
            "rpm",
            "--agents",
            "2",
            "--steps",
            "60",
            "--repeats",
            "1",
            "--episode-steps",
            "25",
            "--json",
        ],
        prog="ma2cl bench env",
    )
    result = bench_env(cfg)
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == result
    assert result["steps_per_s"] > 0 and result["bare_steps_per_s"] > 0
    assert abs(result["ratio"] - result["steps_per_s"] / result["bare_steps_per_s"]) < 0.01


def test_bench_env_ratio_is_the_median_of_the_per_repeat_ratios(capsys):
    cfg = parse(
        EnvBenchConfig,
        ["drones/flock", "--act", "rpm", "--agents", "2", "--steps", "40", "--repeats", "3", "--episode-steps", "25"],
        prog="ma2cl bench env",
    )
    result = bench_env(cfg)
    env, bare = result["env_rates"], result["bare_rates"]
    assert len(env) == len(bare) == 3
    pairs = sorted(e / b for e, b in zip(env, bare))
    assert abs(result["ratio"] - pairs[1]) < 2e-3
    assert result["steps_per_s"] == sorted(env)[1] and result["bare_steps_per_s"] == sorted(bare)[1]


def test_interleaved_rates_alternate_blocks_and_time_each_loop_on_its_own():
    from ma2cl.bench.env import interleaved_rates

    now = [0.0]
    order = []

    class Loop:
        def __init__(self, name, cost):
            self.name, self.cost, self.steps = name, cost, 0

        def run(self, steps):
            order.append((self.name, steps))
            self.steps += steps
            now[0] += self.cost * steps

    a, b = Loop("a", 2.0), Loop("b", 0.5)
    rate_a, rate_b = interleaved_rates(a, b, steps=10, block=4, clock=lambda: now[0])
    assert order == [("a", 4), ("b", 4), ("a", 4), ("b", 4), ("a", 2), ("b", 2)]
    assert a.steps == b.steps == 10
    assert (rate_a, rate_b) == (0.5, 2.0)


def test_bare_steps_per_s_runs_the_raw_mamujoco_loop_through_resets():
    from ma2cl.bench.env import bare_steps_per_s

    rate = bare_steps_per_s(EnvConfig(env="mamujoco/Hopper-3x1"), steps=200, seed=0)  # Hopper falls: resets
    assert rate > 0 and np.isfinite(rate)
    with pytest.raises(UserError, match="layout"):
        bare_steps_per_s(EnvConfig(env="mamujoco/Hopper-2x1"), steps=10, seed=0)


def test_drones_bare_loop_flies_the_environment_world_at_hover():
    # the hover wrench holds the drones where they start (what makes the bare loop comparable)
    from ma2cl.bench.env import DronesBareLoop
    from ma2cl.collect.drones import vehicle as v

    loop = DronesBareLoop(EnvConfig("drones/flock", act="rpm", agents=3))
    try:
        loop.run(48)
        loop.world.read_state()
        assert loop.world.n == 3 and loop.t == 48
        np.testing.assert_allclose(loop.world.pos, v.start_positions(3), atol=1e-6)
        loop.calls = [(body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]) for body, _, _ in loop.calls]
        loop.run(6)  # 0.125 s without thrust: a free fall of g t^2 / 2 = 7.7 cm
        loop.world.read_state()
        np.testing.assert_allclose(v.START_Z - loop.world.pos[:, 2], v.G * 0.125**2 / 2, rtol=0.05)
    finally:
        loop.close()


def test_bench_env_refuses_a_family_without_a_bare_loop(monkeypatch):
    from ma2cl.bench import env as bench

    monkeypatch.delitem(bench.BARE_LOOPS, "drones")
    with pytest.raises(UserError, match="'drones' of 'drones/flock' has no bare loop"):
        bench_env(EnvBenchConfig(env=EnvConfig("drones/flock", agents=2), steps=5, repeats=1))


def test_one_worker_collect_loop_times_writing_apart_from_stepping(tmp_path):
    from ma2cl.bench.collect import one_worker_rates
    from ma2cl.collect.collector import CollectConfig

    cfg = CollectConfig(env=EnvConfig("drones/flock", agents=2, episode_steps=12), policy="scripted", episodes=2)
    collect_rate, step_rate = one_worker_rates(cfg, tmp_path / "shard-00-000.h5")
    assert 0 < collect_rate < step_rate  # writing took some of the loop's time
    assert (tmp_path / "shard-00-000.h5").stat().st_size > 0
