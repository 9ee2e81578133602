"""MAT (Multi-Agent Transformer): the pretrain MAT encoder, per-agent values, an autoregressive decoder.

The encoder (``kind="mat"`` from the pretrain stage) maps all agents' observations to
representations [B, N, E] with attention across agents. Each agent's value is a small head on its
representation. The decoder produces agent i's action from the representations and the actions of
agents 0..i-1: rollouts decode autoregressively (N passes), training uses one teacher-forced pass
over the shifted joint action; causal masks make both give the same distributions.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.finetune.distributions import Categorical, Gaussian, InitName, action_mask, action_noise
from ma2cl.pretrain.layers import Attention, init_attention, init_linear, mlp

CACHE_KEYS = ("self_k", "self_v", "cross_k", "cross_v")
"""The per-block decoding cache's growing keys and values (``DecodeBlock.step``)."""

REFERENCE_STD_CAP = 0.5
"""``--init reference``: std = sigmoid(log_std) * this (MAT's reference), so the std never exceeds it."""


class DecodeBlock(nn.Module):
    """Post-LN: x = LN(x + SelfAttn(x)); x = LN(rep + Attn(q=rep, k=v=x)); x = LN(x + MLP(x)); all causal."""

    def __init__(self, embed_dim: int, heads: int):
        super().__init__()
        self.self_attn = Attention(embed_dim, heads)
        self.cross_attn = Attention(embed_dim, heads)
        self.ln1, self.ln2, self.ln3 = nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim), nn.LayerNorm(embed_dim)
        self.mlp = mlp([embed_dim, embed_dim, embed_dim], nn.GELU, gains=[2**0.5, 0.01])

    def forward(self, x: Tensor, rep: Tensor) -> Tensor:
        """Teacher-forced: x [B, N, E] embedded shifted actions, rep [B, N, E] -> [B, N, E]."""
        x = self.ln1(x + self.self_attn.attend(*self.self_attn.query_keys_values(x), causal=True))
        x = self.ln2(
            rep + self.cross_attn.attend(self.cross_attn.query(rep), *self.cross_attn.keys_values(x), causal=True)
        )
        return self.ln3(x + self.mlp(x))

    def start(self, rep: Tensor) -> dict[str, Tensor]:
        """Decoding cache for rep [B, N, E]: the queries of rep (computed once) and the keys/values of the
        positions decoded so far (none yet: [B, H, 0, E/H])."""
        empty = self.self_attn.query(rep)[:, :, :0]
        return {"rep": rep, "rep_q": self.cross_attn.query(rep), **dict.fromkeys(CACHE_KEYS, empty)}

    def step(self, x: Tensor, i: int, cache: dict[str, Tensor]) -> Tensor:
        """Position i only: x [B, 1, E] (the embedded action of agent i - 1) -> [B, 1, E].

        Equals ``forward(...)[:, i:i+1]`` given positions 0..i-1 went through ``step`` before:
        their keys and values are in ``cache``, which this call extends by position i (out of place, so
        it also runs under ``torch.func.vmap``).
        """
        q, k, v = self.self_attn.query_keys_values(x)
        cache["self_k"], cache["self_v"] = torch.cat([cache["self_k"], k], 2), torch.cat([cache["self_v"], v], 2)
        x = self.ln1(x + self.self_attn.attend(q, cache["self_k"], cache["self_v"], causal=False))
        k, v = self.cross_attn.keys_values(x)
        cache["cross_k"], cache["cross_v"] = torch.cat([cache["cross_k"], k], 2), torch.cat([cache["cross_v"], v], 2)
        x = self.ln2(
            cache["rep"][:, i : i + 1]
            + self.cross_attn.attend(cache["rep_q"][:, :, i : i + 1], cache["cross_k"], cache["cross_v"], causal=False)
        )
        return self.ln3(x + self.mlp(x))


class MATDecoder(nn.Module):
    """Shifted joint action [B, N, A'] + representations [B, N, E] -> policy outputs [B, N, A].

    A' = A for continuous actions (zero start vector), A + 1 for discrete (one-hot, slot 0 = start).
    """

    def __init__(
        self,
        spec: TeamSpec,
        embed_dim: int,
        blocks: int,
        heads: int,
        gain: float,
        init_std: float | None = None,
        init: InitName = "ours",
    ):
        super().__init__()
        self.spec, self.init = spec, init
        a_in = spec.act_size + 1 if spec.act_kind == "discrete" else spec.act_size
        self.action_embed = mlp(
            [a_in, embed_dim], nn.GELU, activate_last=True, gains=[2**0.5], bias=spec.act_kind != "discrete"
        )
        self.ln = nn.LayerNorm(embed_dim)
        self.blocks = nn.ModuleList(DecodeBlock(embed_dim, heads) for _ in range(blocks))
        self.head = mlp([embed_dim, embed_dim, spec.act_size], nn.GELU, hidden_norm=True, gains=[2**0.5, gain])
        if spec.act_kind == "continuous":
            self.log_std = nn.Parameter(torch.full((spec.act_size,), _std_parameter(init_std, init)))
        if init == "reference":
            for block in self.blocks:
                init_attention(block.self_attn, 0.01)
                init_attention(block.cross_attn, 0.01)

    def action_log_std(self) -> Tensor:
        """log of the action std [A]: ``log_std`` itself (ours), log(sigmoid(log_std) * 0.5) (reference)."""
        if self.init == "reference":
            return F.logsigmoid(self.log_std) + math.log(REFERENCE_STD_CAP)
        return self.log_std

    def forward(self, shifted_actions: Tensor, rep: Tensor) -> Tensor:
        """Teacher-forced pass over all N positions."""
        x = self.ln(self.action_embed(shifted_actions))
        for block in self.blocks:
            x = block(x, rep)
        return self.head(x)

    def start(self, rep: Tensor) -> list[dict[str, Tensor]]:
        """Per-block decoding caches for representations rep [B, N, E]."""
        return [block.start(rep) for block in self.blocks]

    def step(self, shifted_action: Tensor, i: int, caches: list[dict[str, Tensor]]) -> Tensor:
        """Incremental decoding of position i: shifted_action [B, 1, A'] -> policy output [B, 1, A]."""
        x = self.ln(self.action_embed(shifted_action))
        for block, cache in zip(self.blocks, caches):
            x = block.step(x, i, cache)
        return self.head(x)


def _std_parameter(init_std: float | None, init: InitName) -> float:
    """The initial value of ``log_std`` that gives std ``init_std`` under the ``init`` parametrisation
    (None: 0.5 for ours; the reference's parameter 1.0, std sigmoid(1) * 0.5 = 0.366)."""
    if init != "reference":
        return float(torch.tensor(0.5 if init_std is None else init_std).log())
    if init_std is None:
        return 1.0
    if not 0.0 < init_std < REFERENCE_STD_CAP:
        raise UserError(
            f"--init-std {init_std}: MAT with --init reference keeps the std below {REFERENCE_STD_CAP} "
            f"(sigmoid(log_std) * {REFERENCE_STD_CAP}); expected a value in (0, 0.5)"
        )
    return math.log(init_std / (REFERENCE_STD_CAP - init_std))  # logit(init_std / 0.5)


def reference_init_encoder(encoder: nn.Module) -> None:
    """MAT's reference initialisation of a fresh MAT encoder, in place: orthogonal, gain 0.01 on every attention
    projection and on the second layer of each block MLP, ReLU gain sqrt(2) on the first layer and on the
    state observation embedding (an image base keeps PyTorch's init); zero biases."""
    relu = nn.init.calculate_gain("relu")
    if isinstance(encoder.base, nn.Sequential):
        for layer in encoder.base:
            if isinstance(layer, nn.Linear):
                init_linear(layer, relu)
    for block in encoder.blocks:
        block.reference_init()


class MATPolicy(nn.Module):
    """obs [B, N, ...] -> encoder -> rep [B, N, E] -> per-agent values and the decoder's actions."""

    algo = "mat"

    def __init__(
        self,
        spec: TeamSpec,
        encoder: nn.Module,
        blocks: int = 1,
        heads: int = 1,
        gain: float = 0.01,
        init_std: float | None = None,
        init: InitName = "ours",
        fresh_encoder: bool = False,
    ):
        """``init``: ours, or reference = MAT's reference initialisation and std parametrisation
        (``sigmoid(log_std) * 0.5``); ``init_std`` None = 0.5 (ours), sigmoid(1) * 0.5 (reference); with
        ``fresh_encoder`` the reference also re-initialises ``encoder`` (:func:`reference_init_encoder`; a
        pretrained encoder keeps its weights)."""
        super().__init__()
        self.spec = spec
        self.encoder = encoder
        if init == "reference" and fresh_encoder:
            reference_init_encoder(encoder)
        e = encoder.embed_dim
        value_gain = 0.01 if init == "reference" else 1.0
        self.value_head = mlp([e, e, 1], nn.GELU, hidden_norm=True, gains=[2**0.5, value_gain])
        self.decoder = MATDecoder(spec, e, blocks, heads, gain, init_std, init)
        self.register_buffer("act_mask", action_mask(spec), persistent=False)

    # ------------------------------------------------------------------ helpers
    def _dist(self, out: Tensor):
        if self.spec.act_kind == "discrete":
            return Categorical(out)
        return Gaussian(out, self.decoder.action_log_std(), self.act_mask)

    def shift_actions(self, actions: Tensor) -> Tensor:
        """Joint action [B, N, A] (or [B, N] int) -> decoder input [B, N, A'] (start token first)."""
        if self.spec.act_kind == "discrete":
            start = torch.zeros_like(actions[:, :1]).long()  # one-hot slot 0 = the start token
            return nn.functional.one_hot(torch.cat([start, actions[:, :-1].long() + 1], 1), self.spec.act_size + 1).to(
                torch.get_default_dtype()
            )
        return torch.cat([torch.zeros_like(actions[:, :1]), actions[:, :-1] * self.act_mask[:-1]], 1)

    def values_from_rep(self, rep: Tensor) -> Tensor:
        return self.value_head(rep).squeeze(-1)

    # ------------------------------------------------------------------ interface
    def values(self, obs: Tensor, global_state: Tensor) -> Tensor:
        """-> [B, N] per-agent values (MAT does not use the global state)."""
        return self.values_from_rep(self.encoder(obs))

    @torch.no_grad()
    def act(
        self, obs: Tensor, global_state: Tensor, deterministic: bool = False, noise: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Autoregressive decoding -> actions, log_prob ([B, N, A] per dimension; discrete [B, N]), values [B, N].

        Agent i's action is drawn given agents 0..i-1's; each of the N steps runs the decoder on
        position i only, reusing the keys/values of the earlier positions and the encoder-side
        queries (``MATDecoder.step``), so a joint action costs about one teacher-forced pass.
        ``noise``: the sampling noise (``distributions.action_noise``), drawn here when None.
        """
        rep = self.encoder(obs)
        n, spec = rep.shape[1], self.spec
        if noise is None and not deterministic:
            noise = action_noise(spec, rep.shape[0], rep.device)
        caches = self.decoder.start(rep)
        if spec.act_kind == "discrete":
            shifted = nn.functional.one_hot(torch.zeros_like(rep[:, :1, 0]).long(), spec.act_size + 1).to(rep.dtype)
            picked, log_probs = [], []
            for i in range(n):
                dist = Categorical(self.decoder.step(shifted, i, caches))  # logits [B, 1, A]
                a = dist.mode() if noise is None else dist.sample(noise[:, i : i + 1])  # [B, 1]
                picked.append(a)
                log_probs.append(dist.log_prob(a))
                shifted = nn.functional.one_hot(a + 1, spec.act_size + 1).to(rep.dtype)
            return torch.cat(picked, 1), torch.cat(log_probs, 1), self.values_from_rep(rep)
        # continuous: sample agent by agent, then the log-probabilities of the whole joint action at once
        shifted = torch.zeros_like(rep[:, :1, :1]).expand(-1, -1, spec.act_size)
        log_std = self.decoder.action_log_std()
        std = log_std.exp()
        means, actions = [], []
        for i in range(n):
            mean = self.decoder.step(shifted, i, caches)  # [B, 1, A]
            shifted = mean if noise is None else mean + noise[:, i : i + 1] * std
            shifted = shifted * self.act_mask[i]
            means.append(mean)
            actions.append(shifted)
        joint = torch.cat(actions, 1)
        log_prob = Gaussian(torch.cat(means, 1), log_std, self.act_mask).log_prob(joint)
        return joint, log_prob, self.values_from_rep(rep)

    def evaluate_actions(self, obs: Tensor, global_state: Tensor, actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Teacher-forced training pass -> log_prob, entropy ([B, N, A] per dimension; discrete [B, N]), values."""
        rep = self.encoder(obs)
        dist = self._dist(self.decoder(self.shift_actions(actions), rep))
        return dist.log_prob(actions), dist.entropy(), self.values_from_rep(rep)

    def actor_parameters(self) -> list[nn.Parameter]:
        return list(self.parameters())

    def critic_parameters(self) -> list[nn.Parameter]:
        return []
