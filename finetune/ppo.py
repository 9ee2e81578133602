"""The PPO core shared by MAPPO and MAT: GAE, value normalisation and the three loss terms.

Shapes: T rollout steps, K environments, N agents, A action dimensions. Every loss takes an
``active`` mask (1 where an agent is alive and its entry counts) and averages over active entries only.

The ratio of the clipped surrogate (``--ratio``): ``per-dim`` (MAT's reference) takes one ratio per
action dimension, clips each, sums the surrogates over dimensions and averages the entropy over
dimensions; ``joint`` (MAPPO's reference) sums the log-probabilities over dimensions into one ratio
per agent and sums the entropy over dimensions. With A > 1 the joint ratio leaves the clip range
much sooner, so the same clip epsilon is a tighter trust region.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import Tensor

RatioMode = Literal["per-dim", "joint"]
RATIO_MODES: tuple[str, ...] = ("per-dim", "joint")


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    final_values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    gamma: float,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over a rollout with auto-resetting environments.

    rewards:      [T, K, N] reward after action t (the team reward, repeated per agent)
    values:       [T+1, K, N] V(s_t) for t = 0..T (values[T] = value of the state after the rollout)
    final_values: [T, K, N] V(final state of the finished episode) where an episode ended at t
    terminated:   [T, K] bool, the episode ended for good after action t (no bootstrap)
    truncated:    [T, K] bool, the episode was cut by a time limit after action t (bootstrap
                  from ``final_values``; ``values[t + 1]`` already belongs to the next episode)
    Returns (advantages [T, K, N], returns [T, K, N] = advantages + values[:T]), float32.
    """
    rewards = np.asarray(rewards, np.float64)
    values = np.asarray(values, np.float64)
    T = rewards.shape[0]
    term = np.asarray(terminated, bool)[..., None]
    trunc = np.asarray(truncated, bool)[..., None] & ~term
    done = term | trunc
    adv = np.zeros_like(rewards)
    last = np.zeros_like(rewards[0])
    for t in range(T - 1, -1, -1):
        next_value = np.where(done[t], np.where(trunc[t], final_values[t], 0.0), values[t + 1])
        delta = rewards[t] + gamma * next_value - values[t]
        last = delta + gamma * lam * np.where(done[t], 0.0, last)
        adv[t] = last
    returns = adv + values[:T]
    return adv.astype(np.float32), returns.astype(np.float32)


class ValueNorm(torch.nn.Module):
    """Running mean / variance of value targets (MAPPO's ValueNorm: debiased EMA, beta 0.99999).

    The critic predicts normalised values; ``denormalize`` maps them back to returns. The
    statistics are buffers, so they live in the checkpoint next to the weights (exact resume).
    """

    def __init__(self, beta: float = 0.99999, epsilon: float = 1e-5):
        super().__init__()
        self.beta, self.epsilon = beta, epsilon
        self.register_buffer("running_mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("running_mean_sq", torch.zeros((), dtype=torch.float64))
        self.register_buffer("debiasing_term", torch.zeros((), dtype=torch.float64))

    def mean_var(self) -> tuple[Tensor, Tensor]:
        debias = self.debiasing_term.clamp(min=self.epsilon)
        mean = self.running_mean / debias
        mean_sq = self.running_mean_sq / debias
        var = (mean_sq - mean**2).clamp(min=1e-2)
        return mean, var

    @torch.no_grad()
    def update(self, x: Tensor, mask: Tensor | None = None) -> None:
        """x: any shape; mask: same shape (1 = include). Batch mean and mean square enter the EMA.

        The trainer feeds each minibatch's returns before its value loss (``--value-norm-update minibatch``,
        as the MAT and MAPPO references do), or the whole rollout's once (``rollout``)."""
        stats = (self.running_mean, self.running_mean_sq, self.debiasing_term)
        for buffer, value in zip(
            stats, value_norm_step(stats, x, torch.ones_like(x) if mask is None else mask, self.beta)
        ):
            buffer.copy_(value)

    def normalize(self, x: Tensor) -> Tensor:
        mean, var = self.mean_var()
        return ((x.to(torch.float64) - mean) / var.sqrt()).to(x.dtype)

    def denormalize(self, x: Tensor) -> Tensor:
        mean, var = self.mean_var()
        return (x.to(torch.float64) * var.sqrt() + mean).to(x.dtype)


def value_norm_step(stats: tuple[Tensor, Tensor, Tensor], x: Tensor, mask: Tensor, beta: float) -> tuple[Tensor, ...]:
    """ValueNorm's statistics (running mean, running mean square, debiasing term; float64) after the batch ``x``
    (entries where ``mask`` is 1): a pure function, so the seed-batched trainer applies it under vmap."""
    x, mask = x.detach().to(torch.float64), mask.to(torch.float64)
    count = mask.sum().clamp(min=1.0)
    batch_mean = (x * mask).sum() / count
    batch_sq = (x**2 * mask).sum() / count
    mean, mean_sq, debias = stats
    return mean * beta + batch_mean * (1 - beta), mean_sq * beta + batch_sq * (1 - beta), debias * beta + (1 - beta)


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` over entries where ``mask`` is 1 (same shape)."""
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def normalize_advantages(adv: Tensor, mask: Tensor, eps: float = 1e-5) -> Tensor:
    """Zero mean, unit std over active entries (inactive entries are left at 0)."""
    mean = masked_mean(adv, mask)
    var = masked_mean((adv - mean) ** 2, mask)
    return (adv - mean) / (var.sqrt() + eps) * mask


def per_dimension(x: Tensor, active: Tensor) -> Tensor:
    """Log-probabilities or entropies as [B, N, A]: continuous ones already are; discrete ones [B, N] are one
    dimension ([B, N, 1])."""
    return x if x.dim() > active.dim() else x.unsqueeze(-1)


def policy_loss_terms(
    log_prob: Tensor,
    old_log_prob: Tensor,
    advantages: Tensor,
    active: Tensor,
    clip: float,
    ratio: RatioMode = "joint",
    dims: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Clipped surrogate -mean(min(r A, clip(r, 1-eps, 1+eps) A)) over active agents.

    log_prob, old_log_prob: [B, N, A] per action dimension (0 at padded entries), or [B, N] for discrete
    actions (one dimension); advantages, active: [B, N]; dims: [N, A] 1 for an agent's real action
    dimensions (default: all). ``joint``: one ratio per agent, r = exp(sum_a logp - sum_a old logp).
    ``per-dim``: one ratio per real dimension, r_a = exp(logp_a - old logp_a); the surrogates are summed over
    dimensions, then averaged over active agents. ``clip_frac`` counts the ratios outside the clip range
    (agents, or real dimensions); ``approx_kl`` is the joint estimate mean((r - 1) - log r) in both modes.
    """
    log_prob, old_log_prob = per_dimension(log_prob, active), per_dimension(old_log_prob, active)
    joint_log_ratio = log_prob.sum(-1) - old_log_prob.sum(-1)  # [B, N]
    if ratio == "joint":
        r, adv, weight = torch.exp(joint_log_ratio), advantages, active
    elif ratio == "per-dim":
        r, adv = torch.exp(log_prob - old_log_prob), advantages.unsqueeze(-1)  # [B, N, A], [B, N, 1]
        real = torch.ones_like(r[0]) if dims is None else dims  # [N, A]
        weight = active.unsqueeze(-1) * real
    else:
        raise ValueError(f"ratio {ratio!r}: expected one of {RATIO_MODES}")
    surrogate = torch.min(r * adv, torch.clamp(r, 1.0 - clip, 1.0 + clip) * adv)
    if ratio == "per-dim":
        surrogate = (surrogate * real).sum(-1)  # [B, N]
    loss = -masked_mean(surrogate, active)
    with torch.no_grad():
        clip_frac = masked_mean(((r - 1.0).abs() > clip).to(r.dtype), weight)
        approx_kl = masked_mean((torch.exp(joint_log_ratio) - 1.0) - joint_log_ratio, active)
    return loss, {"clip_frac": clip_frac, "approx_kl": approx_kl}


def policy_loss(
    log_prob: Tensor,
    old_log_prob: Tensor,
    advantages: Tensor,
    active: Tensor,
    clip: float,
    ratio: RatioMode = "joint",
    dims: Tensor | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """:func:`policy_loss_terms` with its statistics as floats."""
    loss, info = policy_loss_terms(log_prob, old_log_prob, advantages, active, clip, ratio, dims)
    return loss, {k: v.item() for k, v in info.items()}


def entropy_mean(entropy: Tensor, active: Tensor, ratio: RatioMode = "joint", dims: Tensor | None = None) -> Tensor:
    """The entropy bonus: per agent the sum over action dimensions (``joint``) or their mean over the real
    dimensions (``per-dim``, MAT's reference), then the mean over active agents.

    entropy: [B, N, A] per dimension (0 at padded entries) or [B, N] (discrete); dims: [N, A] as in
    :func:`policy_loss`.
    """
    entropy = per_dimension(entropy, active)
    per_agent = entropy.sum(-1)
    if ratio == "per-dim":
        real = entropy.new_full((entropy.shape[-2],), entropy.shape[-1]) if dims is None else dims.sum(-1)
        per_agent = per_agent / real
    return masked_mean(per_agent, active)


def huber(x: Tensor, delta: float) -> Tensor:
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x**2, delta * (a - 0.5 * delta))


def value_loss(
    values: Tensor,
    old_values: Tensor,
    returns: Tensor,
    active: Tensor,
    clip: float,
    huber_delta: float,
    value_norm: ValueNorm | None,
) -> Tensor:
    """Clipped Huber value loss: mean(max(H(R - V), H(R - V_clipped))), V_clipped within old +- clip.

    values, old_values: [B, N] critic outputs (normalised when ``value_norm`` is given);
    returns: [B, N] raw returns (normalised here). Values and returns compared in the same space.
    """
    target = value_norm.normalize(returns) if value_norm is not None else returns
    clipped = old_values + (values - old_values).clamp(-clip, clip)
    loss = torch.max(huber(target - values, huber_delta), huber(target - clipped, huber_delta))
    return masked_mean(loss, active)


def grad_norm_clip(params, max_norm: float) -> float:
    params = [p for p in params if p.grad is not None]
    if not params:
        return 0.0
    return float(torch.nn.utils.clip_grad_norm_(params, max_norm))
