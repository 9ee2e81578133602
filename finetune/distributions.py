"""Action distributions of the policies, aware of padded action dimensions.

Continuous: a diagonal Gaussian with a learned state-independent log-std; its log-probabilities
and entropies are kept per action dimension ([B, N, A]), so the PPO loss can take one ratio per
dimension (MAT's reference) or sum them into one ratio per agent (``--ratio``,
``finetune/ppo.py: policy_loss``). Agents with fewer real action entries than the padded size
(``spec.act_valid_size``) have zeros at the padded entries, which never count. Discrete: a
categorical over ``spec.act_size`` choices, one log-probability per agent ([B, N]).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from ma2cl.core.env import TeamSpec
from ma2cl.pretrain.layers import init_linear  # noqa: F401  (re-exported: the policies' initialisation)

InitName = Literal["ours", "reference"]
"""``--init``: the policies' initialisation and std parametrisation (finetune/mat.py, finetune/mappo.py)."""


def action_mask(spec: TeamSpec) -> Tensor:
    """[N, A] float: 1 for an agent's real action entries (continuous), all ones for discrete."""
    if spec.act_kind == "discrete":
        return torch.ones(spec.n_agents, 1)
    m = torch.zeros(spec.n_agents, spec.act_size)
    for i, size in enumerate(spec.act_valid_size):
        m[i, :size] = 1.0
    return m


def action_noise(spec: TeamSpec, batch: int, device: torch.device | str = "cpu") -> Tensor:
    """The randomness of one sampled joint action for ``batch`` teams, drawn from torch's global generator:
    standard normal [B, N, A] (continuous; ``Gaussian.sample``) or uniform [B, N] (discrete;
    ``Categorical.sample``). Drawn outside the policy, so that a seed-batched trainer can draw each seed's from
    that seed's own stream."""
    if spec.act_kind == "discrete":
        return torch.rand(batch, spec.n_agents, device=device)
    return torch.randn(batch, spec.n_agents, spec.act_size, device=device)


class Gaussian:
    """mean: [B, N, A]; log_std: [A]; mask: [N, A] (1 = real entry)."""

    def __init__(self, mean: Tensor, log_std: Tensor, mask: Tensor):
        self.mean, self.log_std, self.mask = mean, log_std.expand_as(mean), mask

    def sample(self, noise: Tensor) -> Tensor:
        """noise: standard normal, the shape of ``mean``."""
        return (self.mean + noise * self.log_std.exp()) * self.mask

    def mode(self) -> Tensor:
        return self.mean * self.mask

    def log_prob(self, actions: Tensor) -> Tensor:
        """actions [B, N, A] -> per-dimension log-probabilities [B, N, A] (0 at padded entries)."""
        z = (actions - self.mean) * torch.exp(-self.log_std)
        lp = -0.5 * z**2 - self.log_std - 0.5 * math.log(2 * math.pi)
        return lp * self.mask

    def entropy(self) -> Tensor:
        """Per-dimension entropies [B, N, A] (0 at padded entries)."""
        ent = 0.5 + 0.5 * math.log(2 * math.pi) + self.log_std
        return ent * self.mask


class Categorical:
    """logits: [B, N, A]; actions are int64 [B, N]."""

    def __init__(self, logits: Tensor):
        self.logits = logits - logits.logsumexp(-1, keepdim=True)

    def sample(self, noise: Tensor) -> Tensor:
        """noise: uniform in [0, 1), the shape of the actions ([B, N]): inverse-CDF sampling."""
        cdf = self.logits.exp().cumsum(-1)
        return (cdf < noise.unsqueeze(-1)).sum(-1).clamp(max=self.logits.shape[-1] - 1)

    def mode(self) -> Tensor:
        return self.logits.argmax(-1)

    def log_prob(self, actions: Tensor) -> Tensor:
        return self.logits.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> Tensor:
        return -(self.logits.exp() * self.logits).sum(-1)
