"""Environment ids and options: ``make_env(EnvConfig)`` builds any registered TeamEnv.

Ids: ``drones/flock``, ``drones/leader_follower`` (our PyBullet MAQC simulator) and
``mamujoco/<Scenario>-<layout>`` (Gymnasium-Robotics Multi-Agent MuJoCo).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Annotated, Callable, Literal

import tyro

from ma2cl.collect.env import TeamEnv
from ma2cl.core.errors import UserError


@dataclass
class EnvConfig:
    """Which environment to build, and its options (each names the family it applies to)."""

    env: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV")] = "drones/flock"
    """Environment id: drones/flock, drones/leader_follower or mamujoco/<Scenario>-<layout>."""
    obs: Literal["kin", "rgb"] = "kin"
    """(drones) Observations: kin = 12-d kinematic state, rgb = 64x48x4 onboard camera."""
    act: Literal["rpm", "pid", "vel"] = "pid"
    """(drones) Actions: rpm = 4 motor speeds, pid = 3-d position offset tracked by PID, vel = velocity."""
    agents: int = 4
    """(drones) Number of drones (>= 2)."""
    episode_steps: int = 0
    """Episode step limit; 0 = the family default (drones 240 = 5 s at 48 Hz, mamujoco 1000)."""
    reward: Literal["paper", "original"] = "paper"
    """(drones) Reward formulas: paper = MA2CL appendix (lateral y, its targets), original = height z."""
    random_init: bool = False
    """(drones) Randomise initial positions (seeded); off = the published start positions."""
    physics_hz: int = 240
    """(drones) Physics rate."""
    control_hz: int = 48
    """(drones) Control (environment step) rate; physics_hz must be a multiple."""
    ground_effect: bool = False
    """(drones) Model ground effect."""
    drag: bool = False
    """(drones) Model rotor drag."""
    downwash: bool = False
    """(drones) Model downwash from drones above."""
    rgb_fourth: Literal["depth", "alpha"] = "depth"
    """(drones, rgb) Fourth image channel: normalised depth, or pybullet's constant alpha."""
    frame_every: int = 1
    """(drones, rgb) Refresh camera frames every this many control steps."""
    agent_obsk: int = 1
    """(mamujoco) Observation depth: joints up to this many hops away are observed."""
    agent_id: bool = True
    """(mamujoco) Append a one-hot agent id to each observation."""
    obs_norm: bool = False
    """(mamujoco) Running observation normalisation (statistics stored with datasets and policies)."""


Builder = Callable[[EnvConfig], TeamEnv]

# family prefix -> module that defines ``make(cfg) -> TeamEnv`` and ``ids() -> list[str]``
FAMILIES = {
    "drones": "ma2cl.collect.drones.env",
    "mamujoco": "ma2cl.collect.mamujoco.env",
}


def _family(env_id: str):
    family = env_id.split("/", 1)[0]
    if "/" not in env_id or family not in FAMILIES:
        raise UserError(f"unknown environment id '{env_id}': expected one of "
                        f"{', '.join(f + '/...' for f in FAMILIES)} (e.g. drones/flock, mamujoco/HalfCheetah-6x1)")
    try:
        return importlib.import_module(FAMILIES[family])
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("ma2cl."):
            raise UserError(f"environment family '{family}' is not available in this version") from None
        raise


def make_env(cfg: EnvConfig) -> TeamEnv:
    """Build the environment ``cfg.env`` with its options."""
    return _family(cfg.env).make(cfg)


def env_ids() -> list[str]:
    out = []
    for family in FAMILIES:
        try:
            out += _family(family + "/x").ids()
        except UserError:
            pass
    return out
