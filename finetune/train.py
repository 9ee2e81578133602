"""Online fine-tuning: MAPPO or MAT on K environments in worker processes, optionally from a
pretrained encoder and with an auxiliary representation loss (MA2CL or MAJOR) trained jointly.

    ma2cl finetune mamujoco/HalfCheetah-2x3 --algo mappo --steps 1000000 --out runs/cheetah
    ma2cl finetune drones/leader_follower --algo mat --encoder runs/pretrain --aux ma2cl --out runs/lf

One iteration: a rollout of ``rollout`` steps in each of ``envs`` environments, GAE (bootstrapping
on time limits, not on terminations), then ``epochs`` x ``minibatches`` PPO updates; with ``--aux``
every minibatch also draws ``aux_batch`` windows from the rollout (never across an episode
boundary), adds ``aux_weight`` x the auxiliary loss, and updates the EMA targets.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

from ma2cl.collect.env import TeamSpec
from ma2cl.collect.registry import EnvConfig
from ma2cl.core.errors import UserError
from ma2cl.finetune.presets import auto_preset, preset_values
from ma2cl.finetune.seeds import EpisodeSeeds


@dataclass
class FinetuneConfig:
    """Train MAPPO or MAT online, optionally from a pretrained encoder (fields left unset come from --preset)."""

    env: Annotated[EnvConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=EnvConfig)
    """The environment and its options."""
    algo: Literal["mappo", "mat"] = "mappo"
    """Algorithm: mappo = shared actor + centralised critic, mat = Multi-Agent Transformer."""
    steps: int = 200_000
    """Environment steps to train for (joint team steps, all environments together)."""
    out: Path = Path("runs/finetune")
    """Run directory (config, metrics, checkpoints)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint."""
    seed: int = 0
    """Seed of the networks, sampling and environment episodes."""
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
    init_std: float = 0.5
    """Initial standard deviation of continuous actions (state-independent, learned)."""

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
    """Fresh encoder kind; auto = mat for MAT, cnn for images, else mlp."""

    # --- encoder reuse
    encoder: Path | None = None
    """Pretraining run (or checkpoint) whose encoder initialises the policy's encoder."""
    encoder_mode: Literal["finetune", "frozen"] = "finetune"
    """finetune = train the encoder with the policy; frozen = keep its weights fixed."""
    encoder_lr_scale: float = 1.0
    """Encoder learning rate = this x the actor learning rate (finetune mode)."""

    # --- auxiliary representation loss (joint training)
    aux: Literal["none", "ma2cl", "major"] = "none"
    """Auxiliary loss trained jointly with RL: ma2cl (masked attentive contrastive), major, or none."""
    aux_weight: float = 1.0
    """lambda: weight of the auxiliary loss."""
    aux_batch: int | None = None
    """Auxiliary minibatch size (windows drawn from the rollout buffer)."""
    aux_tau: float | None = None
    """EMA coefficient of the auxiliary targets (theta_bar <- (1 - tau) theta_bar + tau theta)."""

    # --- evaluation, checkpoints, logging
    eval_every: int = 50_000
    """Deterministic evaluation every this many env steps (0 = only at the end)."""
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
    tensorboard: bool = True
    """Also write TensorBoard event files."""
    progress: bool = True
    """Show a progress bar (a log line every 10 s off a terminal)."""


PRESET_FIELDS = ("envs", "rollout", "lr", "critic_lr", "epochs", "minibatches", "clip", "value_clip", "entropy",
                 "gamma", "gae_lambda", "max_grad_norm", "adam_eps", "gain", "hidden", "layers", "aux_batch",
                 "aux_tau")


def resolve(cfg: FinetuneConfig) -> FinetuneConfig:
    """Fill unset fields from the preset, validate, and return the resolved config."""
    preset = auto_preset(cfg.env.env) if cfg.preset == "auto" else cfg.preset
    values = preset_values(preset, cfg.algo)
    cfg = dataclasses.replace(cfg, preset=preset,
                              **{k: values[k] for k in PRESET_FIELDS if getattr(cfg, k) is None})
    positive = {"steps": cfg.steps, "envs": cfg.envs, "rollout": cfg.rollout, "epochs": cfg.epochs,
                "minibatches": cfg.minibatches, "hidden": cfg.hidden, "layers": cfg.layers,
                "aux_batch": cfg.aux_batch, "eval_episodes": cfg.eval_episodes, "threads": cfg.threads}
    for name, v in positive.items():
        if v < 1:
            raise UserError(f"--{name.replace('_', '-')} {v}: expected a positive number")
    if cfg.workers is not None and cfg.workers < 0:
        raise UserError(f"--workers {cfg.workers}: expected 0 (step in this process) or more")
    if cfg.workers is None or cfg.workers > cfg.envs:
        from ma2cl.collect.vec import default_workers

        cfg = dataclasses.replace(cfg, workers=default_workers(cfg.envs) if cfg.workers is None else cfg.envs)
    if cfg.envs * cfg.rollout < cfg.minibatches:
        raise UserError(f"--minibatches {cfg.minibatches}: more than the {cfg.envs * cfg.rollout} rows of a "
                        f"rollout (--envs x --rollout)")
    if not 0.0 < cfg.gamma <= 1.0 or not 0.0 <= cfg.gae_lambda <= 1.0:
        raise UserError(f"--gamma {cfg.gamma} / --gae-lambda {cfg.gae_lambda}: expected values in (0, 1]")
    if cfg.aux != "none" and cfg.encoder_mode == "frozen":
        raise UserError(f"--aux {cfg.aux} trains the encoder, but --encoder-mode frozen keeps it fixed; "
                        f"use --encoder-mode finetune or --aux none")
    if cfg.encoder is not None and not Path(cfg.encoder).exists():
        raise UserError(f"--encoder {cfg.encoder}: not found (expected a pretraining run directory)")
    if cfg.encoder_lr_scale < 0:
        raise UserError(f"--encoder-lr-scale {cfg.encoder_lr_scale}: expected >= 0")
    return cfg


# ----------------------------------------------------------------------------- the learner

GATHER_PER_EPOCH_BYTES = 64 * 2**20
"""Rollout fields up to this size are shuffled once per epoch; larger ones per minibatch."""


class Learner:
    """Policy, value normaliser, optimisers and the optional auxiliary objective; one PPO update."""

    def __init__(self, cfg: FinetuneConfig, spec: TeamSpec, policy: torch.nn.Module | None = None):
        from ma2cl.finetune.policy import build_policy
        from ma2cl.finetune.ppo import ValueNorm

        self.cfg, self.spec = cfg, spec
        self.policy = build_policy(cfg, spec) if policy is None else policy
        self.value_norm = ValueNorm() if cfg.value_norm else None
        encoder_params = list(self.policy.encoder.parameters())
        enc_ids = {id(p) for p in encoder_params}
        if cfg.encoder_mode == "frozen":
            for p in encoder_params:
                p.requires_grad_(False)
        self.objective = None
        aux_params: list[torch.nn.Parameter] = []
        if cfg.aux != "none":
            self.objective = build_aux_objective(cfg, self.policy.encoder, spec)
            own = {id(p) for p in self.policy.parameters()}
            aux_params = [p for p in self.objective.parameters() if p.requires_grad and id(p) not in own]
        actor_rest = [p for p in self.policy.actor_parameters() if id(p) not in enc_ids]
        groups = [{"params": actor_rest, "lr": cfg.lr}]
        if cfg.encoder_mode == "finetune":
            groups.append({"params": encoder_params, "lr": cfg.lr * cfg.encoder_lr_scale})
        if aux_params:
            groups.append({"params": aux_params, "lr": cfg.lr})
        # fused: one kernel per step for all parameters (about 4x faster than foreach for these small nets)
        self.optimizers = {"actor": torch.optim.Adam(groups, eps=cfg.adam_eps, fused=True)}
        critic = self.policy.critic_parameters()
        if critic:
            self.optimizers["critic"] = torch.optim.Adam([{"params": critic, "lr": cfg.critic_lr}], eps=cfg.adam_eps,
                                                         fused=True)
        self.actor_params = [p for g in groups for p in g["params"]]
        self.base_lrs = {name: [g["lr"] for g in opt.param_groups] for name, opt in self.optimizers.items()}

    def modules(self) -> dict[str, torch.nn.Module]:
        mods = {"policy": self.policy, "encoder": self.policy.encoder}
        if self.value_norm is not None:
            mods["value_norm"] = self.value_norm
        if self.objective is not None:
            mods["objective"] = self.objective.state_module()
        return mods

    def set_lr_fraction(self, frac: float) -> None:
        for name, opt in self.optimizers.items():
            for g, base in zip(opt.param_groups, self.base_lrs[name]):
                g["lr"] = base * frac

    def raw_values(self, normalised: torch.Tensor) -> torch.Tensor:
        return self.value_norm.denormalize(normalised) if self.value_norm is not None else normalised

    def update(self, buf) -> dict[str, float]:
        """PPO epochs x minibatches over the rollout ``buf`` (returns already computed)."""
        from ma2cl.finetune.ppo import grad_norm_clip, masked_mean, normalize_advantages, policy_loss, value_loss

        cfg = self.cfg
        data = buf.flat()
        active = data["active"]
        if self.value_norm is not None:
            self.value_norm.update(data["returns"], active)
        data["advantages"] = normalize_advantages(data["advantages"], active)
        rows = data["obs"].shape[0]
        mb = rows // cfg.minibatches
        window_starts = buf.window_starts(self.objective.window_k) if self.objective is not None else None
        critic_params = self.policy.critic_parameters()
        sums: dict[str, float] = {}
        count = 0
        self.policy.train()
        for _ in range(cfg.epochs):
            perm = torch.randperm(rows)
            # small fields: one gather per epoch, minibatches are contiguous slices of it (views);
            # large ones (image observations) are gathered per minibatch, never copied whole
            shuffled = {k: v[perm] for k, v in data.items() if v.numel() * v.element_size() <= GATHER_PER_EPOCH_BYTES}
            for m in range(cfg.minibatches):
                idx = perm[m * mb:(m + 1) * mb]
                batch = {k: shuffled[k][m * mb:(m + 1) * mb] if k in shuffled else v[idx] for k, v in data.items()}
                log_prob, ent, values = self.policy.evaluate_actions(batch["obs"], batch["global_state"],
                                                                     batch["actions"])
                act = batch["active"]
                pl, info = policy_loss(log_prob, batch["log_prob"], batch["advantages"], act, cfg.clip)
                vl = value_loss(values, batch["values"], batch["returns"], act, cfg.value_clip,
                                cfg.huber_delta, self.value_norm)
                entropy = masked_mean(ent, act)
                loss = pl - cfg.entropy * entropy + vl
                metrics = {"policy_loss": pl.item(), "value_loss": vl.item(), "entropy": entropy.item(), **info}
                if self.objective is not None:
                    window = buf.sample_windows(self.objective.window_k, cfg.aux_batch, starts=window_starts)
                    if window is not None:
                        aux_loss, aux_metrics = self.objective.loss(window)
                        loss = loss + cfg.aux_weight * aux_loss
                        metrics["aux_loss"] = aux_loss.item()
                        metrics.update({f"aux_{k}": float(v) for k, v in aux_metrics.items()})
                for opt in self.optimizers.values():
                    opt.zero_grad(set_to_none=True)
                loss.backward()
                metrics["actor_grad_norm"] = grad_norm_clip(self.actor_params, cfg.max_grad_norm)
                if "critic" in self.optimizers:
                    metrics["critic_grad_norm"] = grad_norm_clip(critic_params, cfg.max_grad_norm)
                for opt in self.optimizers.values():
                    opt.step()
                if self.objective is not None:
                    self.objective.ema_update()
                for k, v in metrics.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
        return {k: v / count for k, v in sums.items()}


def build_aux_objective(cfg: FinetuneConfig, encoder: torch.nn.Module, spec: TeamSpec):
    """The pretrain stage's objective ``cfg.aux`` on the policy's own encoder, with the run's EMA tau."""
    try:
        from ma2cl.pretrain.objectives import ObjectiveConfig, build_objective
    except ModuleNotFoundError as e:
        raise UserError(f"--aux {cfg.aux}: the pretraining objectives are not available ({e.name})") from None
    obj_cfg = ObjectiveConfig()
    names = {f.name for f in dataclasses.fields(obj_cfg)}
    for tau_name in ("tau", "ema_tau"):
        if tau_name in names:
            obj_cfg = dataclasses.replace(obj_cfg, **{tau_name: cfg.aux_tau})
    return build_objective(cfg.aux, obj_cfg, encoder, spec)


# ----------------------------------------------------------------------------- the job

def _to_tensor(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x))


def finetune(cfg: FinetuneConfig) -> Path:
    """Train (or resume) one fine-tuning run; returns the run directory."""
    from ma2cl.collect.vec import VecTeamEnv
    from ma2cl.core.progress import progress
    from ma2cl.core.runs import Checkpoint, RunDir, load_checkpoint, save_checkpoint
    from ma2cl.core.seeding import seed_everything
    from ma2cl.finetune.buffer import RolloutBuffer
    from ma2cl.finetune.evaluate import eval_seeds, run_episodes
    from ma2cl.finetune.policy import TrainedPolicy, describe_policy

    cfg = resolve(cfg)
    torch.set_num_threads(cfg.threads)
    np_rng = seed_everything(cfg.seed)
    run = RunDir(cfg.out, cfg, resume=cfg.resume, tensorboard=cfg.tensorboard)
    K, T = cfg.envs, cfg.rollout
    per_update = K * T
    n_updates = math.ceil(cfg.steps / per_update)

    # the spec, from one environment built in this process (also catches bad env options early)
    from ma2cl.collect.registry import make_env

    with make_env(cfg.env) as probe_env:
        spec = probe_env.spec
    learner = Learner(cfg, spec)
    policy = learner.policy

    state = {"update": 0, "env_steps": 0, "episodes": [0] * K, "episode_step": [0] * K, "aligned": True,
             "last_eval": 0, "last_checkpoint": 0}
    if cfg.resume and run.last_checkpoint() is not None:
        ckpt_dir = run.last_checkpoint()
        saved = load_checkpoint(ckpt_dir, Checkpoint(0, learner.modules(), learner.optimizers, {}, {}), np_rng)
        state.update({k: saved[k] for k in state if k in saved})
        run.truncate_metrics(state["env_steps"])
        if not state["aligned"]:
            print(f"resume: {ckpt_dir.name} was written mid-episode; the environments start new episodes "
                  f"(training state is restored exactly)")
    elif cfg.resume:
        print(f"resume: {cfg.out} has no checkpoint yet; starting from the beginning")

    def checkpoint() -> None:
        meta = {"policy": describe_policy(policy), "encoder": policy.encoder.describe()}
        save_checkpoint(run.path, Checkpoint(state["env_steps"], learner.modules(), learner.optimizers, {},
                                             dict(state), module_meta=meta), np_rng)
        state["last_checkpoint"] = state["env_steps"]

    def evaluate_now() -> float:
        policy.eval()
        res = run_episodes(TrainedPolicy(policy, deterministic=True), cfg.env, eval_seeds(cfg.seed, cfg.eval_episodes))
        run.log(state["env_steps"], **{"eval/mean_return": res["mean_return"], "eval/std_return": res["std_return"]})
        state["last_eval"] = state["env_steps"]
        return res["mean_return"]

    buf = RolloutBuffer(spec, T, K)
    vec = VecTeamEnv(cfg.env, K, seed=cfg.seed, workers=cfg.workers, seed_fn=EpisodeSeeds(cfg.seed, state["episodes"]))
    try:
        first = vec.reset()
        obs, gs = _to_tensor(first.obs), _to_tensor(first.global_state.astype(np.float32))
        episode_step = np.zeros(K, np.int64)
        bar = progress(n_updates * per_update, desc=f"finetune {cfg.algo}", unit="step",
                       initial=state["env_steps"], enabled=cfg.progress)
        last_eval_return = float("nan")
        t_start = time.perf_counter()
        steps_start = state["env_steps"]
        while state["update"] < n_updates:
            if cfg.lr_decay:
                learner.set_lr_fraction(1.0 - state["update"] / n_updates)
            # ---------------------------------------------------------------- rollout
            t0 = time.perf_counter()
            policy.eval()
            finished: list[float] = []
            env_s = 0.0                     # time waiting for the environments (the rest is the learner's)
            for t in range(T):
                buf.obs[t], buf.global_state[t] = obs, gs
                with torch.inference_mode():
                    actions, log_prob, values = policy.act(obs, gs)
                env_actions = actions.numpy()
                if spec.act_kind == "continuous":
                    env_actions = np.clip(env_actions, -1.0, 1.0)
                t_env = time.perf_counter()
                b = vec.step(env_actions)
                env_s += time.perf_counter() - t_env
                buf.actions[t], buf.log_prob[t], buf.values[t] = actions, log_prob, values
                buf.rewards[t] = _to_tensor(b.reward)
                buf.terminated[t], buf.truncated[t] = _to_tensor(b.terminated), _to_tensor(b.truncated)
                done = b.done
                episode_step += 1
                buf.final_values[t] = 0.0
                if done.any():
                    ix = np.flatnonzero(done)
                    with torch.inference_mode():
                        fv = policy.values(_to_tensor(b.final_obs[ix]),
                                           _to_tensor(b.final_global_state[ix].astype(np.float32)))
                    buf.final_values[t, torch.from_numpy(ix)] = learner.raw_values(fv)
                    finished += [float(r) for r in b.episode_return[ix]]
                    episode_step[ix] = 0
                    for i in ix:
                        state["episodes"][i] += 1
                obs, gs = _to_tensor(b.obs), _to_tensor(b.global_state.astype(np.float32))
            buf.obs[T], buf.global_state[T] = obs, gs
            with torch.inference_mode():
                buf.values[T] = policy.values(obs, gs)
            buf.compute_returns(learner.raw_values(buf.values), cfg.gamma, cfg.gae_lambda)
            t1 = time.perf_counter()
            # ---------------------------------------------------------------- update
            metrics = learner.update(buf)
            t2 = time.perf_counter()
            state["update"] += 1
            state["env_steps"] += per_update
            state["episode_step"] = episode_step.tolist()
            state["aligned"] = bool((episode_step == 0).all())
            bar.update(per_update)
            sps = (state["env_steps"] - steps_start) / max(time.perf_counter() - t_start, 1e-9)
            row = {f"train/{k}": v for k, v in metrics.items()}
            row.update({"perf/steps_per_s": sps, "perf/rollout_s": t1 - t0, "perf/env_s": env_s,
                        "perf/update_s": t2 - t1})
            if finished:
                row["train/episode_return"] = float(np.mean(finished))
            run.log(state["env_steps"], **row)
            last = state["update"] == n_updates
            if (cfg.eval_every and state["env_steps"] - state["last_eval"] >= cfg.eval_every) or (last and cfg.final_eval):
                last_eval_return = evaluate_now()
            bar.set_postfix_str(f"return {row.get('train/episode_return', float('nan')):.1f} "
                                f"eval {last_eval_return:.1f}")
            if state["env_steps"] - state["last_checkpoint"] >= cfg.checkpoint_every or last:
                checkpoint()
        bar.close()
        if state["last_checkpoint"] != state["env_steps"]:
            checkpoint()
    finally:
        vec.close()
        run.close()
    return run.path
