"""The environment benchmark: command-line parsing and a tiny run."""

import json

from ma2cl.collect.bench import EnvBenchConfig, bench_env
from ma2cl.core.config import parse


def test_bench_command_line_parses_env_options_without_prefix():
    cfg = parse(EnvBenchConfig, ["drones/leader_follower", "--obs", "kin", "--act", "rpm", "--agents", "3",
                                 "--steps", "50", "--json"], prog="ma2cl bench env")
    assert (cfg.env.env, cfg.env.act, cfg.env.agents, cfg.steps, cfg.json) == ("drones/leader_follower", "rpm", 3, 50, True)


def test_bench_env_reports_env_and_bare_rates(capsys):
    cfg = parse(EnvBenchConfig, ["drones/flock", "--act", "rpm", "--agents", "2", "--steps", "60",
                                 "--repeats", "1", "--episode-steps", "25", "--json"], prog="ma2cl bench env")
    result = bench_env(cfg)
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed == result
    assert result["steps_per_s"] > 0 and result["bare_steps_per_s"] > 0
    assert abs(result["ratio"] - result["steps_per_s"] / result["bare_steps_per_s"]) < 0.01


def test_bench_env_ratio_is_the_median_of_the_per_repeat_ratios(capsys):
    cfg = parse(EnvBenchConfig, ["drones/flock", "--act", "rpm", "--agents", "2", "--steps", "40",
                                 "--repeats", "3", "--episode-steps", "25"], prog="ma2cl bench env")
    result = bench_env(cfg)
    env, bare = result["env_rates"], result["bare_rates"]
    assert len(env) == len(bare) == 3
    pairs = sorted(e / b for e, b in zip(env, bare))
    assert abs(result["ratio"] - pairs[1]) < 2e-3
    assert result["steps_per_s"] == sorted(env)[1] and result["bare_steps_per_s"] == sorted(bare)[1]


def test_interleaved_rates_alternate_blocks_and_time_each_loop_on_its_own():
    from ma2cl.collect.bench import interleaved_rates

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
