"""The two MAQC tasks and their reward formulas. Drone 0 is the leader (the paper's drone 1).

``paper`` (default; MA2CL appendix), with x_i the position of drone i and n the number of drones:

    flock:            r_0 = -||p - x_0||^2,   r_i = -(y_i - y_{i-1})^2             (i >= 1)
    leader_follower:  r_0 = -||p - x_0||^2,   r_i = -(1/n) ||x_i - x_0||^2         (i >= 1)

``original`` (the code of the original environment): height z in place of the lateral y, and in
leader_follower only the height difference to the leader counts:

    flock:            r_i = -(z_i - z_{i-1})^2
    leader_follower:  r_i = -(1/n) (z_i - z_0)^2

The appendix gives no numeric target p, so both variants use the original's: p = (0, 0, 1) for
flock and (0, 0, 0.5) for leader_follower. The team reward is the sum of the individual rewards.
"""

from __future__ import annotations

import numpy as np

TASKS = ("flock", "leader_follower")
REWARDS = ("paper", "original")
TARGET = {"flock": np.array([0.0, 0.0, 1.0]), "leader_follower": np.array([0.0, 0.0, 0.5])}
"""The leader's target point p per task."""


def individual_rewards(task: str, variant: str, pos: np.ndarray) -> np.ndarray:
    """pos: [N, 3] world positions -> [N] individual rewards (float64)."""
    n = pos.shape[0]
    out = np.empty(n)
    d = TARGET[task] - pos[0]
    out[0] = -(d @ d)
    if task == "flock":
        axis = 1 if variant == "paper" else 2
        out[1:] = -np.square(pos[1:, axis] - pos[:-1, axis])
    elif variant == "paper":
        out[1:] = -np.square(pos[1:] - pos[0]).sum(axis=1) / n
    else:
        out[1:] = -np.square(pos[1:, 2] - pos[0, 2]) / n
    return out
