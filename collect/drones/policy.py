"""A scripted behaviour policy for data collection: a formation controller over the PID mode.

Formation (the task's intended behaviour; drone 0 leads):
  flock:            the leader flies to the task target p; drone i keeps station ``spacing`` metres
                    along +x from drone i-1 (same y and z: good for both reward variants).
  leader_follower:  the leader flies to p; the followers keep slots on a horizontal ring of radius
                    ``spacing`` around the leader, at its height.
Exploration, all scaled by ``noise`` (0 = the clean formation controller, deterministic):
  per episode  the leader's goal is p + noise * U(-1, 1) * (0.5, 0.5, 0.3) m and the spacing is
               drawn from [0.2, 0.4] m;
  per step     each drone's goal wanders by a random walk (AR(1), stationary std 0.15 m * noise)
               and Gaussian noise of std ``noise`` is added to the action before clipping.
Action modes: pid -> a = (goal - position) / 0.1 m; vel -> a = (goal - position) / (1 s * 0.25 m/s);
rpm -> the policy runs its own cascaded PID toward (position + the clipped 0.1 m step) and
expresses the motor speeds as rpm actions a = (rpm / hover_rpm - 1) / 0.05.
"""

from __future__ import annotations

import numpy as np

from ma2cl.collect.drones import tasks
from ma2cl.collect.drones import vehicle as v
from ma2cl.collect.drones.control import CascadedPID, rpy_to_matrix
from ma2cl.collect.drones.env import PID_ACTION_SCALE, RPM_ACTION_SCALE, SPEED_LIMIT
from ma2cl.collect.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError

WANDER_DECAY = 0.95
WANDER_STD = 0.15
"""Stationary std (m) of the goal random walk at noise = 1."""


class ScriptedPolicy:
    """Formation flight with tunable noise for any drones TeamSpec (act pid, vel or rpm)."""

    def __init__(self, spec: TeamSpec, noise: float, seed: int):
        task = spec.env_id.split("/", 1)[-1]
        if not spec.env_id.startswith("drones/") or task not in tasks.TASKS:
            raise UserError(f"ScriptedPolicy: environment '{spec.env_id}' is not a drones task "
                            f"(expected drones/flock or drones/leader_follower)")
        if not np.isfinite(noise) or noise < 0:
            raise UserError(f"ScriptedPolicy: noise {noise}: expected a finite number >= 0")
        self.spec, self.task, self.noise = spec, task, float(noise)
        self.act_mode = spec.options.get("act", "pid")
        self.n = spec.n_agents
        self.rng = np.random.default_rng(seed)
        self.pid = CascadedPID(self.n, 1.0 / spec.control_hz)
        self.goal_offset = np.zeros(3)
        self.spacing = 0.3
        self.wander = np.zeros((self.n, 3))

    def reset(self, step: TeamStep) -> None:
        """Start of an episode: draw its exploration parameters and clear the controller state."""
        self.pid.reset()
        self.goal_offset = self.noise * self.rng.uniform(-1, 1, 3) * np.array([0.5, 0.5, 0.3])
        self.spacing = float(self.rng.uniform(0.2, 0.4))
        self.wander = np.zeros((self.n, 3))

    def goals(self, pos: np.ndarray) -> np.ndarray:
        """pos: [N, 3] -> formation goals [N, 3] (before the random walk)."""
        goal = np.empty_like(pos)
        goal[0] = tasks.TARGET[self.task] + self.goal_offset
        goal[0, 2] = max(goal[0, 2], 0.2)
        if self.task == "flock":
            goal[1:] = pos[:-1] + np.array([self.spacing, 0.0, 0.0])
        else:
            angle = 2 * np.pi * np.arange(self.n - 1) / (self.n - 1)
            ring = self.spacing * np.stack([np.cos(angle), np.sin(angle), np.zeros(self.n - 1)], axis=1)
            goal[1:] = pos[0] + ring
        return goal

    def act(self, step: TeamStep) -> np.ndarray:
        """Actions [N, A] float32 in [-1, 1] for the current step (reads step.labels)."""
        pos = step.labels["position"].astype(np.float64)
        shock = self.rng.standard_normal((self.n, 3)) * (WANDER_STD * np.sqrt(1 - WANDER_DECAY**2))
        self.wander = WANDER_DECAY * self.wander + self.noise * shock
        error = self.goals(pos) + self.wander - pos
        if self.act_mode == "pid":
            a = error / PID_ACTION_SCALE
        elif self.act_mode == "vel":
            a = error / SPEED_LIMIT
        elif self.act_mode == "rpm":
            rpy = step.labels["attitude"].astype(np.float64)
            target = pos + np.clip(error, -PID_ACTION_SCALE, PID_ACTION_SCALE)
            rpm = self.pid.rpm(pos, rpy_to_matrix(rpy), rpy, step.labels["velocity"].astype(np.float64), target)
            a = (rpm / v.HOVER_RPM - 1.0) / RPM_ACTION_SCALE
        else:
            raise UserError(f"ScriptedPolicy: act mode {self.act_mode!r}: expected pid, vel or rpm")
        if self.noise > 0:
            a = a + self.noise * self.rng.standard_normal(a.shape)
        return np.clip(a, -1.0, 1.0).astype(np.float32)
