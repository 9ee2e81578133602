"""Observation encoders shared by pretraining and fine-tuning.

Every encoder maps the joint observation of a team to one embedding per agent::

    obs [B, N, D] float32 (state)  or  [B, N, H, W, C] uint8 (image)   ->   [B, N, E]

Kinds:

- ``mlp``: one MLP shared by all agents, applied to each agent's own observation (MAPPO actor base):
  ``LayerNorm(D)``, then ``layers`` x (``Linear``, ``ReLU``, ``LayerNorm``); the last layer has
  width ``embed_dim``, the others ``hidden``.
- ``cnn``: one CNN shared by all agents (images, e.g. 48x64x4): input ``x / 255``, conv 8x8 stride 4
  (32 channels), conv 4x4 stride 2 (64), conv 3x3 stride 1 (64), ReLU after each, flatten,
  ``Linear`` to ``embed_dim``, ``ReLU``.
- ``mat``: the MAT encoder. A per-agent observation embedding (``base``: ``mlp`` = ``LayerNorm(D)``,
  ``Linear(D, E)``, ``GELU`` for state vectors; ``cnn`` = the CNN above for images), a
  ``LayerNorm``, then ``blocks`` post-LN attention blocks across agents
  (``x = LN(x + Attn(x)); x = LN(x + MLP(x))``, MLP width E, GELU, non-causal).

The weights do not depend on the number of agents, so an encoder can be loaded for a team of
another size; the observation kind, shape and dtype must match (``check_encoder_fits``).
A checkpoint stores an encoder as module ``encoder``: ``encoder.safetensors`` + ``encoder.json``
(= ``Encoder.describe()``), and a policy keeps it in its attribute ``.encoder`` so keys line up.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import torch
import torch.nn.functional as F
import tyro
from torch import Tensor, nn

from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.pretrain.layers import AttentionBlock, mlp

ENCODER_FORMAT = 1


@dataclass
class EncoderConfig:
    """Which observation encoder to build (on the command line, ``kind`` and ``base`` are ``--encoder`` and
    ``--encoder-base``)."""

    kind: Annotated[Literal["mlp", "cnn", "mat"], tyro.conf.arg(name="encoder")] = "mlp"
    """Encoder: mlp = per-agent shared MLP (state), cnn = per-agent shared CNN (images), mat = MAT encoder."""
    base: Annotated[Literal["auto", "mlp", "cnn"], tyro.conf.arg(name="encoder-base")] = "auto"
    """(mat) Per-agent observation embedding: mlp for state vectors, cnn for images; auto = from the obs kind."""
    embed_dim: int = 64
    """Embedding size E per agent."""
    hidden: int = 64
    """(mlp) Width of the hidden layers."""
    layers: int = 2
    """(mlp) Number of Linear layers (the last one outputs embed_dim)."""
    blocks: int = 1
    """(mat) Number of attention blocks across agents."""
    heads: int = 1
    """(mat) Attention heads (must divide embed_dim)."""


# ----------------------------------------------------------------------------- building blocks


class MLPBase(nn.Module):
    """Shared MLP on each agent's state vector: x [..., D] -> [..., out]."""

    def __init__(self, in_size: int, hidden: int, out: int, layers: int):
        super().__init__()
        if layers < 1:
            raise UserError(f"--layers {layers}: expected at least 1")
        self.net = mlp(
            [in_size, *[hidden] * (layers - 1), out], nn.ReLU, input_norm=True, hidden_norm=True, activate_last=True
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class CNNBase(nn.Module):
    """Shared CNN on each agent's image: x [M, H, W, C] (uint8 0..255 or float on that scale) -> [M, out]."""

    def __init__(self, obs_shape: tuple[int, ...], out: int):
        super().__init__()
        h, w, c = obs_shape
        self.convs = nn.Sequential(
            nn.Conv2d(c, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        oh, ow = _conv_out(h, 8, 4), _conv_out(w, 8, 4)
        oh, ow = _conv_out(oh, 4, 2), _conv_out(ow, 4, 2)
        oh, ow = _conv_out(oh, 3, 1), _conv_out(ow, 3, 1)
        if oh < 1 or ow < 1:
            raise UserError(f"cnn encoder: image {h}x{w} is too small for conv 8/4, 4/2, 3/1 (expected at least 36x36)")
        self.fc = nn.Sequential(nn.Linear(64 * oh * ow, out), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        x = x.permute(0, 3, 1, 2).float()  # [M, C, H, W] on the 0..255 scale
        first = self.convs[0]
        # conv(x / 255) = conv_{W / 255}(x): scale the 32x4x8x8 kernel, not the whole batch of images
        h = F.conv2d(x, first.weight / 255.0, first.bias, stride=first.stride)
        return self.fc(self.convs[1:](h))


def _conv_out(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


# ----------------------------------------------------------------------------- the encoder


class Encoder(nn.Module):
    """Joint observation -> one embedding per agent: obs [B, N, *obs_shape] -> [B, N, E]."""

    def __init__(self, cfg: EncoderConfig, spec: TeamSpec):
        super().__init__()
        _check_config(cfg, spec)
        self.cfg = cfg
        self.spec = spec
        self.embed_dim = cfg.embed_dim
        self.obs_shape = tuple(spec.obs_shape)
        e = cfg.embed_dim
        image = spec.obs_kind == "image"
        if cfg.kind == "mlp":
            self.base = MLPBase(spec.obs_shape[0], cfg.hidden, e, cfg.layers)
        elif cfg.kind == "cnn":
            self.base = CNNBase(self.obs_shape, e)
        else:  # mat
            base = cfg.base if cfg.base != "auto" else ("cnn" if image else "mlp")
            if base == "cnn":
                self.base = CNNBase(self.obs_shape, e)
            else:
                self.base = mlp([spec.obs_shape[0], e], nn.GELU, input_norm=True, activate_last=True)
            self.ln = nn.LayerNorm(e)
            self.blocks = nn.Sequential(*[AttentionBlock(e, cfg.heads, pre_ln=False) for _ in range(cfg.blocks)])
        self._image_base = isinstance(self.base, CNNBase)

    def forward(self, obs: Tensor) -> Tensor:
        """obs: [B, N, D] float or [B, N, H, W, C] uint8 (or float on the 0..255 scale) -> [B, N, E]."""
        if tuple(obs.shape[2:]) != self.obs_shape or obs.dim() != 2 + len(self.obs_shape):
            raise ValueError(
                f"encoder expects obs [B, N, {', '.join(map(str, self.obs_shape))}], got {list(obs.shape)}"
            )
        b, n = obs.shape[:2]
        flat = obs.reshape(b * n, *self.obs_shape)
        if not self._image_base:
            flat = flat.float()
        z = self.base(flat).view(b, n, self.embed_dim)
        if self.cfg.kind == "mat":
            z = self.blocks(self.ln(z))
        return z

    def describe(self) -> dict:
        """JSON: the encoder config and the spec it was built for (what ``load_encoder`` needs)."""
        return {
            "format": ENCODER_FORMAT,
            "config": dataclasses.asdict(self.cfg),
            "spec": self.spec.to_json(),
            "embed_dim": self.embed_dim,
        }


def _check_config(cfg: EncoderConfig, spec: TeamSpec) -> None:
    image = spec.obs_kind == "image"
    if cfg.embed_dim < 1:
        raise UserError(f"--embed-dim {cfg.embed_dim}: expected a positive size")
    if cfg.kind == "mlp" and image:
        raise UserError(
            f"encoder kind 'mlp' needs state observations but {spec.env_id} has images {spec.obs_shape}; use cnn or mat"
        )
    if cfg.kind == "cnn" and not image:
        raise UserError(
            f"encoder kind 'cnn' needs image observations but {spec.env_id} has state vectors "
            f"{spec.obs_shape}; use mlp or mat"
        )
    if cfg.kind == "mat":
        if cfg.base == "cnn" and not image:
            raise UserError(f"encoder base 'cnn' needs image observations ({spec.env_id} has state vectors)")
        if cfg.base == "mlp" and image:
            raise UserError(f"encoder base 'mlp' needs state observations ({spec.env_id} has images)")
        if cfg.blocks < 1:
            raise UserError(f"--blocks {cfg.blocks}: expected at least 1")
        if cfg.heads < 1 or cfg.embed_dim % cfg.heads:
            raise UserError(f"--heads {cfg.heads}: must divide --embed-dim {cfg.embed_dim}")
    if image and len(spec.obs_shape) != 3:
        raise UserError(f"{spec.env_id}: image observations must be (H, W, C), got {spec.obs_shape}")
    if not image and len(spec.obs_shape) != 1:
        raise UserError(f"{spec.env_id}: state observations must be (D,), got {spec.obs_shape}")


def build_encoder(cfg: EncoderConfig, spec: TeamSpec) -> Encoder:
    """The encoder ``cfg`` for observations of ``spec`` (UserError if they do not go together)."""
    return Encoder(cfg, spec)


# ----------------------------------------------------------------------------- loading

_FIT_FIELDS = ("obs_kind", "obs_shape", "obs_dtype")


def check_encoder_fits(desc: dict, spec: TeamSpec, source: str) -> None:
    """UserError naming ``source`` if the encoder described by ``desc`` cannot take observations of ``spec``.

    The observation kind, per-agent shape and dtype must be equal; the number of agents may differ.
    """
    if not isinstance(desc, dict) or "spec" not in desc or "config" not in desc:
        raise UserError(f"{source}: not an encoder description (expected keys 'config' and 'spec')")
    theirs = desc["spec"]
    mine = spec.to_json()
    for f in _FIT_FIELDS:
        a, b = mine[f], theirs.get(f)
        if isinstance(a, tuple):
            a = list(a)
        if isinstance(b, tuple):
            b = list(b)
        if a != b:
            raise UserError(
                f"{source}: encoder was trained on {theirs.get('env_id')} with {f}={b!r}, "
                f"but {spec.env_id} has {f}={a!r}; use an encoder pretrained on matching observations"
            )


def encoder_from_description(desc: dict, source: str = "encoder.json") -> Encoder:
    """A freshly initialised encoder with the architecture of ``desc`` (= ``Encoder.describe()``)."""
    if not isinstance(desc, dict) or "config" not in desc or "spec" not in desc:
        raise UserError(f"{source}: not an encoder description (expected keys 'config' and 'spec')")
    if desc.get("format", ENCODER_FORMAT) != ENCODER_FORMAT:
        raise UserError(
            f"{source}: encoder format {desc.get('format')} is not supported "
            f"(this version reads format {ENCODER_FORMAT})"
        )
    from ma2cl.core.config import from_dict

    cfg = from_dict(EncoderConfig, desc["config"], source)
    try:
        spec = TeamSpec.from_json(desc["spec"])
    except (TypeError, KeyError) as e:
        raise UserError(f"{source}: field 'spec' is not a valid TeamSpec ({e})") from None
    return build_encoder(cfg, spec)


def load_encoder(run_or_checkpoint: Path, spec: TeamSpec | None = None, source: str | None = None) -> Encoder:
    """The pretrained encoder of a run (its ``checkpoints/last``) or of one checkpoint directory.

    ``spec``: build it for this team (checked with ``check_encoder_fits``; the number of agents may differ)
    instead of the one it was trained on. ``source`` (e.g. the flag that named the run) starts error messages.
    """
    from ma2cl.core.jsonio import read_json
    from ma2cl.core.runs import load_module, resolve_checkpoint

    ckpt = resolve_checkpoint(Path(run_or_checkpoint))
    meta = ckpt / "encoder.json"
    if not meta.is_file():
        raise UserError(
            f"{source + ': ' if source else ''}{ckpt}: no encoder.json (expected a checkpoint written "
            f"by 'ma2cl pretrain' or a policy with an encoder)"
        )
    desc = read_json(meta)
    if spec is not None:
        check_encoder_fits(desc, spec, source or str(meta))
        desc = {**desc, "spec": spec.to_json()}
    enc = encoder_from_description(desc, str(meta))
    load_module(ckpt, "encoder", enc)
    return enc


# ----------------------------------------------------------------------------- helpers


def sinusoidal_embedding(n: int, width: int) -> Tensor:
    """Fixed sinusoidal embedding of positions 0..n-1: [n, width] (sin on even, cos on odd entries)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    i = torch.arange(0, width, 2, dtype=torch.float32)
    freq = torch.exp(-math.log(10000.0) * i / width)
    out = torch.zeros(n, width)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq[: width // 2])
    return out
