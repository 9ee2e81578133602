"""Building policies (fresh or from a pretrained encoder) and loading trained runs as behaviour policies.

``build_policy`` makes the actor-critic of ``--algo`` with its encoder in attribute ``.encoder``;
``--encoder RUN`` loads a pretraining checkpoint there with the same keys (no remapping).
``load_policy(run_dir, spec)`` turns a trained fine-tuning run into an object the collector drives::

    policy = load_policy("runs/mat-cheetah", env.spec)
    step = env.reset(seed=0); policy.reset(step, seed=0)
    while not (step.terminated or step.truncated):
        step = env.step(policy.act(step))              # [N, A] float32 (or [N] int64)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import Tensor, nn

from ma2cl.core.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError
from ma2cl.core.runs import nonfinite_keys

POLICY_FORMAT = 1


class Policy(Protocol):
    """The actor-critic an algorithm trains: an ``nn.Module`` with these members (what the trainer,
    evaluation and :class:`TrainedPolicy` use; ``finetune/algorithms.py`` registers one builder per algorithm).

    Shapes: obs [B, N, *obs_shape] (float32, or uint8 images), global_state [B, S] float32,
    actions [B, N, A] float32 (or [B, N] int64 for discrete actions); values [B, N]; log-probs and entropies
    [B, N, A] per action dimension for continuous actions (0 at padded entries), [B, N] for discrete ones
    (the PPO loss takes one ratio per dimension or sums them, ``--ratio``).
    Optimisers and checkpoints are named after the parameter groups: ``actor`` (``actor_parameters``,
    which include the encoder's) and ``critic`` (``critic_parameters``; none = no critic optimiser).
    """

    algo: str
    """The registry name of the algorithm (recorded in ``policy.json``)."""
    spec: TeamSpec
    """The team the policy acts for."""
    encoder: nn.Module
    """The observation encoder (a pretrain ``Encoder``), checkpointed as module ``encoder``."""

    def act(
        self, obs: Tensor, global_state: Tensor, deterministic: bool = False, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Rollout: -> actions, log_prob, values (``deterministic``: the mean / most likely action). ``noise``:
        the sampling randomness (``distributions.action_noise(spec, B)``; drawn by the policy when None)."""
        ...

    def evaluate_actions(self, obs: Tensor, global_state: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Training pass over given actions -> log_prob, entropy, values (with gradients)."""
        ...

    def values(self, obs: Tensor, global_state: Tensor) -> Tensor:
        """-> values [B, N] (normalised when the trainer uses a ValueNorm)."""
        ...

    def actor_parameters(self) -> list[nn.Parameter]:
        """Parameters of the actor optimiser (with the encoder's)."""
        ...

    def critic_parameters(self) -> list[nn.Parameter]:
        """Parameters of a separate critic optimiser (empty when actor and critic share one)."""
        ...

    # provided by nn.Module
    def train(self, mode: bool = True) -> Any: ...
    def eval(self) -> Any: ...
    def parameters(self, recurse: bool = True) -> Iterator[nn.Parameter]: ...


POLICY_MEMBERS: tuple[str, ...] = tuple(
    sorted({*Policy.__annotations__, *(n for n, v in vars(Policy).items() if callable(v) and not n.startswith("_"))})
)
"""The names a policy must have (``isinstance`` cannot check them: nn.Module keeps submodules out of ``__dict__``)."""


def check_policy(policy: object, algo: str) -> None:
    """TypeError naming the algorithm when its builder returned something that is not a Policy nn.Module."""
    missing = [m for m in POLICY_MEMBERS if not hasattr(policy, m)]
    if missing or not isinstance(policy, nn.Module):
        raise TypeError(
            f"algorithm '{algo}': its builder returned a {type(policy).__name__}, expected an nn.Module "
            f"with every member of finetune.policy.Policy (missing: {', '.join(missing) or 'none'})"
        )


PolicyBuilder = Callable[[Any, TeamSpec, nn.Module], "Policy"]
"""(resolved FinetuneConfig, spec, encoder) -> the policy, with ``encoder`` as its ``.encoder``."""


@dataclass(frozen=True)
class Algorithm:
    """One fine-tuning algorithm: its policy builder, presets and capabilities."""

    name: str
    """The ``--algo`` value (and the ``algo`` recorded in ``policy.json``)."""
    summary: str
    """One line for ``--help``."""
    build: PolicyBuilder
    """Builds the policy from the resolved config, the team's spec and the (fresh or pretrained) encoder."""
    presets: Mapping[str, Mapping[str, Any]]
    """Benchmark preset name -> the preset fields it sets (the rest from ``presets.BASE``); an entry ``default``
    holds the algorithm's own values under ``--preset default``."""
    encoder_kinds: tuple[str, ...]
    """Encoder kinds (``EncoderConfig.kind``) it accepts as its ``.encoder``, fresh or pretrained."""
    default_encoder: Mapping[str, str]
    """Observation kind (``spec.obs_kind``: state, image) -> the fresh encoder kind of ``--encoder-kind auto``
    (an observation kind it cannot encode is left out)."""
    action_kinds: tuple[str, ...] = ("continuous", "discrete")
    """Action kinds (``spec.act_kind``) it can act in."""
    needs_global_state: bool = False
    """True when it reads ``global_state`` (e.g. a centralised critic): envs without one are refused."""

    def __post_init__(self) -> None:
        wrong = {k for k in self.default_encoder.values() if k not in self.encoder_kinds}
        if wrong:
            raise ValueError(
                f"algorithm '{self.name}': default encoder kinds {sorted(wrong)} are not in its "
                f"encoder_kinds {self.encoder_kinds}"
            )

    def default_encoder_kind(self, spec: TeamSpec) -> str:
        """The fresh encoder kind for ``--encoder-kind auto``: chosen by the observation kind of ``spec``."""
        if spec.obs_kind not in self.default_encoder:
            raise UserError(
                f"--algo {self.name}: {spec.env_id} has {spec.obs_kind} observations; {self.name} has "
                f"encoders for {' and '.join(self.default_encoder)} observations only"
            )
        return self.default_encoder[spec.obs_kind]

    def check_team(self, spec: TeamSpec) -> None:
        """UserError naming ``--algo`` when the environment of ``spec`` is one this algorithm cannot train on."""
        if spec.act_kind not in self.action_kinds:
            raise UserError(
                f"--algo {self.name}: {spec.env_id} has {spec.act_kind} actions; {self.name} acts in "
                f"{' or '.join(self.action_kinds)} action spaces only"
            )
        if self.needs_global_state and spec.global_state_size < 1:
            raise UserError(f"--algo {self.name}: needs a global state (centralised critic), {spec.env_id} has none")

    def check_encoder_kind(self, kind: str, source: str) -> None:
        """UserError naming ``source`` when an encoder of ``kind`` cannot be this algorithm's ``.encoder``."""
        if kind in self.encoder_kinds:
            return
        from ma2cl.finetune.algorithms import ALGORITHMS

        others = [a.name for a in ALGORITHMS.values() if kind in a.encoder_kinds]
        instead = f"use --algo {' or '.join(others)}, or " if others else "use "
        raise UserError(
            f"{source}: encoder kind '{kind}' cannot be the encoder of --algo {self.name} (it takes "
            f"kind {' or '.join(self.encoder_kinds)}); {instead}an encoder pretrained with kind "
            f"{' or '.join(self.encoder_kinds)}"
        )


def encoder_kind(cfg, spec: TeamSpec) -> str:
    """The encoder kind a fresh policy uses: ``--encoder-kind``, or (auto) the algorithm's default for the
    observation kind of ``spec`` (MAPPO: cnn for images, mlp for state vectors; MAT: mat)."""
    from ma2cl.finetune.algorithms import get_algorithm

    if cfg.encoder_kind != "auto":
        return cfg.encoder_kind
    return get_algorithm(cfg.algo).default_encoder_kind(spec)


def build_encoder_for(cfg, spec: TeamSpec) -> nn.Module:
    """A fresh encoder from the config's encoder fields, or the pretrained one of ``cfg.encoder`` (built for
    ``spec``, checked against it and against the algorithm)."""
    from ma2cl.core.runs import resolve_checkpoint
    from ma2cl.finetune.algorithms import get_algorithm
    from ma2cl.pretrain.encoders import EncoderConfig, build_encoder, load_encoder

    algorithm = get_algorithm(cfg.algo)
    if cfg.encoder is None:
        kind = encoder_kind(cfg, spec)
        algorithm.check_encoder_kind(kind, "--encoder-kind")
        enc_cfg = EncoderConfig(
            kind=kind,  # type: ignore[arg-type]  # one of the algorithm's encoder kinds, checked above embed_dim=cfg.embed_dim, hidden=cfg.hidden, layers=cfg.layers, blocks=cfg.blocks, heads=cfg.heads
        )
        return build_encoder(enc_cfg, spec)
    source = f"--encoder {cfg.encoder}"
    encoder = load_encoder(Path(cfg.encoder), spec=spec, source=source)  # this team's spec
    algorithm.check_encoder_kind(encoder.cfg.kind, source)
    check_finite_weights(
        encoder,
        resolve_checkpoint(Path(cfg.encoder)) / "encoder.safetensors",
        source,
        "the pretraining run diverged: pretrain again with a smaller --lr, or pass an earlier "
        "checkpoint directory of that run",
    )
    return encoder


def check_finite_weights(module: nn.Module, file: Path, source: str, cause: str) -> None:
    """UserError naming ``file`` (loaded into ``module``) when one of its weights is NaN or infinite."""
    bad = nonfinite_keys(module)
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise UserError(
            f"{source}: {file} holds non-finite weights (NaN or Inf in {', '.join(bad[:3])}{more}); {cause}"
        )


def build_policy(cfg, spec: TeamSpec, encoder: nn.Module | None = None) -> Policy:
    """The actor-critic of ``cfg.algo`` for ``spec``; ``encoder`` defaults to :func:`build_encoder_for`."""
    from ma2cl.finetune.algorithms import get_algorithm

    algorithm = get_algorithm(cfg.algo)
    algorithm.check_team(spec)
    encoder = build_encoder_for(cfg, spec) if encoder is None else encoder
    policy = algorithm.build(cfg, spec, encoder)
    check_policy(policy, algorithm.name)
    return policy


def describe_policy(policy: Policy) -> dict:
    """``policy.json``: format, algorithm and the spec the policy was built for."""
    return {"format": POLICY_FORMAT, "algo": policy.algo, "spec": policy.spec.to_json()}


def obs_tensor(obs: np.ndarray) -> torch.Tensor:
    """Observations from the env (float32 or uint8) as a tensor without copying."""
    return torch.from_numpy(np.ascontiguousarray(obs))


class TrainedPolicy:
    """A trained run as a behaviour policy (``ma2cl.collect.policies.BehaviourPolicy``):
    ``reset(step, seed)``, ``act(step) -> [N, A]`` (or [N] discrete), ``describe()``."""

    def __init__(self, policy: nn.Module, deterministic: bool, run_dir: Path | None = None):
        self.policy = policy.eval()
        self.device = next(policy.parameters()).device
        self.spec: TeamSpec = policy.spec
        self.deterministic = deterministic
        self.run_dir = run_dir

    def reset(self, step: TeamStep, seed: int | None = None) -> None:
        """Start of an episode: ``seed`` reseeds torch's global generator, which samples the actions
        (the policies are memoryless; nothing else to clear)."""
        if seed is not None:
            torch.manual_seed(int(seed))

    def describe(self) -> dict:
        """What a dataset records as its behaviour policy."""
        run_dir = str(Path(self.run_dir).resolve()) if self.run_dir is not None else None
        return {"name": "run", "run_dir": run_dir, "deterministic": self.deterministic}

    @torch.no_grad()
    def act(self, step: TeamStep) -> np.ndarray:
        obs = obs_tensor(step.obs)[None]
        gs = torch.as_tensor(np.asarray(step.global_state, np.float32))[None]
        return self._actions(obs, gs)[0]

    @torch.no_grad()
    def act_batch(self, obs: np.ndarray, global_state: np.ndarray) -> np.ndarray:
        """obs [K, N, ...], global_state [K, S] -> actions [K, N, A] (or [K, N])."""
        return self._actions(obs_tensor(obs), torch.as_tensor(np.asarray(global_state, np.float32)))

    def _actions(self, obs: torch.Tensor, gs: torch.Tensor) -> np.ndarray:
        """The policy's actions for CPU inputs, on the policy's device (sampling noise from the CPU generator)."""
        from ma2cl.finetune.distributions import action_noise

        dev = self.device
        noise = None if self.deterministic else action_noise(self.spec, obs.shape[0]).to(dev)
        actions, _, _ = self.policy.act(obs.to(dev), gs.to(dev), deterministic=self.deterministic, noise=noise)
        out = actions.cpu().numpy()
        return out.astype(np.int64) if self.spec.act_kind == "discrete" else np.clip(out, -1, 1).astype(np.float32)


def load_trained(run_dir: Path) -> tuple[Any, nn.Module, Path]:
    """(resolved FinetuneConfig, policy with trained weights, checkpoint dir) of a fine-tuning run: ``run_dir`` is
    the run directory (its last checkpoint is loaded) or one checkpoint of it (``RUN/checkpoints/<step>``)."""
    from ma2cl.core.config import load_json
    from ma2cl.core.jsonio import read_json
    from ma2cl.core.runs import CHECKPOINTS, load_module, resolve_checkpoint
    from ma2cl.finetune.train import FinetuneConfig
    from ma2cl.pretrain.encoders import load_encoder

    run_dir, ckpt = Path(run_dir), None
    if (run_dir / "training_state").is_dir() and run_dir.parent.name == CHECKPOINTS:  # one checkpoint of a run
        run_dir, ckpt = run_dir.parent.parent, run_dir
    if not (run_dir / "config.json").is_file():
        raise UserError(f"{run_dir}: no config.json (expected a run directory written by 'ma2cl finetune')")
    cfg = load_json(FinetuneConfig, run_dir / "config.json")
    ckpt = resolve_checkpoint(run_dir) if ckpt is None else ckpt
    if not (ckpt / "policy.json").is_file():
        raise UserError(f"{ckpt}: no policy.json (expected a checkpoint written by 'ma2cl finetune')")
    meta = read_json(ckpt / "policy.json")
    spec = TeamSpec.from_json(meta["spec"])
    encoder = load_encoder(ckpt)
    policy = build_policy(cfg, spec, encoder=encoder)
    load_module(ckpt, "policy", policy)
    check_finite_weights(
        policy,
        ckpt / "policy.safetensors",
        str(run_dir),
        "the checkpoint was written by a diverged run; use an earlier checkpoint directory",
    )
    return cfg, policy, ckpt


def load_policy(run_dir: Path, spec: TeamSpec, deterministic: bool = False, source: str | None = None) -> TrainedPolicy:
    """A trained fine-tuning run (its last checkpoint) as a behaviour policy for environments of ``spec``.

    ``deterministic`` picks the mean / most likely action; otherwise actions are sampled with
    torch's global generator (seed it for reproducible collection). ``source`` starts error messages
    (default ``load_policy(RUN)``; the collector's ``--policy RUN``).
    """
    _, policy, ckpt = load_trained(run_dir)
    policy.spec.check_compatible(spec, source or f"load_policy({run_dir})")
    return TrainedPolicy(policy, deterministic, run_dir=Path(run_dir))


def load_behaviour_policy(run_dir: Path, spec: TeamSpec, deterministic: bool = False) -> TrainedPolicy:
    """``ma2cl collect --policy RUN_DIR`` (entry point ``run`` of group ``ma2cl.behaviour_policies``):
    :func:`load_policy` on one torch thread, as each collection worker computes on one core."""
    torch.set_num_threads(1)
    return load_policy(run_dir, spec, deterministic, source=f"--policy {run_dir}")
