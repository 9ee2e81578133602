"""Seed-batched fine-tuning: ``ma2cl finetune ... --seeds 0 1 2 --out DIR`` trains S independent runs in one
process, each an ordinary run directory ``DIR/seed-<s>`` (its ``config.json`` says ``seed: s``).

Every seed keeps what a separate run with that seed has: its :class:`~ma2cl.finetune.train.FinetuneJob` (run
directory, counters, evaluation, checkpoints), its learner (built right after seeding torch with its seed, so the
initial weights are the separate run's), its own torch random stream (:class:`SeedStreams`: action noise,
minibatch permutations, auxiliary windows and masks draw from it in the separate run's order) and its own
environments with its episode seeds; the S x K environments share the ``--workers`` processes.

What is shared are the tensor operations: the parameters, ValueNorm statistics and Adam state of the S learners
are stacked along a leading seed axis (:class:`StackedState`) and the policy's rollout pass and the PPO loss run
once for all seeds under ``torch.func.vmap``. Adam and the EMA targets are element-wise, so they are exact per
seed; gradient clipping, value normalisation and all statistics are computed per seed. The auxiliary objective
runs seed by seed (each with its own random masks) on the stacked weights. Batched reductions may round
differently from the separate run's (tests: within 1e-4 after 3 updates).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call, vmap

from ma2cl.collect.vec import VecTeamEnv
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import EpisodeSeeds
from ma2cl.finetune.train import (
    FinetuneConfig,
    FinetuneJob,
    NonFiniteUpdate,
    PhaseTimes,
    epoch_minibatches,
    given,
    legacy_defaults,
    nonfinite_tensors,
    ppo_loss_terms,
    resolve,
    train_until_done,
)


class SeedStreams:
    """One torch CPU random state per seed; ``use(s)`` makes seed s's the global generator for a block."""

    def __init__(self) -> None:
        self.states: list[Tensor] = []

    def capture(self) -> None:
        """Append the global generator's current state (right after a seed's job was set up)."""
        self.states.append(torch.get_rng_state())

    @contextmanager
    def use(self, s: int) -> Iterator[None]:
        outer = torch.get_rng_state()
        torch.set_rng_state(self.states[s])
        try:
            yield
        finally:
            self.states[s] = torch.get_rng_state()
            torch.set_rng_state(outer)


def _named_tensors(module: nn.Module) -> list[tuple[str, Tensor]]:
    return [*module.named_parameters(remove_duplicate=False), *module.named_buffers(remove_duplicate=False)]


class StackedState:
    """The parameters and buffers of S copies of the same modules, stacked along a leading seed axis.

    ``copies[s]`` maps names to seed s's modules (``policy``, ``value_norm``, ``objective``); a tensor shared by
    several modules (the encoder of the policy and of the objective) is one stacked tensor. Stacked parameters
    are leaves with the copies' ``requires_grad``; the copies are updated from them by :meth:`write_back`.
    """

    def __init__(self, copies: list[dict[str, nn.Module]]):
        self.copies = copies
        self.key_of: dict[int, str] = {}
        self.tensors: dict[str, Tensor] = {}
        self.members: dict[str, list[Tensor]] = {}
        for name, module in copies[0].items():
            per_seed = [dict(_named_tensors(c[name])) for c in copies]
            for tname, t in _named_tensors(module):
                if id(t) in self.key_of:
                    continue
                key = self.key_of[id(t)] = f"{name}.{tname}"
                self.members[key] = [p[tname] for p in per_seed]
                stacked = torch.stack([m.detach() for m in self.members[key]])
                self.tensors[key] = stacked.requires_grad_(t.requires_grad) if isinstance(t, nn.Parameter) else stacked

    def state(self, name: str, prefix: str = "") -> dict[str, Tensor]:
        """Module ``name``'s tensors by its own names (with ``prefix``), stacked."""
        return {prefix + n: self.tensors[self.key_of[id(t)]] for n, t in _named_tensors(self.copies[0][name])}

    def stacked(self, t: Tensor) -> Tensor:
        """The stacked tensor of seed 0's tensor ``t``."""
        return self.tensors[self.key_of[id(t)]]

    @torch.no_grad()
    def write_back(self) -> None:
        """Copy every stacked tensor into the seeds' own modules (before evaluation, checkpoints, the rollout)."""
        for key, members in self.members.items():
            for s, m in enumerate(members):
                m.copy_(self.tensors[key][s])


class _Call(nn.Module):
    """Calls a method of the wrapped module (``functional_call`` calls ``forward`` only)."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, method: str, *args: Any, **kwargs: Any) -> Any:
        return getattr(self.module, method)(*args, **kwargs)


class _NormStats:
    """ValueNorm's normalisation from given statistics (inside vmap: one seed's mean and variance)."""

    def __init__(self, mean: Tensor, var: Tensor):
        self.mean, self.var = mean, var

    def normalize(self, x: Tensor) -> Tensor:
        return ((x.to(torch.float64) - self.mean) / self.var.sqrt()).to(x.dtype)


class BatchSeeds:
    """Episode seeds of the S x K environments: global environment ``s * K + k`` is seed s's environment k."""

    def __init__(self, per_seed: list[EpisodeSeeds], k: int):
        self.per_seed, self.k = per_seed, k

    def __call__(self, env: int, episode: int) -> int:
        return self.per_seed[env // self.k](env % self.k, episode)


def clip_grad_norms(params: list[Tensor], max_norm: float, seeds: int) -> Tensor:
    """Per-seed gradient clipping of stacked parameters (``clip_grad_norm_`` of each seed's own gradients):
    -> the seeds' total norms before clipping [S]."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(seeds, device=params[0].device if params else None)
    norms = torch.stack([g.flatten(1).norm(dim=1) for g in grads]).norm(dim=0)  # [S]
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *[1] * (g.dim() - 1)))
    return norms


class BatchedLearner:
    """The S seeds' learners as one: stacked weights, batched rollout passes and PPO updates (per-seed
    statistics); the seeds' own learners receive the weights and optimiser state for evaluation and checkpoints."""

    def __init__(self, jobs: list[FinetuneJob]):
        self.learners = [job.learner for job in jobs]
        self.seeds = len(jobs)
        first = self.learners[0]
        self.cfg, self.dims, self.objective, self.device = first.cfg, first.dims, first.objective, first.device
        copies = []
        for learner in self.learners:
            mods: dict[str, nn.Module] = {"policy": learner.policy}
            if learner.value_norm is not None:
                mods["value_norm"] = learner.value_norm
            if learner.objective is not None:
                mods["objective"] = learner.objective
            copies.append(mods)
        self.state = StackedState(copies)
        self.call = _Call(first.policy)
        self.value_norm_call = _Call(first.value_norm) if first.value_norm is not None else None
        self.optimizers = {
            name: torch.optim.Adam(
                [
                    {"params": [self.state.stacked(p) for p in g["params"]], "lr": g["lr"], "eps": g["eps"]}
                    for g in opt.param_groups
                ],
                fused=True,
            )
            for name, opt in first.optimizers.items()
        }
        self.base_lrs = {name: [g["lr"] for g in opt.param_groups] for name, opt in self.optimizers.items()}
        self.params = {"actor": [self.state.stacked(p) for p in first.actor_params]}
        if "critic" in self.optimizers:
            self.params["critic"] = [self.state.stacked(p) for p in first.critic_params]
        if "aux" in self.optimizers:  # --aux-optimizer separate
            self.params["aux"] = [self.state.stacked(p) for p in first.aux_params]
        self._load_optimizer_states()

    # ---------------------------------------------------------------- optimiser state <-> the seeds' learners
    def _pairs(self, name: str, s: int) -> Iterator[tuple[Tensor, Tensor]]:
        """(stacked parameter, seed s's parameter) of optimiser ``name``, group by group."""
        own = self.learners[s].optimizers[name]
        for g, g_own in zip(self.optimizers[name].param_groups, own.param_groups):
            yield from zip(g["params"], g_own["params"])

    def _load_optimizer_states(self) -> None:
        """Stack the seeds' Adam moments (a resumed run's) into the batched optimisers."""
        for name, opt in self.optimizers.items():
            for s in range(self.seeds):
                own = self.learners[s].optimizers[name]
                for big, p in self._pairs(name, s):
                    st = own.state.get(p)
                    if not st:
                        continue
                    if big not in opt.state:
                        opt.state[big] = {
                            k: (v.clone() if k == "step" else torch.zeros_like(big)) for k, v in st.items()
                        }
                    for k in ("exp_avg", "exp_avg_sq"):
                        opt.state[big][k][s].copy_(st[k])

    @torch.no_grad()
    def write_back(self) -> None:
        """Weights, statistics, learning rates and Adam moments into every seed's own learner."""
        self.state.write_back()
        for name, opt in self.optimizers.items():
            for s in range(self.seeds):
                own = self.learners[s].optimizers[name]
                for g, g_own in zip(opt.param_groups, own.param_groups):
                    g_own["lr"] = g["lr"]
                for big, p in self._pairs(name, s):
                    st = opt.state.get(big)
                    if st:
                        own.state[p] = {
                            "step": st["step"].clone(),
                            **{k: st[k][s].clone() for k in ("exp_avg", "exp_avg_sq")},
                        }

    def set_lr_fraction(self, frac: float) -> None:
        for name, opt in self.optimizers.items():
            for g, base in zip(opt.param_groups, self.base_lrs[name]):
                g["lr"] = base * frac

    # ---------------------------------------------------------------- batched passes
    def policy_call(self, method: str, *args: Tensor, **kwargs: Tensor) -> Any:
        """``policy.<method>(*args)`` of every seed at once: args [S, B, ...] -> outputs [S, B, ...]."""
        state, names = self.state.state("policy", "module."), list(kwargs)

        def one(p, *a):  # keyword tensors travel positionally: vmap maps over positional arguments only
            n = len(a) - len(names)
            return functional_call(self.call, p, (method, *a[:n]), dict(zip(names, a[n:])))

        return vmap(one)(state, *args, *kwargs.values())

    def value_norm_stats(self) -> tuple[Tensor, Tensor] | None:
        """Every seed's ValueNorm mean and variance [S] (None without ValueNorm)."""
        if self.value_norm_call is None:
            return None
        state = self.state.state("value_norm", "module.")
        return vmap(lambda p: functional_call(self.value_norm_call, p, ("mean_var",)))(state)

    @torch.no_grad()
    def value_norm_update(self, x: Tensor, mask: Tensor) -> None:
        """Each seed's ValueNorm after its batch x [S, ...] (``ValueNorm.update``, batched)."""
        from ma2cl.finetune.ppo import value_norm_step

        if self.value_norm_call is None:
            return
        keys = ("running_mean", "running_mean_sq", "debiasing_term")
        stats = tuple(self.state.tensors[f"value_norm.{k}"] for k in keys)
        beta = self.learners[0].value_norm.beta  # type: ignore[union-attr]
        new = vmap(lambda st, a, m: value_norm_step(st, a, m, beta))(stats, x, mask)
        for buffer, value in zip(stats, new):
            buffer.copy_(value)

    def ppo_losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Every seed's PPO loss on its minibatch (batch [S, mb, ...]) -> losses [S], terms {name: [S]}."""
        state = self.state.state("policy", "module.")
        stats = self.value_norm_stats()

        def one(p, b, *norm):
            def evaluate(o, g, a):
                return functional_call(self.call, p, ("evaluate_actions", o, g, a))

            return ppo_loss_terms(evaluate, b, self.cfg, self.dims, _NormStats(*norm) if norm else None)

        return vmap(one)(state, batch, *(stats or ()))

    def aux_losses(self, bufs, starts, streams: SeedStreams) -> tuple[Tensor | None, list[dict[str, float]]]:
        """Each seed's auxiliary loss on windows of its own rollout, drawn from its own stream -> (losses [S] or
        None, per-seed metrics)."""
        if self.objective is None:
            return None, [{} for _ in range(self.seeds)]
        state = self.state.state("objective")
        losses: list[Tensor] = []
        metrics: list[dict[str, float]] = []
        for s in range(self.seeds):
            with streams.use(s):
                window = bufs[s].sample_windows(self.objective.window_k, given(self.cfg.aux_batch), starts=starts[s])
                if window is None:
                    losses.append(torch.zeros((), device=self.device))
                    metrics.append({})
                    continue
                window = {k: v.to(self.device) for k, v in window.items()}
                loss, m = functional_call(self.objective, {n: t[s] for n, t in state.items()}, (window,))
            losses.append(loss)
            metrics.append({"aux_loss": float(loss.detach()), **{f"aux_{k}": float(v) for k, v in m.items()}})
        return torch.stack(losses), metrics

    @torch.no_grad()
    def ema_update(self) -> None:
        """The objective's EMA targets of every seed (element-wise: exact per seed)."""
        if self.objective is None:
            return
        targets, online = self.objective.ema_tensors()  # seed 0's; the same update on their stacked tensors
        torch._foreach_lerp_(
            [self.state.stacked(t) for t in targets],
            [self.state.stacked(t) for t in online],
            self.objective.options.tau,
        )

    def step(self, losses: Tensor, names: list[str], where: str) -> dict[str, Tensor]:
        """Every seed's gradient step of the optimisers ``names`` on its loss (``losses`` [S]), each optimiser's
        gradients clipped per seed -> their norms before clipping, ``NAME_grad_norm`` [S]."""
        finite = torch.isfinite(losses.detach())
        if not bool(finite.all()):
            bad = (~finite).nonzero().flatten().tolist()
            raise NonFiniteUpdate(f"the loss of seed index(es) {bad} is non-finite at {where}")
        for name in names:
            self.optimizers[name].zero_grad(set_to_none=True)
        losses.sum().backward()
        norms = {
            f"{name}_grad_norm": clip_grad_norms(self.params[name], given(self.cfg.max_grad_norm), self.seeds)
            for name in names
        }
        for name, n in norms.items():
            if not bool(torch.isfinite(n).all()):
                raise NonFiniteUpdate(
                    f"the gradient norm is non-finite ({name}) at {where} for seed index(es) "
                    f"{(~torch.isfinite(n)).nonzero().flatten().tolist()}"
                )
        for name in names:
            self.optimizers[name].step()
        return norms

    # ---------------------------------------------------------------- the update
    def update(self, bufs, streams: SeedStreams) -> list[dict[str, float]]:
        """PPO epochs x minibatches over every seed's rollout at once (``Learner.update`` per seed) -> per-seed
        mean metrics. Raises NonFiniteUpdate naming the seed."""
        from ma2cl.finetune.ppo import normalize_advantages

        cfg, S = self.cfg, self.seeds
        flats = [buf.flat() for buf in bufs]
        data = {k: torch.stack([f[k] for f in flats]).to(self.device) for k in flats[0]}  # [S, rows, ...]
        if cfg.value_norm_update == "rollout":
            self.value_norm_update(data["returns"], data["active"])
        data["advantages"] = vmap(normalize_advantages)(data["advantages"], data["active"])
        rows = data["obs"].shape[1]
        k = self.objective.window_k if self.objective is not None else 0
        starts = [buf.window_starts(k) for buf in bufs] if self.objective is not None else None
        sums: list[dict[str, float]] = [{} for _ in range(S)]
        count = 0
        self.call.train()
        for epoch in range(given(cfg.epochs)):
            perms = []
            for s in range(S):
                with streams.use(s):
                    perms.append(torch.randperm(rows))
            for m, batch in enumerate(epoch_minibatches(data, torch.stack(perms), given(cfg.minibatches))):
                where = f"epoch {epoch + 1}, minibatch {m + 1}"
                for s, metrics in enumerate(self.minibatch_step(batch, bufs, starts, streams, where)):
                    for key, v in metrics.items():
                        sums[s][key] = sums[s].get(key, 0.0) + v
                count += 1
        self.write_back()
        for s, learner in enumerate(self.learners):
            bad = nonfinite_tensors(learner.modules())
            if bad:
                raise NonFiniteUpdate(
                    f"seed index {s}: non-finite weights after the optimiser steps ({', '.join(bad[:3])})"
                )
        return [{k: v / count for k, v in sm.items()} for sm in sums]

    def minibatch_step(
        self, batch: dict[str, Tensor], bufs, starts, streams: SeedStreams, where: str
    ) -> list[dict[str, float]]:
        """One gradient step of every seed (``Learner.minibatch_step``) -> per-seed metrics."""
        cfg = self.cfg
        if cfg.value_norm_update == "minibatch":
            self.value_norm_update(batch["returns"], batch["active"])
        losses, terms = self.ppo_losses(batch)
        separate = "aux" in self.optimizers
        aux: Tensor | None = None
        aux_metrics: list[dict[str, float]] = [{} for _ in range(self.seeds)]
        if not separate:
            aux, aux_metrics = self.aux_losses(bufs, starts, streams)
        total = losses if aux is None else losses + cfg.aux_weight * aux
        norms = self.step(total, [n for n in self.optimizers if n != "aux"], where)
        if separate:  # the authors' code: the auxiliary loss's own step on the weights the PPO step left
            aux, aux_metrics = self.aux_losses(bufs, starts, streams)
            if aux is not None and aux.requires_grad:  # no seed's rollout has a window: nothing to step
                norms |= self.step(cfg.aux_weight * aux, ["aux"], where)
        self.ema_update()
        names = [*terms, *norms]
        values = torch.stack([*terms.values(), *norms.values()]).tolist()  # [metrics, S]
        return [{n: values[i][s] for i, n in enumerate(names)} | aux_metrics[s] for s in range(self.seeds)]


# ----------------------------------------------------------------------------- the job


def seed_configs(cfg: FinetuneConfig) -> list[FinetuneConfig]:
    """The separate run of every seed of ``--seeds``: ``--out DIR/seed-<s>``, ``--seed s``."""
    return [dataclasses.replace(cfg, seed=s, seeds=(), out=Path(cfg.out) / f"seed-{s}") for s in cfg.seeds]


class SeedBatch:
    """S fine-tuning runs in lockstep: their jobs, one vectorised environment of S x K environments, the batched
    learner. Each iteration: :meth:`rollout`, :meth:`update`, :meth:`log` (every seed's own metrics row,
    evaluation and checkpoint, as its separate run)."""

    def __init__(self, cfg: FinetuneConfig, unrecorded: tuple[str, ...] = ()):
        self.cfg = cfg
        self.streams = SeedStreams()
        self.jobs: list[FinetuneJob] = []
        for c in seed_configs(cfg):
            self.jobs.append(FinetuneJob(c, unrecorded))  # seeds torch with c.seed, builds the learner, resumes
            self.streams.capture()
        updates = {job.cfg.seed: job.state["update"] for job in self.jobs}
        if len(set(updates.values())) > 1:
            raise UserError(
                f"--resume --seeds: the runs in {cfg.out} stopped at different updates {updates}; resume each "
                f"separately (ma2cl finetune ... --seed S --out {cfg.out}/seed-S --resume) to the same --steps"
            )
        self.learner = BatchedLearner(self.jobs)
        self.vec: VecTeamEnv | None = None

    @property
    def done(self) -> bool:
        return self.jobs[0].done

    def start_envs(self) -> None:
        from ma2cl.core.progress import progress
        from ma2cl.finetune.buffer import RolloutBuffer

        first_job, S = self.jobs[0], len(self.jobs)
        K = first_job.n_envs
        for job in self.jobs:
            job.buf = RolloutBuffer(job.spec, job.rollout_steps, K)
            job.episode_step = np.zeros(K, np.int64)
            job.bar = progress(1, desc="", enabled=False)
            job.start_clock()
        seed_fn = BatchSeeds([EpisodeSeeds(job.cfg.seed, job.state["episodes"]) for job in self.jobs], K)
        self.vec = vec = VecTeamEnv(self.cfg.env, S * K, workers=self.cfg.workers, seed_fn=seed_fn)
        first = vec.reset()
        self.obs = torch.from_numpy(np.ascontiguousarray(first.obs))
        self.global_state = torch.from_numpy(first.global_state.astype(np.float32))
        self.bar = progress(
            first_job.n_updates * first_job.per_update * S,
            desc=f"finetune {self.cfg.algo} x {S} seeds",
            unit="step",
            initial=first_job.state["env_steps"] * S,
            enabled=self.cfg.progress,
        )

    def _act(self, t: int) -> tuple[Tensor, Tensor, Tensor]:
        """Every seed's actions for step t: its noise from its own stream, one batched policy pass."""
        from ma2cl.finetune.distributions import action_noise

        S, K = len(self.jobs), self.jobs[0].n_envs
        obs, gs = self.obs, self.global_state
        noise = []
        for s, job in enumerate(self.jobs):
            sl = slice(s * K, (s + 1) * K)
            job._check_env_data(t, observation=obs[sl], global_state=gs[sl])
            job.buf.obs[t], job.buf.global_state[t] = obs[sl], gs[sl]
            with self.streams.use(s):
                noise.append(action_noise(job.spec, K))
        dev = self.learner.device
        with torch.no_grad():
            out = self.learner.policy_call(
                "act",
                obs.view(S, K, *obs.shape[1:]).to(dev),
                gs.view(S, K, -1).to(dev),
                noise=torch.stack(noise).to(dev),
            )
        return tuple(x.cpu() for x in out)

    def rollout(self, times: PhaseTimes) -> list[list[float]]:
        """``FinetuneJob.rollout`` of every seed at once -> each seed's returns of finished episodes."""
        t0 = time.perf_counter()
        vec, S, K, T = self.vec, len(self.jobs), self.jobs[0].n_envs, self.jobs[0].rollout_steps
        assert vec is not None, "start_envs() first"
        self.learner.call.eval()
        finished: list[list[float]] = [[] for _ in range(S)]
        for t in range(T):
            actions, log_prob, values = self._act(t)
            env_actions = actions.reshape(S * K, *actions.shape[2:]).numpy()
            if self.jobs[0].spec.act_kind == "continuous":
                env_actions = np.clip(env_actions, -1.0, 1.0)
            t_env = time.perf_counter()
            b = vec.step(env_actions)
            times.env_s += time.perf_counter() - t_env
            for s, job in enumerate(self.jobs):
                sl = slice(s * K, (s + 1) * K)
                finished[s] += job.record_step(t, b, actions[s], log_prob[s], values[s], envs=sl)
            self.obs = torch.from_numpy(np.ascontiguousarray(b.obs))
            self.global_state = torch.from_numpy(b.global_state.astype(np.float32))
        dev = self.learner.device
        with torch.no_grad():
            last = self.learner.policy_call(
                "values", self.obs.view(S, K, *self.obs.shape[1:]).to(dev), self.global_state.view(S, K, -1).to(dev)
            ).cpu()
        for s, job in enumerate(self.jobs):
            sl = slice(s * K, (s + 1) * K)
            job._check_env_data(T, observation=self.obs[sl], global_state=self.global_state[sl])
            job.buf.obs[T], job.buf.global_state[T], job.buf.values[T] = self.obs[sl], self.global_state[sl], last[s]
            job.learner.compute_returns(job.buf)
        times.rollout_s = time.perf_counter() - t0
        return finished

    def update(self, times: PhaseTimes) -> list[dict[str, float]]:
        """The batched PPO update (learning rates decayed first with ``--lr-decay``); every seed's counters."""
        first = self.jobs[0]
        if self.cfg.lr_decay:
            self.learner.set_lr_fraction(1.0 - first.state["update"] / first.n_updates)
        t0 = time.perf_counter()
        try:
            metrics = self.learner.update([job.buf for job in self.jobs], self.streams)
        except NonFiniteUpdate as e:
            raise UserError(
                first._nonfinite_message(f"{e} (seeds {list(self.cfg.seeds)})", first.state["update"] + 1)
            ) from None
        times.update_s = time.perf_counter() - t0
        for job in self.jobs:
            job.advance()
        return metrics

    def log(self, metrics: list[dict[str, float]], finished: list[list[float]], times: PhaseTimes) -> None:
        """Every seed's metrics row, evaluation and checkpoint (``FinetuneJob.log``), each with its own stream."""
        self.bar.update(self.jobs[0].per_update * len(self.jobs))
        for s, job in enumerate(self.jobs):
            with self.streams.use(s):
                job.log(metrics[s], finished[s], times)
        evals = [job.last_eval_return for job in self.jobs if math.isfinite(job.last_eval_return)]
        if evals:
            self.bar.set_postfix_str(f"eval mean over seeds {float(np.mean(evals)):.1f}")

    def close(self) -> None:
        if self.vec is not None:
            self.vec.close()
        for job in self.jobs:
            job.close()


def finetune_seeds(cfg: FinetuneConfig) -> Path:
    """``--seeds``: train (or resume) every seed's run in one process; returns ``--out`` (runs in ``seed-<s>/``)."""
    cfg, unrecorded = legacy_defaults(dataclasses.replace(cfg, out=Path(cfg.out) / f"seed-{cfg.seeds[0]}"))
    cfg = resolve(dataclasses.replace(cfg, out=Path(cfg.out).parent))
    batch = SeedBatch(cfg, unrecorded)
    try:
        if batch.done:
            print(
                f"finetune: --out {cfg.out} already holds every seed's {batch.jobs[0].state['env_steps']} steps; "
                f"nothing to train; pass a larger --steps to continue",
                flush=True,
            )
            return Path(cfg.out)
        train_until_done(batch, Path(cfg.out))
        batch.bar.close()
        for s, job in enumerate(batch.jobs):
            with batch.streams.use(s):
                job.finish()
    finally:
        batch.close()
    print(f"finetune: {len(batch.jobs)} seeds {list(cfg.seeds)} in {cfg.out}/seed-<s>", flush=True)
    return Path(cfg.out)
