"""Named hyperparameter presets: the MA2CL paper's appendix settings per benchmark and algorithm.

A preset fills every training field the user left unset (``None``); an explicit flag always wins.
``default`` is a small, generic setting for quick runs. The resolved values are what the run's
``config.json`` records.
"""

from __future__ import annotations

from ma2cl.core.errors import UserError

# Built-in fallbacks for any field a preset does not name.
BASE = {
    "envs": 8, "rollout": 125, "lr": 5e-4, "critic_lr": 5e-4, "epochs": 5, "minibatches": 4, "clip": 0.2,
    "value_clip": 0.2, "entropy": 0.01, "gamma": 0.99, "gae_lambda": 0.95, "max_grad_norm": 0.5,
    "adam_eps": 1e-5, "gain": 0.01, "hidden": 64, "layers": 2, "aux_batch": 128, "aux_tau": 0.05,
}

# (preset, algo) -> values. Batch = envs x rollout = 4000 in both benchmarks of the paper.
PRESETS: dict[tuple[str, str], dict] = {
    ("maqc", "mat"): {"envs": 20, "rollout": 200, "lr": 5e-4, "critic_lr": 5e-4, "epochs": 10, "minibatches": 1,
                      "clip": 0.05, "value_clip": 0.05, "entropy": 0.01, "adam_eps": 1e-6, "aux_batch": 512,
                      "aux_tau": 0.01},
    ("maqc", "mappo"): {"envs": 20, "rollout": 200, "lr": 5e-4, "critic_lr": 5e-3, "epochs": 5, "minibatches": 4,
                        "clip": 0.2, "value_clip": 0.2, "entropy": 0.01, "adam_eps": 1e-6, "layers": 2,
                        "aux_batch": 512, "aux_tau": 0.01},
    ("mamujoco", "mat"): {"envs": 40, "rollout": 100, "lr": 5e-5, "critic_lr": 5e-5, "epochs": 10,
                          "minibatches": 40, "clip": 0.05, "value_clip": 0.05, "entropy": 0.001, "adam_eps": 1e-5,
                          "aux_batch": 128, "aux_tau": 0.05},
    ("mamujoco", "mappo"): {"envs": 40, "rollout": 100, "lr": 5e-3, "critic_lr": 5e-3, "epochs": 5,
                            "minibatches": 40, "clip": 0.2, "value_clip": 0.2, "entropy": 0.001, "adam_eps": 1e-5,
                            "layers": 2, "aux_batch": 128, "aux_tau": 0.05},
}

PRESET_NAMES = ("default", "maqc", "mamujoco")


def preset_values(preset: str, algo: str) -> dict:
    """All preset-controlled fields for ``preset`` and ``algo`` (the base values where not named)."""
    if preset == "default":
        return dict(BASE)
    if (preset, algo) not in PRESETS:
        raise UserError(f"--preset {preset}: unknown for --algo {algo}; expected one of {', '.join(PRESET_NAMES)}")
    return {**BASE, **PRESETS[(preset, algo)]}


def auto_preset(env_id: str) -> str:
    """The benchmark preset that matches an environment id (``default`` for others)."""
    if env_id.startswith("drones/"):
        return "maqc"
    if env_id.startswith("mamujoco/"):
        return "mamujoco"
    return "default"
