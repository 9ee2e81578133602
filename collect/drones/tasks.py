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
    """The individual rewards of one task and variant for N drones, the one implementation of the
    formulas above: per drone a precomputed list of terms (drone, partner drone or the target, axis
    weights), r_i = -sum weight (x_i[axis] - x_j[axis])^2, evaluated on plain floats, which at 2-8
    drones costs less than any NumPy form (each NumPy call's fixed cost is about what this whole
    loop costs). The environment calls ``of_flat`` on the simulator's state list."""

    def __init__(self, task: str, variant: str, n: int):
        self.n = n
        self.terms: list[tuple[int, int, tuple[tuple[int, float], ...]]] = []
        """Per drone i: (i, j, ((axis, weight), ...)) for r_i = -sum weight (x_i[axis] - x_j[axis])^2,
        j = -1 for the target p."""
        self.target = TARGET[task].tolist()
        self.terms.append((0, -1, ((0, 1.0), (1, 1.0), (2, 1.0))))
        for i in range(1, n):
            if task == "flock":
                self.terms.append((i, i - 1, ((1 if variant == "paper" else 2, 1.0),)))
            elif variant == "paper":
                self.terms.append((i, 0, ((0, 1.0 / n), (1, 1.0 / n), (2, 1.0 / n))))
            else:
                self.terms.append((i, 0, ((2, 1.0 / n),)))
        self._flat_stride: int | None = None
        self._flat_terms: list[tuple[tuple[int, int, float, float], ...]] = []

    def __call__(self, pos: np.ndarray) -> tuple[np.ndarray, float]:
        """pos: [N, 3] -> ([N] individual rewards (float64), team reward = their sum)."""
        return self.of_flat(np.asarray(pos, dtype=np.float64).reshape(-1).tolist(), 3)

    def of_flat(self, flat: list[float], stride: int) -> tuple[np.ndarray, float]:
        """The same from a flat list with drone i's position at flat[i * stride:][0:3] (the
        simulator's ``kin_list``, stride 12), without converting it."""
        if self._flat_stride != stride:  # the terms with flat offsets (drone * stride + axis)
            self._flat_terms = [
                tuple(
                    (i * stride + axis, -1 if j < 0 else j * stride + axis, self.target[axis], weight)
                    for axis, weight in axes
                )
                for i, j, axes in self.terms
            ]
            self._flat_stride = stride
        out = []
        for axes in self._flat_terms:
            s = 0.0
            for a, b, target, weight in axes:  # b < 0: the target point's coordinate
                d = flat[a] - (target if b < 0 else flat[b])
                s += weight * (d * d)
            out.append(-s)
        return np.array(out), sum(out)
