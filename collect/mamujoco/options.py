"""The options of the mamujoco/... environments (``MamujocoOptions``), importable without MuJoCo."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import tyro

from ma2cl.collect.options import EnvOptions
from ma2cl.core.errors import UserError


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
    """Removed: running observation normalisation, whose statistics were never saved with policies nor used in
    evaluation. Only false is accepted (the field stays so that saved configs load)."""

    def __post_init__(self) -> None:
        if self.obs_norm:
            raise UserError(
                "--obs-norm: removed (its running statistics were never saved with policies nor used "
                "in evaluation); drop the flag, or set obs_norm to false in the config"
            )
        super().__post_init__()
