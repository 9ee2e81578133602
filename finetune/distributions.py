"""Action distributions of the policies, aware of padded action dimensions.

Continuous: a diagonal Gaussian with a learned state-independent log-std. Agents with fewer real
action entries than the padded size (``spec.act_valid_size``) only count their real entries in
log-probabilities and entropies. Discrete: a categorical over ``spec.act_size`` choices.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ma2cl.collect.env import TeamSpec


def action_mask(spec: TeamSpec) -> Tensor:
    """[N, A] float: 1 for an agent's real action entries (continuous), all ones for discrete."""
    if spec.act_kind == "discrete":
        return torch.ones(spec.n_agents, 1)
    m = torch.zeros(spec.n_agents, spec.act_size)
    for i, size in enumerate(spec.act_valid_size):
        m[i, :size] = 1.0
    return m


class Gaussian:
    """mean: [B, N, A]; log_std: [A]; mask: [N, A] (1 = real entry)."""

    def __init__(self, mean: Tensor, log_std: Tensor, mask: Tensor):
        self.mean, self.log_std, self.mask = mean, log_std.expand_as(mean), mask

    def sample(self) -> Tensor:
        return (self.mean + torch.randn_like(self.mean) * self.log_std.exp()) * self.mask

    def mode(self) -> Tensor:
        return self.mean * self.mask

    def log_prob(self, actions: Tensor) -> Tensor:
        """actions [B, N, A] -> [B, N], summed over real entries."""
        z = (actions - self.mean) * torch.exp(-self.log_std)
        lp = -0.5 * z**2 - self.log_std - 0.5 * math.log(2 * math.pi)
        return (lp * self.mask).sum(-1)

    def entropy(self) -> Tensor:
        ent = 0.5 + 0.5 * math.log(2 * math.pi) + self.log_std
        return (ent * self.mask).sum(-1)


class Categorical:
    """logits: [B, N, A]; actions are int64 [B, N]."""

    def __init__(self, logits: Tensor):
        self.logits = logits - logits.logsumexp(-1, keepdim=True)

    def sample(self) -> Tensor:
        return torch.distributions.Categorical(logits=self.logits).sample()

    def mode(self) -> Tensor:
        return self.logits.argmax(-1)

    def log_prob(self, actions: Tensor) -> Tensor:
        return self.logits.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> Tensor:
        return -(self.logits.exp() * self.logits).sum(-1)


def init_linear(layer: torch.nn.Linear, gain: float) -> torch.nn.Linear:
    """Orthogonal weights with ``gain`` and zero bias (the MAPPO / MAT initialisation)."""
    torch.nn.init.orthogonal_(layer.weight, gain=gain)
    if layer.bias is not None:
        torch.nn.init.zeros_(layer.bias)
    return layer
