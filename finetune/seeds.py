"""Episode seeds for the training environments (NumPy only: worker processes unpickle it cheaply)."""

from __future__ import annotations

import numpy as np


class EpisodeSeeds:
    """Seed of env k's j-th episode, counting from episode ``offsets[k]`` (so a resumed run continues
    the same seed sequence). Picklable for worker processes; imports nothing heavy."""

    def __init__(self, base_seed: int, offsets: list[int]):
        self.base_seed, self.offsets = base_seed, list(offsets)

    def __call__(self, k: int, j: int) -> int:
        ss = np.random.SeedSequence([self.base_seed, k, j + self.offsets[k]])
        return int(ss.generate_state(1)[0] & 0x7FFFFFFF)
