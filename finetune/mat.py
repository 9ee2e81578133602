"""MAT (Multi-Agent Transformer): the pretrain MAT encoder, per-agent values, an autoregressive decoder.

The encoder (``kind="mat"`` from the pretrain stage) maps all agents' observations to
representations [B, N, E] with attention across agents. Each agent's value is a small head on its
representation. The decoder produces agent i's action from the representations and the actions of
agents 0..i-1: rollouts decode autoregressively (N passes), training uses one teacher-forced pass
over the shifted joint action; causal masks make both give the same distributions.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ma2cl.collect.env import TeamSpec
from ma2cl.finetune.distributions import Categorical, Gaussian, action_mask, init_linear


def causal_mask(n: int, device) -> Tensor:
    """[n, n] bool, True where attention is NOT allowed (a later position)."""
    return torch.triu(torch.ones(n, n, dtype=torch.bool, device=device), diagonal=1)


class DecodeBlock(nn.Module):
    """Post-LN: x = LN(x + SelfAttn(x)); x = LN(rep + Attn(q=rep, k=v=x)); x = LN(x + MLP(x)); all causal."""

    def __init__(self, embed_dim: int, heads: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(embed_dim, heads, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(embed_dim, heads, batch_first=True)
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(init_linear(nn.Linear(embed_dim, embed_dim), 2**0.5), nn.GELU(),
                                 init_linear(nn.Linear(embed_dim, embed_dim), 0.01))

    def forward(self, x: Tensor, rep: Tensor) -> Tensor:
        mask = causal_mask(x.shape[1], x.device)
        x = self.ln1(x + self.self_attn(x, x, x, attn_mask=mask, need_weights=False)[0])
        x = self.ln2(rep + self.cross_attn(rep, x, x, attn_mask=mask, need_weights=False)[0])
        return self.ln3(x + self.mlp(x))


class MATDecoder(nn.Module):
    """Shifted joint action [B, N, A'] + representations [B, N, E] -> policy outputs [B, N, A].

    A' = A for continuous actions (zero start vector), A + 1 for discrete (one-hot, slot 0 = start).
    """

    def __init__(self, spec: TeamSpec, embed_dim: int, blocks: int, heads: int, gain: float, init_std: float):
        super().__init__()
        self.spec = spec
        a_in = spec.act_size + 1 if spec.act_kind == "discrete" else spec.act_size
        self.action_embed = nn.Sequential(init_linear(nn.Linear(a_in, embed_dim, bias=spec.act_kind != "discrete"),
                                                      2**0.5), nn.GELU())
        self.ln = nn.LayerNorm(embed_dim)
        self.blocks = nn.ModuleList(DecodeBlock(embed_dim, heads) for _ in range(blocks))
        self.head = nn.Sequential(init_linear(nn.Linear(embed_dim, embed_dim), 2**0.5), nn.GELU(),
                                  nn.LayerNorm(embed_dim), init_linear(nn.Linear(embed_dim, spec.act_size), gain))
        if spec.act_kind == "continuous":
            self.log_std = nn.Parameter(torch.full((spec.act_size,), float(torch.tensor(init_std).log())))

    def forward(self, shifted_actions: Tensor, rep: Tensor) -> Tensor:
        x = self.ln(self.action_embed(shifted_actions))
        for block in self.blocks:
            x = block(x, rep)
        return self.head(x)


class MATPolicy(nn.Module):
    """obs [B, N, ...] -> encoder -> rep [B, N, E] -> per-agent values and the decoder's actions."""

    algo = "mat"

    def __init__(self, spec: TeamSpec, encoder: nn.Module, blocks: int = 1, heads: int = 1, gain: float = 0.01,
                 init_std: float = 0.5):
        super().__init__()
        self.spec = spec
        self.encoder = encoder
        e = encoder.embed_dim
        self.value_head = nn.Sequential(init_linear(nn.Linear(e, e), 2**0.5), nn.GELU(), nn.LayerNorm(e),
                                        init_linear(nn.Linear(e, 1), 1.0))
        self.decoder = MATDecoder(spec, e, blocks, heads, gain, init_std)
        self.register_buffer("act_mask", action_mask(spec), persistent=False)

    # ------------------------------------------------------------------ helpers
    def _dist(self, out: Tensor):
        if self.spec.act_kind == "discrete":
            return Categorical(out)
        return Gaussian(out, self.decoder.log_std, self.act_mask)

    def shift_actions(self, actions: Tensor) -> Tensor:
        """Joint action [B, N, A] (or [B, N] int) -> decoder input [B, N, A'] (start token first)."""
        b, n = actions.shape[:2]
        if self.spec.act_kind == "discrete":
            shifted = torch.zeros(b, n, self.spec.act_size + 1, device=actions.device)
            shifted[:, 0, 0] = 1.0
            shifted[:, 1:] = nn.functional.one_hot(actions[:, :-1].long() + 1, self.spec.act_size + 1).float()
            return shifted
        shifted = torch.zeros(b, n, self.spec.act_size, device=actions.device, dtype=actions.dtype)
        shifted[:, 1:] = actions[:, :-1] * self.act_mask[:-1]
        return shifted

    def values_from_rep(self, rep: Tensor) -> Tensor:
        return self.value_head(rep).squeeze(-1)

    # ------------------------------------------------------------------ interface
    def values(self, obs: Tensor, global_state: Tensor) -> Tensor:
        """-> [B, N] per-agent values (MAT does not use the global state)."""
        return self.values_from_rep(self.encoder(obs))

    @torch.no_grad()
    def act(self, obs: Tensor, global_state: Tensor, deterministic: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """Autoregressive decoding (N decoder passes) -> actions, log_prob [B, N], values [B, N]."""
        rep = self.encoder(obs)
        b, n = rep.shape[:2]
        spec = self.spec
        discrete = spec.act_kind == "discrete"
        shifted = torch.zeros(b, n, spec.act_size + 1 if discrete else spec.act_size, device=rep.device)
        if discrete:
            shifted[:, 0, 0] = 1.0
            actions = torch.zeros(b, n, dtype=torch.long, device=rep.device)
        else:
            actions = torch.zeros(b, n, spec.act_size, device=rep.device)
        log_prob = torch.zeros(b, n, device=rep.device)
        for i in range(n):
            out = self.decoder(shifted, rep)[:, i : i + 1]         # [B, 1, A]
            if discrete:
                dist = Categorical(out)
            else:
                dist = Gaussian(out, self.decoder.log_std, self.act_mask[i : i + 1])
            a = dist.mode() if deterministic else dist.sample()    # [B, 1, A] or [B, 1]
            log_prob[:, i] = dist.log_prob(a)[:, 0]
            actions[:, i] = a[:, 0]
            if i + 1 < n:
                if discrete:
                    shifted[:, i + 1] = nn.functional.one_hot(a[:, 0] + 1, spec.act_size + 1).float()
                else:
                    shifted[:, i + 1] = a[:, 0]
        return actions, log_prob, self.values_from_rep(rep)

    def evaluate_actions(self, obs: Tensor, global_state: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Teacher-forced training pass -> log_prob [B, N], entropy [B, N], values [B, N]."""
        rep = self.encoder(obs)
        dist = self._dist(self.decoder(self.shift_actions(actions), rep))
        return dist.log_prob(actions), dist.entropy(), self.values_from_rep(rep)

    def actor_parameters(self) -> list[nn.Parameter]:
        return list(self.parameters())

    def critic_parameters(self) -> list[nn.Parameter]:
        return []
