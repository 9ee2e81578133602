"""Named hyperparameter presets: the MA2CL paper's appendix settings per benchmark and algorithm.

A preset fills every training field the user left unset (``None``); an explicit flag always wins.
``default`` is a small, generic setting for quick runs (``BASE``, with an algorithm's own ``default``
entry over it). The resolved values are what the run's ``config.json`` records.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from ma2cl.core.errors import UserError

DEFAULT_PRESET = "default"

# Built-in fallbacks for any field a preset does not name.
BASE = {
    "envs": 8,
    "rollout": 125,
    "lr": 5e-4,
    "critic_lr": 5e-4,
    "epochs": 5,
    "minibatches": 4,
    "clip": 0.2,
    "value_clip": 0.2,
    "entropy": 0.01,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "max_grad_norm": 0.5,
    "adam_eps": 1e-5,
    "gain": 0.01,
    "hidden": 64,
    "layers": 2,
    "aux_batch": 128,
    "aux_tau": 0.05,
    # one PPO ratio per agent (MAPPO's reference: log-probabilities summed over action dimensions)
    "ratio": "joint",
    # ValueNorm statistics updated on every minibatch before its value loss (both references)
    "value_norm_update": "minibatch",
    # the reference codes' initialisation and std parametrisation (MAT: std = sigmoid(log_std) * 0.5)
    "init": "reference",
}

INIT_CHOICES = ("ours", "reference")
"""``--init`` values (``finetune/mat.py``, ``finetune/mappo.py``)."""


def initial_std(algo: str, init: str) -> float:
    """The initial action std an unset ``--init-std`` resolves to: 0.5 with ``ours``; with ``reference`` MAT's
    sigmoid(1) * 0.5 (its ``log_std`` parameter starts at ones) and MAPPO's 1.0 (``log_std`` at zeros; also for
    any other registered algorithm)."""
    if init != "reference":
        return 0.5
    return 0.5 / (1.0 + math.exp(-1.0)) if algo == "mat" else 1.0


# Per algorithm: preset -> values (each algorithm's registry entry carries its table, finetune/algorithms.py).
# Batch = envs x rollout = 4000 in both benchmarks of the paper.
# MAT under every preset: one ratio per action dimension, the surrogate summed over dimensions and the
# entropy averaged over them, as MAT's reference computes its loss.
MAT_OWN = {"ratio": "per-dim"}
MAT_PRESETS: dict[str, dict] = {
    DEFAULT_PRESET: dict(MAT_OWN),
    "maqc": {
        **MAT_OWN,
        "envs": 20,
        "rollout": 200,
        "lr": 5e-4,
        "critic_lr": 5e-4,
        "epochs": 10,
        "minibatches": 1,
        "clip": 0.05,
        "value_clip": 0.05,
        "entropy": 0.01,
        "adam_eps": 1e-6,
        "aux_batch": 512,
        "aux_tau": 0.01,
    },
    "mamujoco": {
        **MAT_OWN,
        "envs": 40,
        "rollout": 100,
        "lr": 5e-5,
        "critic_lr": 5e-5,
        "epochs": 10,
        "minibatches": 40,
        "clip": 0.05,
        "value_clip": 0.05,
        "entropy": 0.001,
        "adam_eps": 1e-5,
        "aux_batch": 128,
        "aux_tau": 0.05,
    },
}
MAPPO_PRESETS: dict[str, dict] = {
    "maqc": {
        "envs": 20,
        "rollout": 200,
        "lr": 5e-4,
        "critic_lr": 5e-3,
        "epochs": 5,
        "minibatches": 4,
        "clip": 0.2,
        "value_clip": 0.2,
        "entropy": 0.01,
        "adam_eps": 1e-6,
        "layers": 2,
        "aux_batch": 512,
        "aux_tau": 0.01,
    },
    # actor and critic lr 5e-4: the MAPPO reference's defaults (docs/finetune.md, Presets)
    "mamujoco": {
        "envs": 40,
        "rollout": 100,
        "lr": 5e-4,
        "critic_lr": 5e-4,
        "epochs": 5,
        "minibatches": 40,
        "clip": 0.2,
        "value_clip": 0.2,
        "entropy": 0.001,
        "adam_eps": 1e-5,
        "layers": 2,
        "aux_batch": 128,
        "aux_tau": 0.05,
    },
}


def preset_values(preset: str, algo: str, presets: Mapping[str, Mapping]) -> dict:
    """All preset-controlled fields for ``preset`` from an algorithm's ``presets`` table (the base values where
    not named); ``default`` is the base with the table's own ``default`` entry, if any, over it."""
    if preset == DEFAULT_PRESET:
        return {**BASE, **presets.get(DEFAULT_PRESET, {})}
    if preset not in presets:
        raise UserError(
            f"--preset {preset}: unknown for --algo {algo}; expected one of "
            f"{', '.join(dict.fromkeys((DEFAULT_PRESET, *presets)))}"
        )
    return {**BASE, **presets[preset]}


def auto_preset(env_id: str) -> str:
    """The benchmark preset that matches an environment id (``default`` for others)."""
    if env_id.startswith("drones/"):
        return "maqc"
    if env_id.startswith("mamujoco/"):
        return "mamujoco"
    return "default"
