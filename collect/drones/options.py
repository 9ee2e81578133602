"""The options and ids of the drones/... environments (``DronesOptions``), importable without PyBullet."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ma2cl.collect.drones.tasks import TASKS
from ma2cl.collect.options import EnvOptions


def ids() -> list[str]:
    """The drones/... environment ids, one per task."""
    return [f"drones/{t}" for t in TASKS]


@dataclass
class DronesOptions(EnvOptions):
    """drones/flock or drones/leader_follower: N quadcopters on PyBullet (MAQC)."""

    obs: Literal["kin", "rgb"] = "kin"
    """Observations: kin = 12-d kinematic state, rgb = 64x48x4 onboard camera."""
    act: Literal["rpm", "pid", "vel"] = "pid"
    """Actions: rpm = 4 motor speeds, pid = 3-d position offset tracked by PID, vel = velocity."""
    agents: int = 4
    """Number of drones (>= 2)."""
    reward: Literal["paper", "original"] = "paper"
    """Reward formulas: paper = MA2CL appendix (lateral y, its targets), original = height z."""
    random_init: bool = False
    """Randomise initial positions (seeded); off = the published start positions."""
    physics_hz: int = 240
    """Physics rate."""
    control_hz: int = 48
    """Control (environment step) rate; physics_hz must be a multiple."""
    physics_model: Literal["ours", "original"] = "ours"
    """Base physics: ours = net wrench at the centre of mass, URDF inertia, no damping (faster);
    original = the original simulator's per-link forces, cylinder inertia and Bullet's damping 0.04."""
    ground_effect: bool = False
    """Model ground effect."""
    drag: bool = False
    """Model rotor drag."""
    downwash: bool = False
    """Model downwash from drones above."""
    rgb_fourth: Literal["depth", "alpha"] = "depth"
    """(rgb) Fourth image channel: normalised depth, or pybullet's constant alpha."""
    frame_every: int = 1
    """(rgb) Refresh camera frames every this many control steps."""
