"""Online fine-tuning: an algorithm of the registry (``finetune/algorithms.py``: MAPPO, MAT) on K
environments in worker processes, optionally from a pretrained encoder and with an auxiliary
representation loss (a pretraining objective: MA2CL or MAJOR) trained jointly.

    ma2cl finetune mamujoco/HalfCheetah-2x3 --algo mappo --steps 1000000 --out runs/cheetah
    ma2cl finetune drones/leader_follower --algo mat --encoder runs/pretrain --aux ma2cl --out runs/lf

``finetune()`` sets up a :class:`FinetuneJob`, then runs its phases once per iteration
(``rollout``, ``update``, ``log``: metrics, evaluation and checkpoint when due).
One iteration: a rollout of ``rollout`` steps in each of ``envs`` environments, GAE (bootstrapping
on time limits, not on terminations), then ``epochs`` x ``minibatches`` PPO updates; with ``--aux``
every minibatch also draws ``aux_batch`` windows from the rollout (never across an episode
boundary), adds ``aux_weight`` x the auxiliary loss, and updates the EMA targets.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypedDict, TypeVar, cast

import numpy as np
import torch
import tyro

from ma2cl.collect.registry import DronesOptions, EnvOptions
from ma2cl.core.device import DeviceName
from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import EpisodeSeeds
from ma2cl.finetune.algorithms import AlgoName, algorithm_help, get_algorithm
from ma2cl.finetune.ppo import RATIO_MODES, RatioMode
from ma2cl.finetune.presets import DEFAULT_PRESET, INIT_CHOICES, auto_preset, initial_std, preset_values
from ma2cl.finetune.replay import ReplayLog, check_log_dataset, open_replay_log
from ma2cl.pretrain.objectives import build_objective, get_objective, objective_names

if TYPE_CHECKING:
    from ma2cl.collect.vec import VecTeamEnv
    from ma2cl.finetune.policy import Policy

    AuxName = str
else:
    AuxName = Literal[("none", *objective_names(auxiliary=True))]


def _aux_help() -> str:
    return (
        "Auxiliary loss trained jointly with RL, a pretraining objective: "
        f"{', '.join(objective_names(auxiliary=True))}; or none."
    )


@dataclass
class FinetuneConfig:
    """Train MAPPO or MAT online, optionally from a pretrained encoder (fields left unset come from --preset)."""

    env: Annotated[EnvOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=DronesOptions)
    """The environment and its options."""
    algo: Annotated[AlgoName, tyro.conf.arg(help=algorithm_help())] = "mappo"
    """Algorithm (the registry of finetune/algorithms.py)."""
    steps: int = 200_000
    """Environment steps to train for (joint team steps, all environments together)."""
    out: Path = Path("runs/finetune")
    """Run directory (config, metrics, checkpoints)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint."""
    seed: int = 0
    """Seed of the networks, sampling and environment episodes."""
    seeds: tuple[int, ...] = ()
    """Train these seeds as independent runs in one process, batched (finetune/batch.py): --out DIR holds
    DIR/seed-<s>, each the run --seed s would make; empty = the one run of --seed."""
    preset: Literal["auto", "default", "maqc", "mamujoco"] = "auto"
    """Hyperparameters of the MA2CL paper's appendix: maqc (drones), mamujoco; auto = from the env id."""

    # --- rollout and PPO (None = from the preset)
    envs: int | None = None
    """Parallel environments (split among the --workers processes; the policy acts on all at once)."""
    rollout: int | None = None
    """Steps per environment between updates (batch = envs x rollout)."""
    lr: float | None = None
    """Actor learning rate (MAT: the one learning rate)."""
    critic_lr: float | None = None
    """(mappo) Critic learning rate."""
    lr_decay: bool = False
    """Decay learning rates linearly to 0 over --steps."""
    epochs: int | None = None
    """PPO epochs per rollout."""
    minibatches: int | None = None
    """Minibatches per epoch."""
    clip: float | None = None
    """PPO ratio clip epsilon."""
    ratio: Literal["per-dim", "joint"] | None = None
    """PPO ratio: per-dim = one per action dimension (MAT's reference, MAT presets); joint = one per agent (MAPPO's)."""
    value_clip: float | None = None
    """Value clip range (around the rollout's values, in normalised units)."""
    entropy: float | None = None
    """Entropy bonus coefficient."""
    gamma: float | None = None
    """Discount factor."""
    gae_lambda: float | None = None
    """GAE lambda."""
    max_grad_norm: float | None = None
    """Gradient norm clip (per optimiser)."""
    adam_eps: float | None = None
    """Adam epsilon."""
    gain: float | None = None
    """Initialisation gain of the policy output layer."""
    huber_delta: float = 10.0
    """Huber loss delta of the value loss."""
    value_norm: bool = True
    """Normalise value targets with running statistics (ValueNorm)."""
    value_norm_update: Literal["minibatch", "rollout"] | None = None
    """ValueNorm updates: minibatch = each minibatch's returns before its value loss (references); rollout = once."""
    init: Literal["ours", "reference"] | None = None
    """Policy initialisation and std parametrisation: reference = MAT's / MAPPO's reference code (every preset),
    ours = PyTorch's default encoder init, std = exp(log_std) for MAT too (docs/finetune.md, Initialisation)."""
    init_std: float | None = None
    """Initial std of continuous actions (state-independent, learned); unset = 0.5 with --init ours, with
    --init reference MAT's sigmoid(1) * 0.5 = 0.366 (MAT: must stay below 0.5) and MAPPO's 1.0."""

    # --- networks
    hidden: int | None = None
    """Hidden width (MAPPO encoder MLP and critic)."""
    layers: int | None = None
    """Hidden layers (MAPPO encoder MLP and critic)."""
    embed_dim: int = 64
    """Encoder embedding size per agent (fresh encoders)."""
    blocks: int = 1
    """(mat) Attention blocks of encoder and decoder."""
    heads: int = 1
    """(mat) Attention heads."""
    encoder_kind: Literal["auto", "mlp", "cnn", "mat"] = "auto"
    """Fresh encoder kind; auto = the algorithm's default for the observation kind (mappo: cnn/mlp, mat: mat)."""

    # --- encoder reuse
    encoder: Path | None = None
    """Pretraining run (or checkpoint) whose encoder initialises the policy's encoder."""
    encoder_mode: Literal["finetune", "frozen"] = "finetune"
    """finetune = train the encoder with the policy; frozen = keep its weights fixed."""
    encoder_lr_scale: float = 1.0
    """Encoder learning rate = this x the actor learning rate (finetune mode)."""

    # --- auxiliary representation loss (joint training)
    aux: Annotated[AuxName, tyro.conf.arg(help=_aux_help())] = "none"
    """Auxiliary loss trained jointly with RL (the pretraining objectives registered as auxiliary), or none."""
    aux_weight: float = 1.0
    """lambda: weight of the auxiliary loss."""
    aux_batch: int | None = None
    """Auxiliary minibatch size (windows drawn from the rollout buffer)."""
    aux_tau: float | None = None
    """EMA coefficient of the auxiliary targets (theta_bar <- (1 - tau) theta_bar + tau theta)."""
    aux_optimizer: Literal["joint", "separate"] = "joint"
    """joint = the auxiliary loss joins the PPO loss (one backward, one gradient clipping, the actor's optimiser);
    separate = the MA2CL authors' code: its own Adam (eps 1e-8) over the encoder and the objective, its own
    clipping at --max-grad-norm, one step after every PPO minibatch step."""

    # --- evaluation, checkpoints, logging
    eval_every: int = 50_000
    """Deterministic evaluation every this many env steps (0 = only at the end): at the first update at or past
    each multiple of it, so that with --eval-every dividing --checkpoint-every every checkpoint is evaluated."""
    eval_episodes: int = 5
    """Episodes per evaluation."""
    final_eval: bool = True
    """Also evaluate after the last update."""
    checkpoint_every: int = 100_000
    """Checkpoint every this many env steps (and always at the end)."""
    workers: int | None = None
    """Environment worker processes (0 = step in this process; unset = one per CPU core, at most --envs)."""
    threads: int = 1
    """Torch CPU threads of the learner."""
    device: DeviceName = "cpu"
    """Where the learner runs (policy forward passes, PPO updates, the auxiliary loss): cpu, cuda, or auto (cuda
    when present). The environments always step in CPU processes; every random draw of training comes from the
    CPU generator, so a run is the same on either device up to floating-point rounding. Not part of a run's
    identity: --resume may continue on another device."""
    tensorboard: bool = True
    """Also write TensorBoard event files."""
    log_dataset: Path | None = None
    """Also write every rollout, as whole episodes with the actions executed, as a ma2cl dataset into this
    directory (the replay data tier; finetune/replay.py); --resume continues it."""
    progress: bool = True
    """Show a progress bar (a log line every 10 s off a terminal)."""


T = TypeVar("T")


def given(value: T | None) -> T:
    """A preset field of a resolved config (:func:`resolve` sets every one); ValueError on an unresolved config."""
    if value is None:
        raise ValueError("a preset field is unset: pass the config through finetune.train.resolve() first")
    return value


PRESET_FIELDS = (
    "envs",
    "rollout",
    "lr",
    "critic_lr",
    "epochs",
    "minibatches",
    "clip",
    "value_clip",
    "entropy",
    "gamma",
    "gae_lambda",
    "max_grad_norm",
    "adam_eps",
    "gain",
    "hidden",
    "layers",
    "aux_batch",
    "aux_tau",
    "ratio",
    "value_norm_update",
    "init",
)


def resolve(cfg: FinetuneConfig) -> FinetuneConfig:
    """Fill unset fields from the preset, validate, and return the resolved config."""
    algorithm = get_algorithm(cfg.algo)
    preset: str = cfg.preset
    if preset == "auto":  # the env's benchmark preset where the algorithm has one
        preset = auto_preset(cfg.env.env)
        preset = preset if preset in algorithm.presets else DEFAULT_PRESET
    values = preset_values(preset, algorithm.name, algorithm.presets)
    unset = {k: values[k] for k in PRESET_FIELDS if getattr(cfg, k) is None}
    cfg = dataclasses.replace(cfg, preset=cast(Any, preset), **unset)  # a preset name of the algorithm
    if cfg.init_std is None:
        cfg = dataclasses.replace(cfg, init_std=initial_std(algorithm.name, given(cfg.init)))
    _check_numbers(cfg)
    envs, rows = given(cfg.envs), given(cfg.envs) * given(cfg.rollout)
    if cfg.workers is not None and cfg.workers < 0:
        raise UserError(f"--workers {cfg.workers}: expected 0 (step in this process) or more")
    if cfg.workers is None or cfg.workers > envs:
        from ma2cl.collect.vec import default_workers

        cfg = dataclasses.replace(cfg, workers=default_workers(envs) if cfg.workers is None else envs)
    if rows < given(cfg.minibatches):
        raise UserError(f"--minibatches {cfg.minibatches}: more than the {rows} rows of a rollout (--envs x --rollout)")
    for name, choices in (
        ("ratio", RATIO_MODES),
        ("value_norm_update", ("minibatch", "rollout")),
        ("init", INIT_CHOICES),
    ):
        if getattr(cfg, name) not in choices:
            raise UserError(f"{_flag(name)} {getattr(cfg, name)}: expected one of {', '.join(choices)}")
    if len(set(cfg.seeds)) != len(cfg.seeds) or any(s < 0 for s in cfg.seeds):
        raise UserError(f"--seeds {' '.join(map(str, cfg.seeds))}: expected distinct seeds >= 0")
    if cfg.seeds and getattr(cfg, "log_dataset", None) is not None:
        raise UserError("--log-dataset with --seeds: log one seed's rollouts from a separate run (--seed S)")
    aux_names = objective_names(auxiliary=True)
    if cfg.aux != "none" and cfg.aux not in aux_names:
        raise UserError(
            f"--aux {cfg.aux}: expected none or one of {', '.join(aux_names)} (the pretraining "
            f"objectives usable as auxiliary losses)"
        )
    if cfg.aux_optimizer not in ("joint", "separate"):
        raise UserError(f"--aux-optimizer {cfg.aux_optimizer}: expected joint or separate")
    if cfg.aux != "none" and cfg.encoder_mode == "frozen":
        raise UserError(
            f"--aux {cfg.aux} trains the encoder, but --encoder-mode frozen keeps it fixed; "
            f"use --encoder-mode finetune or --aux none"
        )
    if cfg.encoder is not None and not Path(cfg.encoder).exists():
        raise UserError(f"--encoder {cfg.encoder}: not found (expected a pretraining run directory)")
    return cfg


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


POSITIVE_COUNTS = (
    "steps",
    "envs",
    "rollout",
    "epochs",
    "minibatches",
    "hidden",
    "layers",
    "aux_batch",
    "eval_episodes",
    "threads",
)
FINITE_NUMBERS = {
    "lr": 0.0,
    "critic_lr": 0.0,
    "clip": 0.0,
    "max_grad_norm": 0.0,
    "adam_eps": 0.0,
    "huber_delta": 0.0,
    "init_std": 0.0,
    "value_clip": None,
    "entropy": None,
    "gain": None,
    "aux_weight": None,
    "aux_tau": None,
    "encoder_lr_scale": None,
}
"""Float fields that must be finite, with the value they must exceed (None: any finite value)."""


def _check_numbers(cfg: FinetuneConfig) -> None:
    """UserError naming the flag of a count below 1, a non-finite number or one out of range."""
    for name in POSITIVE_COUNTS:
        if given(getattr(cfg, name)) < 1:
            raise UserError(f"{_flag(name)} {getattr(cfg, name)}: expected a positive number")
    for name, above in FINITE_NUMBERS.items():
        v = given(getattr(cfg, name))
        if not math.isfinite(v) or (above is not None and v <= above):
            bound = f" > {above:g}" if above is not None else ""
            raise UserError(f"{_flag(name)} {v}: expected a finite number{bound}")
    if not 0.0 < given(cfg.gamma) <= 1.0 or not 0.0 <= given(cfg.gae_lambda) <= 1.0:
        raise UserError(f"--gamma {cfg.gamma} / --gae-lambda {cfg.gae_lambda}: expected values in (0, 1]")
    if cfg.encoder_lr_scale < 0:
        raise UserError(f"--encoder-lr-scale {cfg.encoder_lr_scale}: expected >= 0")


LEGACY_DEFAULTS: dict[str, Any] = {"ratio": "joint", "value_norm_update": "rollout", "init": "ours"}
"""What a run did before these fields existed: ``--resume`` of a run whose ``config.json`` lacks one keeps
doing that (unless the command line sets it)."""


def legacy_defaults(cfg: FinetuneConfig) -> tuple[FinetuneConfig, tuple[str, ...]]:
    """On ``--resume``: the config with :data:`LEGACY_DEFAULTS` filled in for the fields the run's saved config
    predates, and those fields' names (left out of the resume comparison)."""
    saved_file = Path(cfg.out) / "config.json"
    if not cfg.resume or not saved_file.is_file():
        return cfg, ()
    from ma2cl.core.jsonio import read_json

    saved = read_json(saved_file)
    missing = tuple(k for k in LEGACY_DEFAULTS if isinstance(saved, dict) and k not in saved)
    return dataclasses.replace(cfg, **{k: LEGACY_DEFAULTS[k] for k in missing if getattr(cfg, k) is None}), missing


# ----------------------------------------------------------------------------- the learner

GATHER_PER_EPOCH_BYTES = 64 * 2**20
"""Rollout fields up to this size (per seed) are shuffled once per epoch; larger ones per minibatch."""


def epoch_minibatches(data: dict[str, torch.Tensor], perm: torch.Tensor, minibatches: int) -> Iterator[dict]:
    """One PPO epoch's minibatches of the rollout ``data`` in the order ``perm``: [rows] for one run, or [S, rows]
    for S seeds whose fields are [S, rows, ...] (each seed its own order). Small fields are gathered once and
    the minibatches are contiguous slices of them (views); large ones (image observations) are gathered per
    minibatch, never copied whole."""
    seeded = perm.dim() == 2
    perm = perm.to(next(iter(data.values())).device)
    seed_ix = (torch.arange(perm.shape[0], device=perm.device)[:, None],) if seeded else ()
    rows = (slice(None),) if seeded else ()

    def per_seed_bytes(v: torch.Tensor) -> int:
        return (v[0] if seeded else v).numel() * v.element_size()

    shuffled = {k: v[(*seed_ix, perm)] for k, v in data.items() if per_seed_bytes(v) <= GATHER_PER_EPOCH_BYTES}
    mb = perm.shape[-1] // minibatches
    for m in range(minibatches):
        part = slice(m * mb, (m + 1) * mb)
        idx = perm[(*rows, part)]
        yield {k: shuffled[k][(*rows, part)] if k in shuffled else v[(*seed_ix, idx)] for k, v in data.items()}


class Learner:
    """Policy, value normaliser, optimisers and the optional auxiliary objective; one PPO update."""

    def __init__(self, cfg: FinetuneConfig, spec: TeamSpec, policy: Policy | None = None):
        from ma2cl.core.device import device_kind
        from ma2cl.finetune.distributions import action_mask
        from ma2cl.finetune.policy import build_policy
        from ma2cl.finetune.ppo import ValueNorm

        self.cfg, self.spec = cfg, spec
        self.device = torch.device(device_kind(cfg.device))
        self.policy: Policy = build_policy(cfg, spec) if policy is None else policy
        cast(torch.nn.Module, self.policy).to(self.device)
        self.value_norm = ValueNorm().to(self.device) if cfg.value_norm else None
        encoder_params = list(self.policy.encoder.parameters())
        enc_ids = {id(p) for p in encoder_params}
        if cfg.encoder_mode == "frozen":
            for p in encoder_params:
                p.requires_grad_(False)
        self.objective = None
        aux_params: list[torch.nn.Parameter] = []
        if cfg.aux != "none":
            self.objective = build_aux_objective(cfg, self.policy.encoder, spec).to(self.device)
            own = {id(p) for p in self.policy.parameters()}
            aux_params = [p for p in self.objective.parameters() if p.requires_grad and id(p) not in own]
        actor_rest = [p for p in self.policy.actor_parameters() if id(p) not in enc_ids]
        lr, eps = given(cfg.lr), given(cfg.adam_eps)
        groups: list[dict[str, Any]] = [{"params": actor_rest, "lr": lr}]
        if cfg.encoder_mode == "finetune":
            groups.append({"params": encoder_params, "lr": lr * cfg.encoder_lr_scale})
        separate = self.objective is not None and cfg.aux_optimizer == "separate"
        if aux_params and not separate:
            groups.append({"params": aux_params, "lr": lr})
        # fused: one kernel per step for all parameters (about 4x faster than foreach for these small nets)
        self.optimizers = {"actor": torch.optim.Adam(groups, eps=eps, fused=True)}
        critic = self.critic_params = self.policy.critic_parameters()
        if critic:
            self.optimizers["critic"] = torch.optim.Adam([{"params": critic, "lr": cfg.critic_lr}], eps=eps, fused=True)
        self.actor_params = [p for g in groups for p in g["params"]]
        self.aux_params: list[torch.nn.Parameter] = []
        if separate:  # the authors' code: the auxiliary loss's own Adam, at torch's default eps (1e-8)
            # a new group (the optimiser writes its defaults into the dicts it is given, the actor's eps among them)
            aux_groups: list[dict[str, Any]] = [{"params": encoder_params, "lr": lr * cfg.encoder_lr_scale}]
            if aux_params:
                aux_groups.append({"params": aux_params, "lr": lr})
            self.optimizers["aux"] = torch.optim.Adam(aux_groups, fused=True)
            self.aux_params = [p for g in aux_groups for p in g["params"]]
        self.base_lrs = {name: [g["lr"] for g in opt.param_groups] for name, opt in self.optimizers.items()}
        self.dims = action_mask(spec).to(self.device)
        """[N, A] 1 for each agent's real action dimensions (the per-dimension ratios and entropies that count)."""

    def modules(self) -> dict[str, torch.nn.Module]:
        """The checkpointed modules, by name (their safetensors files are named after them)."""
        mods = {"policy": cast(torch.nn.Module, self.policy), "encoder": self.policy.encoder}
        if self.value_norm is not None:
            mods["value_norm"] = self.value_norm
        if self.objective is not None:
            mods["objective"] = self.objective.state_module()
        return mods

    def set_lr_fraction(self, frac: float) -> None:
        """Every learning rate = ``frac`` x its initial value (``--lr-decay``)."""
        for name, opt in self.optimizers.items():
            for g, base in zip(opt.param_groups, self.base_lrs[name]):
                g["lr"] = base * frac

    def raw_values(self, normalised: torch.Tensor) -> torch.Tensor:
        """Critic outputs in return units (denormalised when a ValueNorm is used)."""
        return self.value_norm.denormalize(normalised) if self.value_norm is not None else normalised

    @torch.inference_mode()
    def act(self, obs: torch.Tensor, global_state: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The rollout's policy pass on CPU tensors: (actions, log_prob, values) on the CPU, computed on the
        learner's device with the sampling noise drawn from the CPU generator."""
        from ma2cl.finetune.distributions import action_noise

        dev = self.device
        noise = action_noise(self.spec, obs.shape[0]).to(dev)
        out = self.policy.act(obs.to(dev), global_state.to(dev), noise=noise)
        return tuple(x.cpu() for x in out)

    @torch.inference_mode()
    def values(self, obs: torch.Tensor, global_state: torch.Tensor, raw: bool = False) -> torch.Tensor:
        """The critic's values [B, N] of CPU observations, on the CPU (``raw``: in return units)."""
        v = self.policy.values(obs.to(self.device), global_state.to(self.device))
        return (self.raw_values(v) if raw else v).cpu()

    def compute_returns(self, buf) -> None:
        """GAE returns and advantages of the finished rollout ``buf`` from its values in return units (denormalised
        on the learner's device)."""
        with torch.inference_mode():
            raw = self.raw_values(buf.values.to(self.device)).cpu()
        buf.compute_returns(raw, given(self.cfg.gamma), given(self.cfg.gae_lambda))

    def update(self, buf) -> dict[str, float]:
        """PPO epochs x minibatches over the rollout ``buf`` (returns already computed) -> mean metrics.

        Raises :class:`NonFiniteUpdate` (before any optimiser step applies it) on a non-finite loss or gradient
        norm, and after the update if a weight or ValueNorm statistic became non-finite.
        """
        from ma2cl.finetune.ppo import normalize_advantages

        cfg = self.cfg
        data = {k: v.to(self.device) for k, v in buf.flat().items()}
        if self.value_norm is not None and cfg.value_norm_update == "rollout":
            self.value_norm.update(data["returns"], data["active"])
        data["advantages"] = normalize_advantages(data["advantages"], data["active"])
        rows = data["obs"].shape[0]
        window_starts = buf.window_starts(self.objective.window_k) if self.objective is not None else None
        sums: dict[str, float] = {}
        count = 0
        self.policy.train()
        for epoch in range(given(cfg.epochs)):
            perm = torch.randperm(rows)
            for m, batch in enumerate(epoch_minibatches(data, perm, given(cfg.minibatches))):
                metrics = self.minibatch_step(batch, buf, window_starts, f"epoch {epoch + 1}, minibatch {m + 1}")
                for k, v in metrics.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
        bad = nonfinite_tensors(self.modules())
        if bad:
            raise NonFiniteUpdate(f"non-finite weights after the optimiser steps ({', '.join(bad[:3])})")
        return {k: v / count for k, v in sums.items()}

    def minibatch_step(self, batch: dict[str, torch.Tensor], buf, window_starts, where: str) -> dict[str, float]:
        """One gradient step: ValueNorm update (``--value-norm-update minibatch``), loss, backward, gradient
        clipping, optimiser steps, EMA targets; -> the minibatch's metrics. ``where`` names it in errors."""
        from ma2cl.finetune.ppo import grad_norm_clip

        cfg = self.cfg
        if self.value_norm is not None and cfg.value_norm_update == "minibatch":
            self.value_norm.update(batch["returns"], batch["active"])
        loss, metrics = self.loss(batch, buf, window_starts)
        if not math.isfinite(loss.item()):
            terms = ", ".join(f"{k} {v:.4g}" for k, v in metrics.items() if k.endswith("loss") or k == "entropy")
            raise NonFiniteUpdate(f"the loss is {loss.item()} at {where} ({terms})")
        ppo = [opt for name, opt in self.optimizers.items() if name != "aux"]
        for opt in ppo:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        metrics["actor_grad_norm"] = grad_norm_clip(self.actor_params, given(cfg.max_grad_norm))
        if "critic" in self.optimizers:
            metrics["critic_grad_norm"] = grad_norm_clip(self.critic_params, given(cfg.max_grad_norm))
        bad = [k for k in ("actor_grad_norm", "critic_grad_norm") if k in metrics and not math.isfinite(metrics[k])]
        if bad:
            raise NonFiniteUpdate(
                f"the gradient norm is non-finite ({', '.join(bad)}) at {where}, loss {loss.item():.4g}"
            )
        for opt in ppo:
            opt.step()
        if "aux" in self.optimizers:
            metrics.update(self.aux_step(buf, window_starts, where))
        if self.objective is not None:
            self.objective.ema_update()
        return metrics

    def aux_term(self, buf, window_starts) -> tuple[torch.Tensor | None, dict[str, float]]:
        """The auxiliary loss on windows of ``buf`` (None where the rollout has none) and its metrics."""
        objective = self.objective
        assert objective is not None, "aux_term is called only with --aux"
        window = buf.sample_windows(objective.window_k, given(self.cfg.aux_batch), starts=window_starts)
        if window is None:
            return None, {}
        aux_loss, aux_metrics = objective.loss({k: v.to(self.device) for k, v in window.items()})
        return aux_loss, {"aux_loss": aux_loss.item(), **{f"aux_{k}": float(v) for k, v in aux_metrics.items()}}

    def aux_step(self, buf, window_starts, where: str) -> dict[str, float]:
        """``--aux-optimizer separate``: one step of the auxiliary optimiser on the weights the PPO step left."""
        from ma2cl.finetune.ppo import grad_norm_clip

        aux_loss, metrics = self.aux_term(buf, window_starts)
        if aux_loss is None:
            return metrics
        if not math.isfinite(aux_loss.item()):
            raise NonFiniteUpdate(f"the auxiliary loss is {aux_loss.item()} at {where}")
        opt = self.optimizers["aux"]
        opt.zero_grad(set_to_none=True)
        (self.cfg.aux_weight * aux_loss).backward()
        metrics["aux_grad_norm"] = grad_norm_clip(self.aux_params, given(self.cfg.max_grad_norm))
        if not math.isfinite(metrics["aux_grad_norm"]):
            raise NonFiniteUpdate(f"the gradient norm is non-finite (aux_grad_norm) at {where}")
        opt.step()
        return metrics

    def loss(self, batch: dict[str, torch.Tensor], buf, window_starts) -> tuple[torch.Tensor, dict[str, float]]:
        """The minibatch's PPO loss (policy - entropy bonus + value, plus, with ``--aux-optimizer joint``,
        ``--aux-weight`` x the auxiliary loss on windows of ``buf``) and its terms as metrics."""
        cfg = self.cfg
        loss, terms = ppo_loss_terms(self.policy.evaluate_actions, batch, cfg, self.dims, self.value_norm)
        metrics = {k: v.item() for k, v in terms.items()}
        if self.objective is not None and "aux" not in self.optimizers:
            aux_loss, aux_metrics = self.aux_term(buf, window_starts)
            if aux_loss is not None:
                loss = loss + cfg.aux_weight * aux_loss
            metrics.update(aux_metrics)
        return loss, metrics


def ppo_loss_terms(
    evaluate_actions, batch: dict[str, torch.Tensor], cfg: FinetuneConfig, dims: torch.Tensor, value_norm
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A minibatch's PPO loss (policy - entropy bonus + value) and its terms as 0-d tensors: no host sync, so the
    seed-batched trainer runs it under ``torch.func.vmap`` (``finetune/batch.py``). ``evaluate_actions``: the
    policy's method (or its functional call); ``value_norm``: anything with ``normalize`` (or None)."""
    from ma2cl.finetune.ppo import entropy_mean, policy_loss_terms, value_loss

    ratio: RatioMode = given(cfg.ratio)
    log_prob, ent, values = evaluate_actions(batch["obs"], batch["global_state"], batch["actions"])
    act = batch["active"]
    pl, info = policy_loss_terms(log_prob, batch["log_prob"], batch["advantages"], act, given(cfg.clip), ratio, dims)
    vl = value_loss(values, batch["values"], batch["returns"], act, given(cfg.value_clip), cfg.huber_delta, value_norm)
    entropy = entropy_mean(ent, act, ratio, dims)
    loss = pl - given(cfg.entropy) * entropy + vl
    return loss, {"policy_loss": pl.detach(), "value_loss": vl.detach(), "entropy": entropy.detach(), **info}


class NonFiniteUpdate(ValueError):
    """A loss, gradient or weight of an update became NaN or infinite (the job turns it into a UserError)."""


def nonfinite_tensors(modules: dict[str, torch.nn.Module]) -> list[str]:
    """``module.key`` of every floating-point parameter or buffer with a NaN or infinite entry."""
    from ma2cl.finetune.policy import nonfinite_keys

    return [f"{name}.{k}" for name, module in modules.items() for k in nonfinite_keys(module)]


def build_aux_objective(cfg: FinetuneConfig, encoder: torch.nn.Module, spec: TeamSpec):
    """The pretrain stage's objective ``cfg.aux`` (its default options) on the policy's own encoder, with the
    run's EMA tau."""
    options = dataclasses.replace(get_objective(cfg.aux).options(), tau=given(cfg.aux_tau))
    return build_objective(cfg.aux, options, encoder, spec)


# ----------------------------------------------------------------------------- the job


def crossed(before: int, now: int, every: int) -> bool:
    """Whether the steps from ``before`` to ``now`` reach a multiple of ``every``: evaluations and checkpoints fall
    at the first update at or past each multiple, so with ``--eval-every`` dividing ``--checkpoint-every`` every
    checkpoint step has its evaluation (whatever the update size), which ``ma2cl tiers`` rates it by. ``every`` of
    0 or less: every update."""
    return every <= 0 or now // every > before // every


def _to_tensor(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x))


class TrainState(TypedDict):
    """The counters a checkpoint stores as its job state (``training_state/state.json``)."""

    update: int
    env_steps: int
    episodes: list[int]
    """Per environment, episodes started so far (its episode seeds continue from there on resume)."""
    episode_step: list[int]
    aligned: bool
    """Every environment was at an episode boundary when the state was saved."""
    last_eval: int
    last_checkpoint: int
    wall_s: float
    """Wall-clock seconds of training up to this state, summed over the run's starts: what the run took as if it
    had run in one start (a start's work after its last checkpoint is redone, and counted, by the next one).
    Checkpoints written before this field restore it as 0."""


@dataclass
class PhaseTimes:
    """Wall-clock seconds of one iteration, logged as ``perf/*`` (``ma2cl bench finetune`` reads them)."""

    rollout_s: float = 0.0
    """Acting, stepping the environments, filling the buffer and GAE."""
    env_s: float = 0.0
    """Of the rollout, the time blocked waiting for the environments."""
    update_s: float = 0.0
    """The PPO epochs."""


class FinetuneJob:
    """One fine-tuning run: the learner, environments, buffer and counters that its phases share.

    ``state`` holds the counters a checkpoint stores (update, env_steps, per-environment episode
    counts, ...); ``obs`` / ``global_state`` are the environments' current observations.
    """

    def __init__(self, cfg: FinetuneConfig, unrecorded: tuple[str, ...] = ()):
        """Set up: seeds, the env spec, the learner (every input checked), then the run directory and the state
        of a resumed run. ``unrecorded``: fields the resumed run's saved config predates (:func:`legacy_defaults`).
        """
        from ma2cl.collect.registry import make_env
        from ma2cl.core.runs import RunDir
        from ma2cl.core.seeding import seed_everything

        self.cfg = cfg
        torch.set_num_threads(cfg.threads)
        self.np_rng = seed_everything(cfg.seed)
        self.n_envs, self.rollout_steps = given(cfg.envs), given(cfg.rollout)
        self.per_update = self.n_envs * self.rollout_steps
        self.n_updates = math.ceil(cfg.steps / self.per_update)
        self.vec: VecTeamEnv | None = None
        # the spec, from one environment built in this process (checks the env id and options)
        with make_env(cfg.env) as probe_env:
            self.spec: TeamSpec = probe_env.spec
        self.learner = Learner(cfg, self.spec)  # checks the algorithm against the team and the --encoder
        self.policy = self.learner.policy
        self._check_resume_steps()
        check_log_dataset(cfg.log_dataset, cfg.out, cfg.resume)
        self.replay: ReplayLog | None = None
        # only now, with every input checked, the run directory is created (or reopened)
        self.run = RunDir(
            cfg.out,
            cfg,
            resume=cfg.resume,
            tensorboard=cfg.tensorboard,
            ignore_on_resume=("resume", "steps", "out", "seeds", "device", *unrecorded),
        )
        self.state = TrainState(
            update=0,
            env_steps=0,
            episodes=[0] * self.n_envs,
            episode_step=[0] * self.n_envs,
            aligned=True,
            last_eval=0,
            last_checkpoint=0,
            wall_s=0.0,
        )
        self._restore()
        self.last_eval_return = float("nan")
        self.start_clock()  # started again once the environments are up (start_envs)

    def _check_resume_steps(self) -> None:
        """``--resume`` with ``--steps`` below what the run has already trained: a UserError, before anything is
        written."""
        from ma2cl.core.jsonio import read_json
        from ma2cl.core.runs import last_checkpoint

        cfg = self.cfg
        ckpt = last_checkpoint(cfg.out) if cfg.resume else None
        if ckpt is None:
            return
        saved = read_json(ckpt / "training_state" / "state.json")
        if int(saved.get("update", 0)) > self.n_updates:
            done = int(saved.get("env_steps", 0))
            raise UserError(
                f"--steps {cfg.steps}: the run in --out {cfg.out} has already trained {done} steps; "
                f"pass --steps {done} or more to continue it"
            )

    def _restore(self) -> None:
        """On ``--resume``: weights, optimisers, random generators and counters of the last checkpoint."""
        from ma2cl.core.runs import Checkpoint, load_checkpoint

        cfg, run = self.cfg, self.run
        ckpt_dir = run.last_checkpoint() if cfg.resume else None
        if ckpt_dir is not None:
            saved = load_checkpoint(
                ckpt_dir, Checkpoint(0, self.learner.modules(), self.learner.optimizers, {}, {}), self.np_rng
            )
            self.state.update({k: saved[k] for k in self.state if k in saved})  # type: ignore[typeddict-item]
            run.truncate_metrics(self.state["env_steps"])
            if not self.state["aligned"] and not self.done:
                print(
                    f"resume: {ckpt_dir.name} was written mid-episode; the environments start new episodes "
                    f"(training state is restored exactly)"
                )
        elif cfg.resume:
            run.truncate_metrics(-1)  # the rows of the attempt that stopped before its first checkpoint
            print(f"resume: {cfg.out} has no checkpoint yet; starting from the beginning")

    @property
    def done(self) -> bool:
        """Every update of ``--steps`` has run."""
        return self.state["update"] >= self.n_updates

    def start_envs(self) -> None:
        """Start the K environments (episode seeds continue from the state), the buffer and the progress bar."""
        from ma2cl.collect.vec import VecTeamEnv
        from ma2cl.core.progress import progress
        from ma2cl.finetune.buffer import RolloutBuffer

        cfg, K = self.cfg, self.n_envs
        self.buf = RolloutBuffer(self.spec, self.rollout_steps, K)
        if cfg.log_dataset is not None:
            finished = sum(self.state["episodes"])  # episodes of the checkpoint resumed from (0 on a new run)
            self.replay = open_replay_log(
                cfg.log_dataset, self.spec, self.run.path, cfg.algo, cfg.seed, self.state["env_steps"], finished
            )
        self.vec = VecTeamEnv(
            cfg.env, K, seed=cfg.seed, workers=cfg.workers, seed_fn=EpisodeSeeds(cfg.seed, self.state["episodes"])
        )
        first = self.vec.reset()
        if self.replay is not None:
            self.replay.start(first, self.vec.seed_fn)
        self.obs, self.global_state = _to_tensor(first.obs), _to_tensor(first.global_state.astype(np.float32))
        self.episode_step = np.zeros(K, np.int64)
        self.bar = progress(
            self.n_updates * self.per_update,
            desc=f"finetune {cfg.algo}",
            unit="step",
            initial=self.state["env_steps"],
            enabled=cfg.progress,
        )
        self.start_clock()

    def start_clock(self) -> None:
        """Start timing this start of the run: ``perf/steps_per_s`` counts from here, ``wall_s`` continues."""
        self.t_start, self.steps_start = time.perf_counter(), self.state["env_steps"]
        self.wall_start = self.state["wall_s"]

    def elapsed(self) -> float:
        """``wall_s`` now: the restored state's seconds plus this start's."""
        return self.wall_start + time.perf_counter() - self.t_start

    def rollout(self, times: PhaseTimes) -> list[float]:
        """Act for ``rollout`` steps in every environment into the buffer, then GAE; -> returns of finished episodes."""
        t0 = time.perf_counter()
        policy, buf, vec, learner = self.policy, self.buf, self.vec, self.learner
        assert vec is not None, "start_envs() first"
        T = self.rollout_steps
        policy.eval()
        finished: list[float] = []
        obs, gs = self.obs, self.global_state
        for t in range(T):
            self._check_env_data(t, observation=obs, global_state=gs)
            buf.obs[t], buf.global_state[t] = obs, gs
            actions, log_prob, values = learner.act(obs, gs)
            env_actions = actions.numpy()
            if self.spec.act_kind == "continuous":
                env_actions = np.clip(env_actions, -1.0, 1.0)
            t_env = time.perf_counter()
            b = vec.step(env_actions)
            times.env_s += time.perf_counter() - t_env
            if self.replay is not None:
                self.replay.record(env_actions, b)
            finished += self.record_step(t, b, actions, log_prob, values)
            obs, gs = _to_tensor(b.obs), _to_tensor(b.global_state.astype(np.float32))
        self.obs, self.global_state = obs, gs
        if self.replay is not None:
            self.replay.end_rollout()
        self._check_env_data(T, observation=obs, global_state=gs)
        buf.obs[T], buf.global_state[T] = obs, gs
        buf.values[T] = learner.values(obs, gs)
        learner.compute_returns(buf)
        times.rollout_s = time.perf_counter() - t0
        return finished

    def record_step(
        self, t: int, b, actions: torch.Tensor, log_prob: torch.Tensor, values: torch.Tensor, envs: slice = slice(None)
    ) -> list[float]:
        """Rollout step t of this run's environments into the buffer: the policy's outputs, and the part ``envs``
        of the vectorised step ``b`` (all of it, or this seed's environments in a seed batch); counts finished
        episodes (their final values for bootstrapping) -> their returns."""
        buf = self.buf
        buf.actions[t], buf.log_prob[t], buf.values[t] = actions, log_prob, values
        buf.rewards[t] = _to_tensor(b.reward[envs])
        self._check_env_data(t, reward=buf.rewards[t])
        buf.terminated[t], buf.truncated[t] = _to_tensor(b.terminated[envs]), _to_tensor(b.truncated[envs])
        self.episode_step += 1
        buf.final_values[t] = 0.0
        done = b.done[envs]
        if not done.any():
            return []
        ix = np.flatnonzero(done)
        final_obs, final_gs = b.final_obs[envs][ix], b.final_global_state[envs][ix].astype(np.float32)
        buf.final_values[t, torch.from_numpy(ix)] = self.learner.values(
            _to_tensor(final_obs), _to_tensor(final_gs), raw=True
        )
        self.episode_step[ix] = 0
        for i in ix:
            self.state["episodes"][i] += 1
        return [float(r) for r in b.episode_return[envs][ix]]

    def _check_env_data(self, t: int, **fields: torch.Tensor) -> None:
        """UserError naming the environments when an observation, global state or reward ([K, ...]) of rollout
        step ``t`` is NaN or infinite: caught before the policy sees it, so it is not blamed on the actions."""
        for name, x in fields.items():
            if x.is_floating_point() and not bool(torch.isfinite(x).all()):
                bad = (~torch.isfinite(x)).reshape(x.shape[0], -1).any(1).nonzero().flatten().tolist()
                what = name.replace("_", " ")
                raise UserError(
                    f"{self.cfg.env.env}: environment(s) {bad} returned a non-finite {what} at rollout "
                    f"step {t} of update {self.state['update'] + 1}; check the environment options "
                    f"(the simulation diverged, or an observation/reward is undefined)"
                )

    def update(self, times: PhaseTimes) -> dict[str, float]:
        """PPO epochs over the buffer (learning rates decayed first with ``--lr-decay``); advance the counters.

        A non-finite loss, gradient or weight ends the job with a UserError naming the update (nothing of it is
        checkpointed)."""
        if self.cfg.lr_decay:
            self.learner.set_lr_fraction(1.0 - self.state["update"] / self.n_updates)
        t0 = time.perf_counter()
        try:
            metrics = self.learner.update(self.buf)
        except NonFiniteUpdate as e:
            raise UserError(self._nonfinite_message(str(e), self.state["update"] + 1)) from None
        times.update_s = time.perf_counter() - t0
        self.advance()
        return metrics

    def advance(self) -> None:
        """The counters after an update: updates, environment steps, the environments' episode positions."""
        self.state["update"] += 1
        self.state["env_steps"] += self.per_update
        self.state["episode_step"] = self.episode_step.tolist()
        self.state["aligned"] = bool((self.episode_step == 0).all())

    def _nonfinite_message(self, what: str, update: int) -> str:
        """One line: which update (1-based) went non-finite, the likely cause (flags to change), the checkpoint
        that stays."""
        cfg, u = self.cfg, update - 1
        lrs = f"--lr {cfg.lr}" + (f" / --critic-lr {cfg.critic_lr}" if "critic" in self.learner.optimizers else "")
        aux = f", or --aux-weight {cfg.aux_weight}" if cfg.aux != "none" else ""
        last = self.run.last_checkpoint()
        kept = (
            f"{last} is unchanged"
            if last is not None
            else f"no checkpoint was written (remove --out {self.run.path} to start again with other options)"
        )
        return (
            f"finetune: update {u + 1} (env steps {u * self.per_update}-{(u + 1) * self.per_update}): {what}; "
            f"likely a learning rate too high for this model: retry with a smaller {lrs}{aux} "
            f"(or --max-grad-norm); {kept}"
        )

    def log(self, metrics: dict[str, float], finished: list[float], times: PhaseTimes) -> None:
        """One metrics row per update (train/*, perf/*), then evaluation and checkpoint when they are due."""
        cfg, state = self.cfg, self.state
        self.bar.update(self.per_update)
        sps = (state["env_steps"] - self.steps_start) / max(time.perf_counter() - self.t_start, 1e-9)
        row = {f"train/{k}": v for k, v in metrics.items()}
        row.update(
            {
                "perf/steps_per_s": sps,
                "perf/rollout_s": times.rollout_s,
                "perf/env_s": times.env_s,
                "perf/update_s": times.update_s,
                "perf/wall_s": self.elapsed(),
            }
        )
        if finished:
            row["train/episode_return"] = float(np.mean(finished))
        self.run.log(state["env_steps"], **row)
        last = self.done
        if (cfg.eval_every and crossed(state["last_eval"], state["env_steps"], cfg.eval_every)) or (
            last and cfg.final_eval
        ):
            self.last_eval_return = self.evaluate()
        self.bar.set_postfix_str(
            f"return {row.get('train/episode_return', float('nan')):.1f} eval {self.last_eval_return:.1f}"
        )
        if crossed(state["last_checkpoint"], state["env_steps"], cfg.checkpoint_every) or last:
            self.checkpoint()

    def evaluate(self) -> float:
        """Deterministic episodes on the run's fixed evaluation seeds; logs and returns their mean return."""
        from ma2cl.core.seeds import eval_seeds
        from ma2cl.finetune.evaluate import run_episodes
        from ma2cl.finetune.policy import TrainedPolicy

        self.policy.eval()
        res = run_episodes(
            TrainedPolicy(self.policy, deterministic=True),
            self.cfg.env,
            eval_seeds(self.cfg.seed, self.cfg.eval_episodes),
        )
        self.run.log(
            self.state["env_steps"], **{"eval/mean_return": res["mean_return"], "eval/std_return": res["std_return"]}
        )
        self.state["last_eval"] = self.state["env_steps"]
        return res["mean_return"]

    def checkpoint(self) -> None:
        """Write ``checkpoints/<env_steps>`` (weights, optimisers, random generators, counters) and ``last``."""
        from ma2cl.core.runs import Checkpoint, save_checkpoint
        from ma2cl.finetune.policy import describe_policy

        learner = self.learner
        bad = nonfinite_tensors(learner.modules())
        if bad:  # never replace a good checkpoints/last with NaN weights
            raise UserError(
                self._nonfinite_message(
                    f"non-finite weights ({', '.join(bad[:3])}), not checkpointed", self.state["update"]
                )
            )
        meta = {"policy": describe_policy(self.policy), "encoder": self.policy.encoder.describe()}
        # counted before saving, so that a run resumed from this checkpoint knows it was written (no second one
        # at its first update)
        self.state["last_checkpoint"] = self.state["env_steps"]
        self.state["wall_s"] = round(self.elapsed(), 3)
        save_checkpoint(
            self.run.path,
            Checkpoint(
                self.state["env_steps"], learner.modules(), learner.optimizers, {}, dict(self.state), module_meta=meta
            ),
            self.np_rng,
        )

    def finish(self) -> None:
        """After the last update: close the progress bar; checkpoint unless the last update did; say where the
        output went."""
        self.bar.close()
        if self.state["last_checkpoint"] != self.state["env_steps"]:
            self.checkpoint()
        cfg, path = self.cfg, self.run.path
        ret = f", eval mean return {self.last_eval_return:.1f}" if math.isfinite(self.last_eval_return) else ""
        print(
            f"finetune: {self.state['env_steps']} steps of {cfg.algo} on {cfg.env.env}{ret}; policy in "
            f"{path / 'checkpoints' / 'last'}, metrics in {path / 'metrics.jsonl'}",
            flush=True,
        )
        if self.replay is not None:
            print(f"finetune: {self.replay.summary()}", flush=True)

    def close(self) -> None:
        """Stop the environment workers, close the run's metric files and its --log-dataset (also after an
        error)."""
        if self.vec is not None:
            self.vec.close()
        try:
            if self.replay is not None:
                self.replay.close()
        finally:
            self.run.close()


def train_until_done(job: Any, out: Path) -> None:
    """Start the environments of ``job`` (a :class:`FinetuneJob`, or ``batch.SeedBatch`` for ``--seeds``), then
    rollout, update and log until it holds its steps. An environment worker that dies (e.g. killed out of memory)
    stops it with one line saying how to continue from the checkpoints in ``out``."""
    from ma2cl.collect.vec import WorkerDied

    try:
        job.start_envs()
        while not job.done:
            times = PhaseTimes()
            finished = job.rollout(times)
            metrics = job.update(times)
            job.log(metrics, finished, times)
    except WorkerDied as e:
        raise UserError(
            f"finetune: {e}; the checkpoints in {out} are kept: run the same command with --resume to continue "
            f"from the last one (fewer --envs or --seeds per process need less memory)"
        ) from None


def finetune(cfg: FinetuneConfig) -> Path:
    """Train (or resume) one fine-tuning run; returns the run directory.

    Every input is checked before the run directory is created; ``--resume`` of a run that already holds
    ``--steps`` says so and trains nothing. With ``--seeds``: every seed's run in one batched process
    (:func:`ma2cl.finetune.batch.finetune_seeds`)."""
    if cfg.seeds:
        from ma2cl.finetune.batch import finetune_seeds

        return finetune_seeds(cfg)
    cfg, unrecorded = legacy_defaults(cfg)
    job = FinetuneJob(resolve(cfg), unrecorded)
    if job.done:
        job.close()
        print(
            f"finetune: --out {job.run.path} already holds {job.state['env_steps']} steps (--steps {cfg.steps}); "
            f"nothing to train; pass a larger --steps to continue",
            flush=True,
        )
        return job.run.path
    try:
        train_until_done(job, job.run.path)
        job.finish()
    finally:
        job.close()
    return job.run.path
