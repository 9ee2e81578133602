"""The fine-tuning algorithms: one :class:`Algorithm` entry each, in one registry.

An entry carries everything the trainer needs to know about an algorithm: how to build its policy
(an ``nn.Module`` implementing :class:`ma2cl.finetune.policy.Policy`), its hyperparameter presets
and its capabilities (action kinds, encoder kinds, whether it needs a global state). The trainer
reads only the entry: ``--algo`` choices, preset lookup, encoder defaults and every compatibility
check come from here. A new algorithm is one module (its policy class, a builder and its
``Algorithm`` entry, importing ``Algorithm`` from ``finetune/policy.py``) and its name in the table
below (or ``register_algorithm(entry)`` from outside the package)::

    from ma2cl.finetune.ippo import IPPO               # IPPO = Algorithm(name="ippo", ...)
    ALGORITHMS = _table(MAPPO, MAT, IPPO)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from ma2cl.core.errors import UserError
from ma2cl.finetune.policy import Algorithm, Policy, PolicyBuilder
from ma2cl.finetune.presets import MAPPO_PRESETS, MAT_PRESETS

if TYPE_CHECKING:
    from torch import nn

    from ma2cl.core.env import TeamSpec

__all__ = [
    "ALGORITHMS",
    "MAPPO",
    "MAT",
    "AlgoName",
    "Algorithm",
    "Policy",
    "PolicyBuilder",
    "algorithm_help",
    "algorithm_names",
    "get_algorithm",
    "register_algorithm",
]


def _build_mappo(cfg, spec: TeamSpec, encoder: nn.Module) -> Policy:
    from ma2cl.finetune.mappo import MAPPOPolicy

    return MAPPOPolicy(
        spec,
        encoder,
        critic_hidden=cfg.hidden,
        critic_layers=cfg.layers,
        gain=cfg.gain,
        init_std=cfg.init_std,
        init=cfg.init or "ours",
        fresh_encoder=cfg.encoder is None,
    )


def _build_mat(cfg, spec: TeamSpec, encoder: nn.Module) -> Policy:
    from ma2cl.finetune.mat import MATPolicy

    return MATPolicy(
        spec,
        encoder,
        blocks=cfg.blocks,
        heads=cfg.heads,
        gain=cfg.gain,
        init_std=cfg.init_std,
        init=cfg.init or "ours",
        fresh_encoder=cfg.encoder is None,
    )


MAPPO = Algorithm(
    name="mappo",
    summary="shared actor on each agent's observation + centralised critic on the global state",
    build=_build_mappo,
    presets=MAPPO_PRESETS,
    encoder_kinds=("mlp", "cnn"),
    default_encoder={"state": "mlp", "image": "cnn"},
    needs_global_state=True,
)

MAT = Algorithm(
    name="mat",
    summary="Multi-Agent Transformer (attention across agents, autoregressive decoder)",
    build=_build_mat,
    presets=MAT_PRESETS,
    encoder_kinds=("mat",),
    default_encoder={"state": "mat", "image": "mat"},
)


def _table(*entries: Algorithm) -> dict[str, Algorithm]:
    return {a.name: a for a in entries}


ALGORITHMS: dict[str, Algorithm] = _table(MAPPO, MAT)
"""Every algorithm ``--algo`` accepts, by name."""


def register_algorithm(entry: Algorithm) -> None:
    """Add an algorithm (from a plugin or a test); its name must be new."""
    if entry.name in ALGORITHMS:
        raise ValueError(f"algorithm '{entry.name}' is already registered")
    ALGORITHMS[entry.name] = entry


def algorithm_names() -> tuple[str, ...]:
    """The registered algorithm names, in registration order."""
    return tuple(ALGORITHMS)


def get_algorithm(name: str) -> Algorithm:
    """The entry of ``name``; UserError naming ``--algo`` if there is none."""
    if name not in ALGORITHMS:
        raise UserError(f"--algo {name}: unknown; expected one of {', '.join(ALGORITHMS)}")
    return ALGORITHMS[name]


def algorithm_help() -> str:
    """The ``--algo`` help line: every algorithm with its summary."""
    return "Algorithm: " + "; ".join(f"{a.name} = {a.summary}" for a in ALGORITHMS.values()) + "."


if TYPE_CHECKING:
    AlgoName = str
else:
    AlgoName = Literal[tuple(ALGORITHMS)]
"""The ``--algo`` choices of job configs (a Literal of the registered names, for tyro)."""
