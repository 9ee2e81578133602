"""Every seed a job derives from its ``--seed``, in one place, with the constants named.

NumPy only (no torch): worker processes receive :class:`EpisodeSeeds` and unpickle it cheaply.
Changing any constant here changes every dataset and run made with a given seed.
"""

from __future__ import annotations

import numpy as np

SEED_MASK = 0x7FFFFFFF
"""Environment seeds are non-negative 31-bit integers."""

COLLECTION_EPISODE_STRIDE = 1_000_003
"""Collection: episode ``e`` of a dataset collected with ``--seed s`` gets ``(s * stride + e) mod 2^31``."""

SYNTHETIC_EPISODE_STRIDE = 100_003
"""Synthetic test datasets: episode ``e`` gets seed ``seed * stride + e``."""

EVAL_STREAM = 1_000_003
"""Evaluation episodes draw from ``SeedSequence([seed, EVAL_STREAM])``, disjoint from training."""

VALIDATION_STREAM = 1_000_003
"""Pretraining validation batches use ``seed + VALIDATION_STREAM``."""

PROCESS_STRIDE = 7919
"""Pretraining: process ``rank`` draws its noise and augmentations from ``seed + PROCESS_STRIDE * (rank + 1)``."""

RESUME_STRIDE = 104_729
"""...plus ``RESUME_STRIDE * step`` after a multi-process resume from ``step``."""


def collection_episode_seed(seed: int, index: int) -> int:
    """Seed of episode ``index`` of a collection run with base ``seed`` (independent of workers)."""
    return int((int(seed) * COLLECTION_EPISODE_STRIDE + int(index)) % 2**31)


def synthetic_episode_seed(seed: int, index: int) -> int:
    return seed * SYNTHETIC_EPISODE_STRIDE + index


def process_stream_seed(seed: int, rank: int, start_step: int = 0) -> int:
    """Torch seed of pretraining process ``rank`` (``start_step`` > 0 after a multi-process resume)."""
    return seed + PROCESS_STRIDE * (rank + 1) + RESUME_STRIDE * start_step


def validation_seed(seed: int) -> int:
    return seed + VALIDATION_STREAM


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """Environment seeds of evaluation episodes: fixed for a run seed, disjoint from training seeds."""
    ss = np.random.SeedSequence([seed, EVAL_STREAM])
    return [int(s) & SEED_MASK for s in ss.generate_state(episodes)]


class EpisodeSeeds:
    """Seed of training environment k's j-th episode, counting from episode ``offsets[k]`` (so a
    resumed run continues the same sequence): ``SeedSequence([base_seed, k, j + offsets[k]])``."""

    def __init__(self, base_seed: int, offsets: list[int] | None = None):
        self.base_seed = base_seed
        self.offsets = None if offsets is None else list(offsets)

    def __call__(self, k: int, j: int) -> int:
        offset = 0 if self.offsets is None else self.offsets[k]
        ss = np.random.SeedSequence([self.base_seed, k, j + offset])
        return int(ss.generate_state(1)[0] & SEED_MASK)
