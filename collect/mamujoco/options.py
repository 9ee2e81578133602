"""The options of the mamujoco/... environments (``MamujocoOptions``), importable without MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import tyro

from ma2cl.collect.options import EnvOptions


@dataclass
class MamujocoOptions(EnvOptions):
    """mamujoco/<Scenario>-<layout>: Gymnasium-Robotics Multi-Agent MuJoCo, one agent per joint group."""

    env: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV")] = "mamujoco/HalfCheetah-6x1"
    """Environment id: mamujoco/<Scenario>-<layout> (or drones/..., whose options differ: `ENV --help`)."""
    agent_obsk: int = 1
    """Observation depth: joints up to this many hops away are observed."""
    agent_id: bool = True
    """Append a one-hot agent id to each observation."""
    obs_norm: bool = False
    """Running observation normalisation (statistics stored with datasets and policies)."""
