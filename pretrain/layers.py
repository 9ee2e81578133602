"""Layers shared by the encoders, the objectives and the policies: one MLP, one attention, one block.

- :func:`mlp`: a stack of ``Linear`` layers with an activation (and optional ``LayerNorm``) between
  them; the MAPPO actor base and critic, the MAT heads, the projectors and every transformer
  block's MLP are this one function with different widths and options.
- :class:`Attention`: multi-head attention over tokens ``[B, L, W]`` (fused projections,
  ``scaled_dot_product_attention``), with the pieces incremental decoding needs.
- :class:`AttentionBlock`: a transformer block of self-attention and MLP, post-LN (MAT encoder) or
  pre-LN (MA2CL reconstruction, MAJOR transition).

Parameter names are part of the checkpoint format (safetensors keys): the module indices of
:func:`mlp` follow its layer order exactly, and :class:`Attention` has two parameter layouts (see
there), so encoders and policies saved before keep loading.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ma2cl.core.errors import UserError


def init_linear(layer: nn.Linear, gain: float) -> nn.Linear:
    """Orthogonal weights with ``gain`` and zero bias (the MAPPO / MAT initialisation)."""
    nn.init.orthogonal_(layer.weight, gain=gain)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
    return layer


def init_attention(attn: Attention, gain: float) -> Attention:
    """Orthogonal init with ``gain`` of each of the query, key, value ([E, E] blocks of the fused projection,
    one at a time) and output projections, zero biases (MAT's reference initialisation)."""
    weight, bias = attn._in_proj()
    e = attn.embed_dim
    with torch.no_grad():
        for i in range(3):
            nn.init.orthogonal_(weight[i * e : (i + 1) * e], gain=gain)
        nn.init.zeros_(bias)
    init_linear(attn.proj if attn.layout == "qkv" else attn.out_proj, gain)
    return attn


def mlp(
    sizes: Sequence[int],
    activation: Callable[[], nn.Module] = nn.GELU,
    *,
    input_norm: bool = False,
    hidden_norm: bool = False,
    activate_last: bool = False,
    gains: Sequence[float] | None = None,
    bias: bool = True,
) -> nn.Sequential:
    """Linear layers of widths ``sizes[0] -> sizes[1] -> ... -> sizes[-1]``: x [..., sizes[0]] -> [..., sizes[-1]].

    Module order (and so parameter names ``0.weight``, ...): a ``LayerNorm(sizes[0])`` first if
    ``input_norm``; then each ``Linear``, followed, except after the last one unless
    ``activate_last``, by ``activation()`` and, if ``hidden_norm``, a ``LayerNorm``. ``gains``: one per
    Linear, orthogonal init with that gain and zero bias (:func:`init_linear`); None = PyTorch's
    default init. Each Linear is initialised right after it is created, so the random stream is
    used in layer order.
    """
    if len(sizes) < 2:
        raise ValueError(f"mlp needs at least an input and an output size, got {list(sizes)}")
    if gains is not None and len(gains) != len(sizes) - 1:
        raise ValueError(f"mlp: {len(sizes) - 1} layers but {len(gains)} gains")
    mods: list[nn.Module] = [nn.LayerNorm(sizes[0])] if input_norm else []
    for i, (width_in, width_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layer = nn.Linear(width_in, width_out, bias=bias)
        mods.append(layer if gains is None else init_linear(layer, gains[i]))
        if i < len(sizes) - 2 or activate_last:
            mods.append(activation())
            if hidden_norm:
                mods.append(nn.LayerNorm(width_out))
    return nn.Sequential(*mods)


class Attention(nn.Module):
    """Multi-head attention, the query from one sequence and keys/values from the same or another.

    Tokens are ``[B, L, E]``, heads are laid out ``[B, H, L, E/H]``. Two parameter layouts, both in
    saved checkpoints:

    - ``layout="torch"`` (MAT decoder): named and initialised like ``torch.nn.MultiheadAttention``:
      ``in_proj_weight`` [3E, E] (query, key, value rows; Xavier uniform), ``in_proj_bias`` [3E]
      (zeros), ``out_proj`` (zero bias);
    - ``layout="qkv"`` (encoder and objective blocks): ``qkv`` = ``Linear(E, 3E)``,
      ``proj`` = ``Linear(E, E)``, PyTorch's default init.

    The computation is the same for both.
    """

    def __init__(self, embed_dim: int, heads: int, layout: Literal["torch", "qkv"] = "torch"):
        super().__init__()
        if embed_dim % heads:
            raise UserError(f"--heads {heads}: must divide the embedding size {embed_dim}")
        self.embed_dim, self.heads, self.layout = embed_dim, heads, layout
        if layout == "qkv":
            self.qkv = nn.Linear(embed_dim, 3 * embed_dim)
            self.proj = nn.Linear(embed_dim, embed_dim)
        else:
            self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
            self.in_proj_bias = nn.Parameter(torch.empty(3 * embed_dim))
            self.out_proj = nn.Linear(embed_dim, embed_dim)
            nn.init.xavier_uniform_(self.in_proj_weight)
            nn.init.zeros_(self.in_proj_bias)
            nn.init.zeros_(self.out_proj.bias)

    def _in_proj(self) -> tuple[Tensor, Tensor]:
        """The fused query/key/value projection: weight [3E, E], bias [3E]."""
        if self.layout == "qkv":
            return self.qkv.weight, self.qkv.bias
        return self.in_proj_weight, self.in_proj_bias

    def _heads(self, x: Tensor, parts: int) -> Tensor:
        """[B, L, parts * E] -> [parts, B, H, L, E/H]."""
        b, n, _ = x.shape
        return x.view(b, n, parts, self.heads, self.embed_dim // self.heads).permute(2, 0, 3, 1, 4)

    def query(self, x: Tensor) -> Tensor:
        """x [B, L, E] -> queries [B, H, L, E/H]."""
        e = self.embed_dim
        weight, bias = self._in_proj()
        return self._heads(F.linear(x, weight[:e], bias[:e]), 1)[0]

    def keys_values(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x [B, L, E] -> keys, values [B, H, L, E/H]."""
        e = self.embed_dim
        weight, bias = self._in_proj()
        k, v = self._heads(F.linear(x, weight[e:], bias[e:]), 2)
        return k, v

    def query_keys_values(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Self-attention projections in one matmul: x [B, L, E] -> q, k, v [B, H, L, E/H]."""
        q, k, v = self._heads(F.linear(x, *self._in_proj()), 3)
        return q, k, v

    def attend(self, q: Tensor, k: Tensor, v: Tensor, causal: bool) -> Tensor:
        """q [B, H, Lq, d], k / v [B, H, Lk, d] -> [B, Lq, E] (causal: query i sees keys 0..i)."""
        y = F.scaled_dot_product_attention(q, k, v, is_causal=causal)
        b, _, n, _ = y.shape
        out = self.proj if self.layout == "qkv" else self.out_proj
        return out(y.transpose(1, 2).reshape(b, n, self.embed_dim))

    def forward(self, x: Tensor, causal: bool = False) -> Tensor:
        """Self-attention: x [B, L, E] -> [B, L, E]."""
        return self.attend(*self.query_keys_values(x), causal=causal)

    def forward_rows(self, x_rows: Tensor, x: Tensor) -> Tensor:
        """Self-attention outputs at some positions only (non-causal): queries from x_rows [B, M, E] (rows of x),
        keys and values from all of x [B, L, E] -> [B, M, E]. The same function as ``forward`` at those rows,
        without the query projections, attention rows and output projections of the others."""
        return self.attend(self.query(x_rows), *self.keys_values(x), causal=False)


class AttentionBlock(nn.Module):
    """Transformer block of self-attention and MLP on tokens [B, L, W] (non-causal).

    ``pre_ln=False`` (MAT encoder): ``x = LN(x + Attn(x)); x = LN(x + MLP(x))``.
    ``pre_ln=True`` (MA2CL reconstruction, MAJOR): ``h = Attn(LN(x)) + x; x = MLP(LN(h)) + h``.
    The MLP is ``Linear(W, mlp_ratio*W)``, ``GELU``, ``Linear(mlp_ratio*W, W)``.
    """

    def __init__(self, width: int, heads: int, pre_ln: bool, mlp_ratio: int = 1):
        super().__init__()
        self.pre_ln = pre_ln
        self.ln1 = nn.LayerNorm(width)
        self.ln2 = nn.LayerNorm(width)
        self.attn = Attention(width, heads, layout="qkv")
        self.mlp = mlp([width, mlp_ratio * width, width], nn.GELU)

    def reference_init(self) -> AttentionBlock:
        """MAT's reference initialisation, in place: orthogonal with gain 0.01 on the query, key, value and
        output projections and on the MLP's second layer, ReLU gain sqrt(2) on its first; zero biases."""
        init_attention(self.attn, 0.01)
        init_linear(cast(nn.Linear, self.mlp[0]), nn.init.calculate_gain("relu"))
        init_linear(cast(nn.Linear, self.mlp[2]), 0.01)
        return self

    def forward(self, x: Tensor) -> Tensor:
        """x [B, L, W] -> [B, L, W]."""
        if self.pre_ln:
            h = x + self.attn(self.ln1(x))
            return h + self.mlp(self.ln2(h))
        x = self.ln1(x + self.attn(x))
        return self.ln2(x + self.mlp(x))

    def forward_rows(self, x: Tensor, rows: Tensor) -> Tensor:
        """The block's outputs at some positions only: x [B, L, W], rows [B, M] int64 -> [B, M, W], equal to
        ``forward(x)`` gathered at ``rows``. Everything after attention is per position, so only the M rows
        go through the query and output projections, the LayerNorms and the MLP (keys and values need all L)."""
        index = rows[..., None].expand(-1, -1, x.shape[-1])
        if self.pre_ln:
            normed = self.ln1(x)
            h = x.gather(1, index) + self.attn.forward_rows(normed.gather(1, index), normed)
            return h + self.mlp(self.ln2(h))
        x_rows = x.gather(1, index)
        h = self.ln1(x_rows + self.attn.forward_rows(x_rows, x))
        return self.ln2(h + self.mlp(h))
