"""Collection speed next to stepping alone, and 2 workers next to 1: ``ma2cl bench collect``.

    ma2cl bench collect drones/flock --policy scripted --episodes 6

One worker's loop (``ma2cl.collect.collector.collect_shard``: roll out each episode, append it to
the shard) runs in this process with a writer whose ``append`` is timed: collection rate = steps /
the loop's time; stepping-only rate = steps / (the loop's time minus the time in ``append``), i.e.
the rollouts alone (environment, policy, episode arrays). Both come from the same episodes in the
same process, so machine drift between two separate runs (tens of percent within a minute on a
shared machine) does not enter their ratio. Then ``collect`` runs with 2 worker processes on twice
as many episodes; its rate is the steps over the slowest worker's time (imports and environment
creation excluded, as for the one-worker loop).
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from ma2cl.collect.collector import CollectConfig, collect, collect_shard
from ma2cl.collect.drones.options import DronesOptions
from ma2cl.collect.policies import make_policy
from ma2cl.collect.registry import EnvOptions, make_env
from ma2cl.core.errors import UserError
from ma2cl.datasets.format import Episode
from ma2cl.datasets.writer import ShardWriter, shard_name


@dataclass
class CollectBenchConfig:
    """Collection steps/s (with writing) next to the environment's own stepping speed; 1 vs 2 workers."""

    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=DronesOptions)
    """Environment and its options."""
    policy: str = "random"
    """Behaviour policy (as for collect; its other options at collect's defaults)."""
    episodes: int = 8
    """Episodes per measurement (the 2-worker run collects twice as many)."""
    seed: int = 0
    """Base seed."""
    out: Path | None = None
    """Write the JSON result here too (default: only print it)."""


class TimedWriter:
    """A shard writer whose ``append`` time is summed in ``seconds``."""

    def __init__(self, writer: ShardWriter):
        self.writer, self.seconds = writer, 0.0

    def append(self, episode: Episode, index: int) -> None:
        start = time.perf_counter()
        self.writer.append(episode, index)
        self.seconds += time.perf_counter() - start


def one_worker_rates(cfg: CollectConfig, shard: Path) -> tuple[float, float]:
    """(collection steps/s with writing, stepping-only steps/s) of one worker's loop over episodes
    0..cfg.episodes-1 of ``cfg`` (env, policy, noise, seed), run in this process into ``shard``."""
    env = make_env(cfg.env)
    try:
        policy = make_policy(cfg.policy, env.spec, cfg.noise, cfg.deterministic)
        with ShardWriter(shard, env.spec) as shard_writer:
            writer = TimedWriter(shard_writer)
            start = time.perf_counter()
            steps = collect_shard(env, policy, writer, list(range(cfg.episodes)), cfg.seed)
            seconds = time.perf_counter() - start
    finally:
        env.close()
    return steps / seconds, steps / (seconds - writer.seconds)


def bench_collect(cfg: CollectBenchConfig) -> dict:
    """JSON: stepping-only steps/s, collection steps/s with 1 and 2 workers, and the ratios."""
    if cfg.episodes < 1:
        raise UserError(f"--episodes {cfg.episodes}: expected at least 1")
    result: dict = {"env": cfg.env.env, "policy": cfg.policy, "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory() as tmp:
        one = CollectConfig(env=cfg.env, policy=cfg.policy, episodes=cfg.episodes, seed=cfg.seed)
        result["collect_1w_steps_per_s"], result["step_only_steps_per_s"] = one_worker_rates(
            one, Path(tmp) / shard_name(0, 0)
        )
        run = collect(
            CollectConfig(
                env=cfg.env,
                policy=cfg.policy,
                episodes=2 * cfg.episodes,
                workers=2,
                seed=cfg.seed,
                out=Path(tmp) / "two_workers",
                progress=False,
            )
        )
        result["collect_2w_steps_per_s"] = run["steps"] / max(w["seconds"] for w in run["workers"])
        result["collect_2w_wall_steps_per_s"] = run["steps_per_s"]
    result["ratio_collect_to_step_only"] = result["collect_1w_steps_per_s"] / result["step_only_steps_per_s"]
    result["ratio_2w_to_1w"] = result["collect_2w_steps_per_s"] / result["collect_1w_steps_per_s"]
    text = json.dumps(result, indent=2)
    print(text)
    if cfg.out is not None:
        Path(cfg.out).write_text(text + "\n")
    return result
