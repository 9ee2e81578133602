"""Reference-fidelity options of the models: ``--init`` (MAT / MAPPO) and the MA2CL / MAJOR ``--loss.*`` variants."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from ma2cl.collect.registry import EnvConfig
from ma2cl.core.errors import UserError
from ma2cl.finetune.mappo import MAPPOPolicy
from ma2cl.finetune.mat import MATPolicy
from ma2cl.finetune.policy import build_policy
from ma2cl.finetune.train import FinetuneConfig, resolve
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder, sinusoidal_embedding
from ma2cl.pretrain.objectives import MA2CLOptions, MAJOROptions, build_objective
from ma2cl.pretrain.synthetic import random_batch, state_spec

SPEC = dataclasses.replace(
    state_spec(n_agents=3, obs_size=7, act_size=3, global_state_size=5), act_valid_size=(3, 1, 2)
)


def _cfg(algo: str, **kw) -> FinetuneConfig:
    return resolve(FinetuneConfig(env=EnvConfig(env="mamujoco/HalfCheetah-2x3"), algo=algo, **kw))


def _same_state(a: nn.Module, b: nn.Module) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def _singular_values(w: torch.Tensor) -> torch.Tensor:
    return torch.linalg.svdvals(w.detach().double())


def _assert_orthogonal(w: torch.Tensor, gain: float) -> None:
    torch.testing.assert_close(
        _singular_values(w), torch.full((min(w.shape),), gain, dtype=torch.float64), rtol=1e-5, atol=1e-7
    )


# ----------------------------------------------------------------------------- --init: presets and old choice


@pytest.mark.parametrize("algo", ["mat", "mappo"])
@pytest.mark.parametrize("preset", ["default", "mamujoco", "maqc"])
def test_every_preset_chooses_the_reference_init(algo, preset):
    assert _cfg(algo, preset=preset).init == "reference"
    assert _cfg(algo, preset=preset, init="ours").init == "ours"
    with pytest.raises(UserError, match="--init"):
        _cfg(algo, init="other")


def test_init_ours_builds_exactly_the_explicit_old_construction():
    encoder_cfg = EncoderConfig(kind="mat", embed_dim=64, hidden=64, layers=2, blocks=1, heads=1)
    torch.manual_seed(3)
    built = build_policy(_cfg("mat", init="ours"), SPEC)
    torch.manual_seed(3)
    explicit = MATPolicy(SPEC, build_encoder(encoder_cfg, SPEC), blocks=1, heads=1, gain=0.01, init_std=0.5)
    _same_state(built, explicit)
    encoder_cfg = dataclasses.replace(encoder_cfg, kind="mlp")
    torch.manual_seed(3)
    built = build_policy(_cfg("mappo", init="ours"), SPEC)
    torch.manual_seed(3)
    explicit = MAPPOPolicy(
        SPEC, build_encoder(encoder_cfg, SPEC), critic_hidden=64, critic_layers=2, gain=0.01, init_std=0.5
    )
    _same_state(built, explicit)
    assert _cfg("mat", init="ours").init_std == _cfg("mappo", init="ours").init_std == 0.5


# ----------------------------------------------------------------------------- MAT reference


def test_mat_reference_std_starts_at_sigmoid_one_half_and_never_exceeds_half():
    policy = build_policy(_cfg("mat"), SPEC)
    assert torch.equal(policy.decoder.log_std.data, torch.ones(3))  # the reference's parameter
    std = policy.decoder.action_log_std().exp()
    torch.testing.assert_close(std, torch.full((3,), 0.5 / (1 + math.exp(-1))))
    for value in (-30.0, 0.0, 5.0, 80.0):
        policy.decoder.log_std.data.fill_(value)
        assert (policy.decoder.action_log_std().exp() <= 0.5).all()
        assert torch.isfinite(policy.decoder.action_log_std()).all()
    # the sampler and the training pass use the same std
    obs = torch.randn(5, 3, 7)
    actions, log_prob, _ = policy.act(obs, torch.zeros(5, 5))
    lp, ent, _ = policy.evaluate_actions(obs, torch.zeros(5, 5), actions)
    torch.testing.assert_close(lp, log_prob, rtol=1e-5, atol=1e-5)
    expected = 0.5 + 0.5 * math.log(2 * math.pi) + math.log(0.5 / (1 + math.exp(-80.0)))
    torch.testing.assert_close(ent[:, 0], torch.full((5, 3), expected))


def test_mat_reference_init_std_maps_to_the_sigmoid_and_is_bounded():
    policy = build_policy(_cfg("mat", init_std=0.2), SPEC)
    torch.testing.assert_close(policy.decoder.action_log_std().exp(), torch.full((3,), 0.2))
    with pytest.raises(UserError, match="--init-std 0.5"):
        build_policy(_cfg("mat", init_std=0.5), SPEC)
    ours = build_policy(_cfg("mat", init="ours", init_std=0.7), SPEC)
    torch.testing.assert_close(ours.decoder.action_log_std().exp(), torch.full((3,), 0.7))


def test_mat_reference_gains():
    policy = build_policy(_cfg("mat", blocks=2, heads=2), SPEC)
    e, relu = 64, math.sqrt(2)
    enc = policy.encoder
    _assert_orthogonal(enc.base[1].weight, relu)  # observation embedding
    for block in enc.blocks:
        for i in range(3):  # q, k, v one at a time
            _assert_orthogonal(block.attn.qkv.weight[i * e : (i + 1) * e], 0.01)
        _assert_orthogonal(block.attn.proj.weight, 0.01)
        _assert_orthogonal(block.mlp[0].weight, relu)
        _assert_orthogonal(block.mlp[2].weight, 0.01)
        assert not block.attn.qkv.bias.any() and not block.mlp[2].bias.any()
    for block in policy.decoder.blocks:
        for attn in (block.self_attn, block.cross_attn):
            for i in range(3):
                _assert_orthogonal(attn.in_proj_weight[i * e : (i + 1) * e], 0.01)
            _assert_orthogonal(attn.out_proj.weight, 0.01)
        _assert_orthogonal(block.mlp[2].weight, 0.01)
    _assert_orthogonal(policy.value_head[-1].weight, 0.01)
    _assert_orthogonal(policy.decoder.head[-1].weight, 0.01)
    # the old choice: Xavier attention in the decoder, value head output gain 1
    ours = build_policy(_cfg("mat", init="ours"), SPEC)
    _assert_orthogonal(ours.value_head[-1].weight, 1.0)
    assert _singular_values(ours.decoder.blocks[0].self_attn.in_proj_weight[:e]).max() > 0.5


def test_mat_reference_keeps_a_pretrained_encoder(tmp_path):
    torch.manual_seed(0)
    encoder = build_encoder(EncoderConfig(kind="mat"), SPEC)
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    MATPolicy(SPEC, encoder, init="reference", fresh_encoder=False)
    for k, v in encoder.state_dict().items():
        assert torch.equal(v, before[k]), k
    MATPolicy(SPEC, encoder, init="reference", fresh_encoder=True)
    assert not torch.equal(encoder.state_dict()["blocks.0.attn.proj.weight"], before["blocks.0.attn.proj.weight"])


# ----------------------------------------------------------------------------- MAPPO reference


def test_mappo_reference_std_one_and_relu_gains():
    policy = build_policy(_cfg("mappo"), SPEC)
    assert torch.equal(policy.log_std.data, torch.zeros(3))
    torch.testing.assert_close(policy.log_std.exp(), torch.ones(3))
    linears = [m for m in policy.encoder.modules() if isinstance(m, nn.Linear)]
    assert len(linears) == 2
    for layer in linears:
        _assert_orthogonal(layer.weight, math.sqrt(2))
        assert not layer.bias.any()
    _assert_orthogonal(policy.action_head.weight, 0.01)
    ours = build_policy(_cfg("mappo", init="ours"), SPEC)
    ours_linears = [m for m in ours.encoder.modules() if isinstance(m, nn.Linear)]
    assert ours_linears[0].bias.any()  # PyTorch's default init


# ----------------------------------------------------------------------------- MA2CL / MAJOR options


def _objective(name: str, n=3, d=5, a=2, e=8, seed=0, **options):
    torch.manual_seed(seed)
    spec = state_spec(n_agents=n, obs_size=d, act_size=a)
    enc = build_encoder(EncoderConfig(kind="mlp", embed_dim=e, hidden=8), spec)
    cls = MA2CLOptions if name == "ma2cl" else MAJOROptions
    return spec, build_objective(name, cls(projector_hidden=16, **options), enc, spec)


def _ma2cl_batch(spec):
    torch.manual_seed(7)
    batch = random_batch(spec, 4, k=1)
    batch["mask_index"] = torch.tensor([[1], [2], [0], [1]])
    return batch


def test_ma2cl_default_options_are_the_explicit_old_construction():
    spec, default = _objective("ma2cl")
    _, explicit = _objective("ma2cl", recon_block="pre-ln", embedding_on="token")
    _same_state(default, explicit)
    assert all(block.pre_ln for block in default.recon)
    assert default.agent_embedding.table.shape == (3, 8 + 2)  # the whole [z_hat : a] token
    batch = _ma2cl_batch(spec)
    torch.testing.assert_close(default.loss(batch)[0], explicit.loss(batch)[0], rtol=0, atol=0)


def _hand_loss(obj, batch, tokens_of):
    """The MA2CL loss with team keys, tokens built by ``tokens_of(z_hat [N, E], a [N, A])``."""
    obs, act = batch["obs"], batch["actions"]
    total = 0.0
    for i in range(obs.shape[0]):
        m = int(batch["mask_index"][i, 0])
        o, a_ = obs[i, 1].clone(), act[i, 1].clone()
        o[m], a_[m] = obs[i, 0, m], act[i, 0, m]
        z_hat = obj.projector(obj.encoder(o[None]))[0]
        q = obj.recon(tokens_of(z_hat, a_)[None])[0, m, :8]
        keys = obj.target_projector(obj.target_encoder(obs[i : i + 1, 1]))[0]
        scores = keys @ (q @ obj.similarity.W)
        total = total - (scores[m] - torch.logsumexp(scores, 0))
    return total / obs.shape[0]


def test_ma2cl_embedding_on_latent_adds_a_width_e_embedding_to_z_hat_only():
    spec, obj = _objective("ma2cl", embedding_on="latent")
    table = obj.agent_embedding.table
    assert table.shape == (3, 8)
    batch = _ma2cl_batch(spec)
    loss, _ = obj.loss(batch)
    torch.testing.assert_close(
        loss, _hand_loss(obj, batch, lambda z, a: torch.cat([z + table, a], 1)), rtol=1e-5, atol=1e-5
    )
    ours = _hand_loss(obj, batch, lambda z, a: torch.cat([z, a], 1) + sinusoidal_embedding(3, 10))
    assert abs(float(loss.detach()) - float(ours.detach())) > 1e-4  # the option changes the computation
    _, learned = _objective("ma2cl", embedding_on="latent", agent_embedding="learned")
    assert learned.agent_embedding.table.shape == (3, 8)


def test_ma2cl_post_ln_reconstruction_block():
    spec, obj = _objective("ma2cl", recon_block="post-ln", recon_blocks=2)
    width = 8 + 2
    for block in obj.recon:
        assert not block.pre_ln
        for i in range(3):
            _assert_orthogonal(block.attn.qkv.weight[i * width : (i + 1) * width], 0.01)
        _assert_orthogonal(block.attn.proj.weight, 0.01)
        _assert_orthogonal(block.mlp[2].weight, 0.01)
        _assert_orthogonal(block.mlp[0].weight, math.sqrt(2))
    tokens = torch.randn(4, 3, width) * 5 + 3
    out = obj.recon(tokens)  # ends in a LayerNorm: unit rows
    torch.testing.assert_close(out.mean(-1), torch.zeros(4, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(out.var(-1, unbiased=False), torch.ones(4, 3), atol=1e-3, rtol=0)
    batch = _ma2cl_batch(spec)
    loss, _ = obj.loss(batch)
    table = obj.agent_embedding.table
    torch.testing.assert_close(
        loss, _hand_loss(obj, batch, lambda z, a: torch.cat([z, a], 1) + table), rtol=1e-5, atol=1e-5
    )
    _, pre = _objective("ma2cl")
    assert pre.recon(tokens).var(-1, unbiased=False).sub(1).abs().max() > 0.1  # pre-LN output is not normalised


def test_major_mlp_predictor():
    spec, default = _objective("major")
    _, explicit = _objective("major", major_predictor="linear")
    _same_state(default, explicit)
    assert isinstance(default.predictor, nn.Linear)
    spec, obj = _objective("major", major_predictor="mlp")
    assert [p.shape for p in obj.predictor.parameters()] == [(16, 8), (16,), (8, 16), (8,)]
    batch = random_batch(spec, 4, k=1)
    loss, _ = obj.loss(batch)
    loss.backward()
    assert obj.predictor[0].weight.grad.abs().sum() > 0
    with torch.no_grad():  # by hand
        z = obj.step(obj.encoder(batch["obs"][:, 0]), batch["actions"][:, 0])
        p = nn.functional.normalize(obj.predictor[2](nn.functional.gelu(obj.predictor[0](obj.projector(z)))), dim=-1)
        y = nn.functional.normalize(obj.target_projector(obj.target_encoder(batch["obs"][:, 1])), dim=-1)
        torch.testing.assert_close(loss.detach(), (2 - 2 * (p * y).sum(-1)).mean(), rtol=1e-5, atol=1e-6)
