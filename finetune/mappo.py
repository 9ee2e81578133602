"""MAPPO: a shared actor over each agent's own observation and a centralised critic.

The actor is ``encoder`` (a pretrain ``Encoder``: MLP or CNN, shared by all agents) followed by a
linear action head; the critic is an MLP on the global state. They are trained by separate
optimisers (``actor_parameters`` / ``critic_parameters``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ma2cl.core.env import TeamSpec
from ma2cl.finetune.distributions import Categorical, Gaussian, InitName, action_mask, action_noise
from ma2cl.pretrain.layers import init_linear, mlp


def reference_init_encoder(encoder: nn.Module) -> None:
    """MAPPO's reference initialisation of a fresh actor encoder, in place: orthogonal weights with ReLU gain
    sqrt(2) and zero biases on every ``Linear`` and ``Conv2d`` (LayerNorms keep ones and zeros)."""
    relu = nn.init.calculate_gain("relu")
    for m in encoder.modules():
        if isinstance(m, (nn.Linear, nn.Conv2d)):
            nn.init.orthogonal_(m.weight, gain=relu)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class MAPPOPolicy(nn.Module):
    """Actor: obs [B, N, ...] -> encoder [B, N, E] -> action head; critic: global_state [B, S] -> V."""

    algo = "mappo"

    def __init__(
        self,
        spec: TeamSpec,
        encoder: nn.Module,
        critic_hidden: int = 64,
        critic_layers: int = 2,
        gain: float = 0.01,
        init_std: float = 0.5,
        init: InitName = "ours",
        fresh_encoder: bool = False,
    ):
        """``init``: ours, or reference = MAPPO's reference initialisation: with ``fresh_encoder``, every
        ``Linear`` and ``Conv2d`` of ``encoder`` orthogonal with ReLU gain sqrt(2) and zero bias
        (:func:`reference_init_encoder`; a pretrained encoder keeps its weights). The action head (gain
        ``gain``), the critic and the std parametrisation are the same under both; the reference's initial
        std 1.0 is the ``--init-std`` the config resolves to."""
        super().__init__()
        self.spec = spec
        self.encoder = encoder
        if init == "reference" and fresh_encoder:
            reference_init_encoder(encoder)
        e = encoder.embed_dim
        self.action_head = init_linear(nn.Linear(e, spec.act_size), gain=gain)
        if spec.act_kind == "continuous":
            self.log_std = nn.Parameter(torch.full((spec.act_size,), float(torch.tensor(init_std).log())))
        self.critic = mlp(
            [spec.global_state_size, *[critic_hidden] * critic_layers, 1],
            nn.ReLU,
            input_norm=True,
            hidden_norm=True,
            gains=[2**0.5] * critic_layers + [1.0],
        )
        self.register_buffer("act_mask", action_mask(spec), persistent=False)

    def distribution(self, obs: Tensor):
        features = self.encoder(obs)  # [B, N, E]
        out = self.action_head(features)  # [B, N, A]
        if self.spec.act_kind == "discrete":
            return Categorical(out)
        return Gaussian(out, self.log_std, self.act_mask)

    def values(self, obs: Tensor, global_state: Tensor) -> Tensor:
        """-> [B, N] (the centralised value, the same for every agent)."""
        return self.critic(global_state).expand(-1, self.spec.n_agents)

    def act(
        self, obs: Tensor, global_state: Tensor, deterministic: bool = False, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """-> actions [B, N, A] (or [B, N] discrete), log_prob [B, N, A] per dimension (or [B, N]), values [B, N].
        ``noise``: the sampling noise (``distributions.action_noise``), drawn here when None."""
        dist = self.distribution(obs)
        if deterministic:
            actions = dist.mode()
        else:
            actions = dist.sample(action_noise(self.spec, obs.shape[0], obs.device) if noise is None else noise)
        return actions, dist.log_prob(actions), self.values(obs, global_state)

    def evaluate_actions(self, obs: Tensor, global_state: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Training pass -> log_prob, entropy [B, N, A] per dimension (discrete [B, N]), values [B, N]."""
        dist = self.distribution(obs)
        return dist.log_prob(actions), dist.entropy(), self.values(obs, global_state)

    def actor_parameters(self) -> list[nn.Parameter]:
        return [p for n, p in self.named_parameters() if not n.startswith("critic.")]

    def critic_parameters(self) -> list[nn.Parameter]:
        return list(self.critic.parameters())
