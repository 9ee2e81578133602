"""Building policies (fresh or from a pretrained encoder) and loading trained runs as behaviour policies.

``build_policy`` makes the actor-critic of ``--algo`` with its encoder in attribute ``.encoder``;
``--encoder RUN`` loads a pretraining checkpoint there with the same keys (no remapping).
``load_policy(run_dir, spec)`` turns a trained fine-tuning run into an object the collector drives::

    policy = load_policy("runs/mat-cheetah", env.spec)
    step = env.reset(seed=0); policy.reset(step)
    while not (step.terminated or step.truncated):
        step = env.step(policy.act(step))              # [N, A] float32 (or [N] int64)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ma2cl.collect.env import TeamSpec, TeamStep
from ma2cl.core.errors import UserError

POLICY_FORMAT = 1


def encoder_kind(cfg) -> str:
    """The encoder kind a fresh policy uses: MAT needs ``mat``; MAPPO ``cnn`` for images, else ``mlp``."""
    if cfg.encoder_kind != "auto":
        return cfg.encoder_kind
    if cfg.algo == "mat":
        return "mat"
    return "cnn" if cfg.env.obs == "rgb" and cfg.env.env.startswith("drones/") else "mlp"


def _check_architecture(algo: str, kind: str, source: str) -> None:
    if algo == "mat" and kind != "mat":
        raise UserError(f"{source}: encoder kind '{kind}' cannot be the encoder of MAT; --algo mat needs an "
                        f"encoder pretrained with kind 'mat' (or use --algo mappo)")
    if algo == "mappo" and kind == "mat":
        raise UserError(f"{source}: encoder kind 'mat' mixes agents and cannot be MAPPO's per-agent actor base; "
                        f"use --algo mat, or an encoder pretrained with kind 'mlp' or 'cnn'")


def build_encoder_for(cfg, spec: TeamSpec) -> nn.Module:
    """A fresh encoder from the config's encoder fields, or the pretrained one of ``cfg.encoder``."""
    from ma2cl.pretrain.encoders import EncoderConfig, build_encoder, check_encoder_fits

    if cfg.encoder is None:
        kind = encoder_kind(cfg)
        _check_architecture(cfg.algo, kind, "--encoder-kind")
        enc_cfg = EncoderConfig(kind=kind, embed_dim=cfg.embed_dim, hidden=cfg.hidden, layers=cfg.layers,
                                blocks=cfg.blocks, heads=cfg.heads)
        return build_encoder(enc_cfg, spec)
    from ma2cl.core.config import from_dict
    from ma2cl.core.runs import load_module, read_json, resolve_checkpoint

    source = f"--encoder {cfg.encoder}"
    ckpt = resolve_checkpoint(Path(cfg.encoder))
    meta = ckpt / "encoder.json"
    if not meta.is_file():
        raise UserError(f"{source}: {ckpt} has no encoder.json (expected a run of 'ma2cl pretrain' "
                        f"or 'ma2cl finetune')")
    desc = read_json(meta)
    check_encoder_fits(desc, spec, source)
    enc_cfg = from_dict(EncoderConfig, desc["config"], str(meta))
    _check_architecture(cfg.algo, enc_cfg.kind, source)
    encoder = build_encoder(enc_cfg, spec)            # this team's spec; weights do not depend on it
    load_module(ckpt, "encoder", encoder)
    return encoder


def build_policy(cfg, spec: TeamSpec, encoder: nn.Module | None = None) -> nn.Module:
    """The actor-critic of ``cfg.algo`` for ``spec``; ``encoder`` defaults to :func:`build_encoder_for`."""
    from ma2cl.finetune.mappo import MAPPOPolicy
    from ma2cl.finetune.mat import MATPolicy

    if spec.global_state_size < 1 and cfg.algo == "mappo":
        raise UserError(f"{spec.env_id}: MAPPO's centralised critic needs a global state, the env has none")
    encoder = build_encoder_for(cfg, spec) if encoder is None else encoder
    if cfg.algo == "mappo":
        return MAPPOPolicy(spec, encoder, critic_hidden=cfg.hidden, critic_layers=cfg.layers, gain=cfg.gain,
                           init_std=cfg.init_std)
    return MATPolicy(spec, encoder, blocks=cfg.blocks, heads=cfg.heads, gain=cfg.gain, init_std=cfg.init_std)


def describe_policy(policy: nn.Module) -> dict:
    return {"format": POLICY_FORMAT, "algo": policy.algo, "spec": policy.spec.to_json()}


def obs_tensor(obs: np.ndarray) -> torch.Tensor:
    """Observations from the env (float32 or uint8) as a tensor without copying."""
    return torch.from_numpy(np.ascontiguousarray(obs))


class TrainedPolicy:
    """A trained run as a behaviour policy: ``reset(step)``, ``act(step) -> [N, A]`` (or [N] discrete)."""

    def __init__(self, policy: nn.Module, deterministic: bool):
        self.policy = policy.eval()
        self.spec: TeamSpec = policy.spec
        self.deterministic = deterministic

    def reset(self, step: TeamStep) -> None:
        """Start of an episode (the policies are memoryless; nothing to clear)."""

    @torch.no_grad()
    def act(self, step: TeamStep) -> np.ndarray:
        obs = obs_tensor(step.obs)[None]
        gs = torch.as_tensor(np.asarray(step.global_state, np.float32))[None]
        actions, _, _ = self.policy.act(obs, gs, deterministic=self.deterministic)
        out = actions[0].numpy()
        return out.astype(np.int64) if self.spec.act_kind == "discrete" else np.clip(out, -1, 1).astype(np.float32)

    @torch.no_grad()
    def act_batch(self, obs: np.ndarray, global_state: np.ndarray) -> np.ndarray:
        """obs [K, N, ...], global_state [K, S] -> actions [K, N, A] (or [K, N])."""
        actions, _, _ = self.policy.act(obs_tensor(obs), torch.as_tensor(np.asarray(global_state, np.float32)),
                                        deterministic=self.deterministic)
        out = actions.numpy()
        return out.astype(np.int64) if self.spec.act_kind == "discrete" else np.clip(out, -1, 1).astype(np.float32)


def load_trained(run_dir: Path) -> tuple[object, nn.Module, Path]:
    """(resolved FinetuneConfig, policy with trained weights, checkpoint dir) of a fine-tuning run."""
    from ma2cl.core.config import load_json
    from ma2cl.core.runs import load_module, read_json, resolve_checkpoint
    from ma2cl.finetune.train import FinetuneConfig
    from ma2cl.pretrain.encoders import load_encoder

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise UserError(f"{run_dir}: no config.json (expected a run directory written by 'ma2cl finetune')")
    cfg = load_json(FinetuneConfig, run_dir / "config.json")
    ckpt = resolve_checkpoint(run_dir)
    if not (ckpt / "policy.json").is_file():
        raise UserError(f"{ckpt}: no policy.json (expected a checkpoint written by 'ma2cl finetune')")
    meta = read_json(ckpt / "policy.json")
    spec = TeamSpec.from_json(meta["spec"])
    encoder = load_encoder(ckpt)
    policy = build_policy(cfg, spec, encoder=encoder)
    load_module(ckpt, "policy", policy)
    return cfg, policy, ckpt


def load_policy(run_dir: Path, spec: TeamSpec, deterministic: bool = False) -> TrainedPolicy:
    """A trained fine-tuning run (its last checkpoint) as a behaviour policy for environments of ``spec``.

    ``deterministic`` picks the mean / most likely action; otherwise actions are sampled with
    torch's global generator (seed it for reproducible collection).
    """
    _, policy, ckpt = load_trained(run_dir)
    policy.spec.check_compatible(spec, f"load_policy({run_dir})")
    return TrainedPolicy(policy, deterministic)
