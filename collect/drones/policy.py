"""A scripted behaviour policy for data collection: a formation controller over the PID mode.

Formation (the task's intended behaviour; drone 0 leads):
  flock:            the leader flies to the task target p; drone i keeps station ``spacing`` metres
                    along +x from drone i-1 (same y and z: good for both reward variants).
  leader_follower:  the leader flies to p; the followers keep slots on a horizontal ring of radius
                    ``spacing`` around the leader, at its height.
Every goal is pushed away from teammates closer than 0.18 m (collision avoidance).
Exploration, all scaled by ``noise`` (0 = the clean formation controller, deterministic):
  per episode  the leader's goal is p + noise * U(-1, 1) * (0.5, 0.5, 0.3) m and the spacing is
               drawn from [0.2, 0.4] m;
  per step     each drone's goal wanders by a random walk (AR(1), stationary std 0.15 m * noise)
               and Gaussian noise of std ``noise`` is added to the action before clipping
               (rpm mode: to the PID target in units of 0.1 m, plus 0.2 * noise on each motor).
Action modes: pid -> a = (goal - position) / 0.1 m; vel -> a = (goal - position) / (1 s * 0.25 m/s);
rpm -> the policy runs its own cascaded PID toward (position + a step clipped to 5 cm in x and y,
       10 cm in z) and
expresses the motor speeds as rpm actions a = (rpm / hover_rpm - 1) / 0.05, desaturated so that
the narrow +-5% range keeps the attitude torques and gives up collective thrust first.
"""

from __future__ import annotations

import numpy as np

from ma2cl.collect.drones import tasks
from ma2cl.collect.drones import vehicle as v
from ma2cl.collect.drones.control import CascadedPID, rpy_to_matrix
from ma2cl.collect.drones.env import PID_ACTION_SCALE, RPM_ACTION_SCALE, SPEED_LIMIT
from ma2cl.core.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError

AVOID_RADIUS = 0.18
"""m: goals are pushed away from teammates closer than this (below the smallest formation spacing,
0.2 m; the drones' collision cylinders have radius 0.06 m)."""
RPM_MOTOR_NOISE = 0.2
"""In rpm mode the action noise acts on the PID target (in units of 0.1 m); the motors get this
fraction of it on top (independent motor noise of the full size tips the drones over)."""
WANDER_DECAY = 0.95
WANDER_STD = 0.15
"""Stationary std (m) of the goal random walk at noise = 1."""


def desaturate(a: np.ndarray) -> np.ndarray:
    """a: [N, 4] rpm actions, possibly outside [-1, 1] -> inside, keeping the differences between
    motors (the attitude torques) and giving up collective thrust first, as flight controllers do:
    the differences are scaled down only if their span alone exceeds the range."""
    mean = a.mean(axis=1, keepdims=True)
    diff = a - mean
    half_span = np.abs(diff).max(axis=1, keepdims=True)
    diff *= np.minimum(1.0, 1.0 / np.maximum(half_span, 1e-12))
    half_span = np.minimum(half_span, 1.0)
    return np.clip(mean, -1.0 + half_span, 1.0 - half_span) + diff


RPM_TARGET_STEP = np.array([0.05, 0.05, 0.1])
"""In rpm mode the PID target is at most this far from the drone (m, x y z): the +-5% rpm range
leaves little torque, and gentler tilt commands keep the attitude loop out of saturation."""


class ScriptedPolicy:
    """Formation flight with tunable noise for any drones TeamSpec (act pid, vel or rpm); a
    ``BehaviourPolicy`` (``ma2cl.collect.policies``): ``--policy scripted``."""

    def __init__(self, spec: TeamSpec, noise: float, seed: int):
        task = spec.env_id.split("/", 1)[-1]
        if not spec.env_id.startswith("drones/") or task not in tasks.TASKS:
            raise UserError(
                f"--policy scripted: environment '{spec.env_id}' is not a drones task "
                f"(expected drones/flock or drones/leader_follower)"
            )
        if not np.isfinite(noise) or noise < 0:
            raise UserError(f"--noise {noise}: expected a finite number >= 0 (the scripted policy's exploration noise)")
        self.spec, self.task, self.noise = spec, task, float(noise)
        self.act_mode = spec.options.get("act", "pid")
        self.n = spec.n_agents
        self.rng = np.random.default_rng(seed)
        self.pid = CascadedPID(self.n, 1.0 / spec.control_hz)
        self.goal_offset = np.zeros(3)
        self.spacing = 0.3
        self.wander = np.zeros((self.n, 3))

    def reset(self, step: TeamStep, seed: int | None = None) -> None:
        """Start of an episode: reseed with the episode's ``seed`` (None: continue the generator),
        draw its exploration parameters and start a fresh controller."""
        if seed is not None:
            self.rng = np.random.default_rng(int(seed))
        self.pid = CascadedPID(self.n, 1.0 / self.spec.control_hz)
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
        return goal + self.avoidance(pos)

    @staticmethod
    def avoidance(pos: np.ndarray) -> np.ndarray:
        """[N, 3] goal offsets pushing each drone away from teammates within AVOID_RADIUS:
        sum over them of the unit vector away times (AVOID_RADIUS - distance)."""
        diff = pos[:, None, :] - pos[None, :, :]  # [i, j]: x_i - x_j
        dist = np.sqrt((diff * diff).sum(axis=2)) + np.eye(pos.shape[0]) * 1e9
        push = np.maximum(AVOID_RADIUS - dist, 0.0) / np.maximum(dist, 1e-6)
        return (diff * push[:, :, None]).sum(axis=1)

    def act(self, step: TeamStep) -> np.ndarray:
        """Actions [N, A] float32 in [-1, 1] for the current step (reads step.labels)."""
        pos = step.labels["position"].astype(np.float64)
        shock = self.rng.standard_normal((self.n, 3)) * (WANDER_STD * np.sqrt(1 - WANDER_DECAY**2))
        self.wander = WANDER_DECAY * self.wander + self.noise * shock
        error = self.goals(pos) + self.wander - pos
        if self.act_mode == "pid":
            a = error / PID_ACTION_SCALE + self.noise * self.rng.standard_normal((self.n, 3))
        elif self.act_mode == "vel":
            a = error / SPEED_LIMIT + self.noise * self.rng.standard_normal((self.n, 3))
        elif self.act_mode == "rpm":
            rpy = step.labels["attitude"].astype(np.float64)
            offset = np.clip(error / PID_ACTION_SCALE + self.noise * self.rng.standard_normal((self.n, 3)), -1, 1)
            rpm = self.pid.rpm(
                pos, rpy_to_matrix(rpy), rpy, step.labels["velocity"].astype(np.float64), pos + RPM_TARGET_STEP * offset
            )
            a = desaturate((rpm / v.HOVER_RPM - 1.0) / RPM_ACTION_SCALE)
            a += (RPM_MOTOR_NOISE * self.noise) * self.rng.standard_normal((self.n, 4))
        else:
            raise UserError(f"--act {self.act_mode}: the scripted policy flies pid, vel or rpm actions")
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def describe(self) -> dict:
        """What a dataset records as its behaviour policy."""
        return {"name": "scripted", "noise": self.noise}
