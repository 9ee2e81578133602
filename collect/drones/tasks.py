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


class RewardFunction:
    """The individual rewards of one task and variant for N drones, as one quadratic form:
    r = -(((M @ x - q) ** 2) @ S) with x the flattened positions [3N], M [3N, 3N] the weighted
    differences each reward squares, q the weighted target, and S [3N, N] summing each drone's
    three terms (plus a column for the team sum). Same numbers as ``individual_rewards``, in four
    NumPy operations."""

    def __init__(self, task: str, variant: str, n: int):
        weights = np.zeros((n, 3))  # per drone and axis: the weight of the squared difference
        diff = np.zeros((n, n))  # row i: which positions drone i's difference combines
        diff[0, 0] = 1.0
        weights[0] = 1.0
        for i in range(1, n):
            diff[i, i] = 1.0
            if task == "flock":
                diff[i, i - 1] = -1.0
                weights[i, 1 if variant == "paper" else 2] = 1.0
            else:
                diff[i, 0] = -1.0
                if variant == "paper":
                    weights[i] = 1.0 / n
                else:
                    weights[i, 2] = 1.0 / n
        root = np.sqrt(weights).reshape(-1)  # [3N]
        self.m = root[:, None] * np.kron(diff, np.eye(3))
        q = np.zeros((n, 3))
        q[0] = TARGET[task]
        self.q = root * q.reshape(-1)
        s = -np.kron(np.eye(n), np.ones((3, 1)))
        self.s = np.concatenate([s, s.sum(axis=1, keepdims=True)], axis=1)  # last column: the team sum
        self.n = n

    def __call__(self, pos: np.ndarray) -> tuple[np.ndarray, float]:
        """pos: [N, 3] -> ([N] individual rewards (float64), team reward = their sum)."""
        d = self.m @ pos.reshape(-1) - self.q
        out = (d * d) @ self.s
        return out[: self.n], float(out[self.n])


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
