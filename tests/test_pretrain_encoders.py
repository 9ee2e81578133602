"""Encoders: shapes, weight sharing across agents, checks, and the checkpoint round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ma2cl.core.errors import UserError
from ma2cl.core.runs import Checkpoint, save_checkpoint
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder, check_encoder_fits, load_encoder, sinusoidal_embedding
from ma2cl.pretrain.synthetic import image_spec, random_batch, state_spec

torch.set_num_threads(1)

CASES = [
    ("mlp", "auto", "state"),
    ("cnn", "auto", "image"),
    ("mat", "auto", "state"),
    ("mat", "cnn", "image"),
]


def _spec(obs: str, n: int = 3):
    return state_spec(n_agents=n, obs_size=9) if obs == "state" else image_spec(n_agents=n)


@pytest.mark.parametrize("kind,base,obs", CASES)
def test_output_shape_and_agent_permutation(kind, base, obs):
    torch.manual_seed(0)
    spec = _spec(obs)
    enc = build_encoder(EncoderConfig(kind=kind, base=base, embed_dim=32, heads=2 if kind == "mat" else 1), spec)
    x = random_batch(spec, 5, k=0)["obs"][:, 0]  # [B, N, ...]
    z = enc(x)
    assert z.shape == (5, 3, 32) and z.dtype == torch.float32
    # Shared weights, no agent index inside the encoder: permuting agents permutes the embeddings.
    perm = torch.tensor([2, 0, 1])
    torch.testing.assert_close(enc(x[:, perm]), z[:, perm], rtol=1e-5, atol=1e-5)
    # The weights do not depend on N: the same encoder takes a team of 5.
    x5 = random_batch(_spec(obs, n=5), 2, k=0)["obs"][:, 0]
    assert enc(x5).shape == (2, 5, 32)
    z.sum().backward()
    assert all(p.grad is not None for p in enc.parameters())


def test_per_agent_encoders_do_not_mix_agents_but_mat_does():
    torch.manual_seed(0)
    spec = state_spec(n_agents=3, obs_size=9)
    x = torch.randn(4, 3, 9)
    y = x.clone()
    y[:, 2] += 1.0  # change agent 2 only
    mlp = build_encoder(EncoderConfig(kind="mlp"), spec)
    mat = build_encoder(EncoderConfig(kind="mat"), spec)
    with torch.no_grad():  # the reference init (gain 0.01 attention) mixes agents at rounding level: test the wiring
        for p in [*mlp.parameters(), *mat.parameters()]:
            p.normal_(0.0, 0.3)
    torch.testing.assert_close(mlp(x)[:, :2], mlp(y)[:, :2])
    assert not torch.allclose(mat(x)[:, :2], mat(y)[:, :2])


def test_cnn_takes_uint8_on_the_0_255_scale():
    spec = image_spec(n_agents=2)
    enc = build_encoder(EncoderConfig(kind="cnn"), spec)
    x = torch.randint(0, 256, (3, 2, 48, 64, 4), dtype=torch.uint8)
    torch.testing.assert_close(enc(x), enc(x.float()))


def test_bad_configs_and_inputs_are_named():
    state, image = state_spec(), image_spec()
    with pytest.raises(UserError, match="'cnn' needs image"):
        build_encoder(EncoderConfig(kind="cnn"), state)
    with pytest.raises(UserError, match="'mlp' needs state"):
        build_encoder(EncoderConfig(kind="mlp"), image)
    with pytest.raises(UserError, match="heads"):
        build_encoder(EncoderConfig(kind="mat", embed_dim=30, heads=4), state)
    with pytest.raises(UserError, match="too small"):
        build_encoder(EncoderConfig(kind="cnn"), image_spec(hw=(20, 20)))
    enc = build_encoder(EncoderConfig(kind="mlp"), state)
    with pytest.raises(ValueError, match=r"obs \[B, N, 9\]"):
        enc(torch.zeros(2, 6, 8))


def test_describe_is_json_and_fit_check_names_the_field():
    spec = state_spec(obs_size=9)
    enc = build_encoder(EncoderConfig(kind="mat"), spec)
    desc = json.loads(json.dumps(enc.describe()))
    check_encoder_fits(desc, spec, "run/encoder.json")
    check_encoder_fits(desc, state_spec(n_agents=2, obs_size=9), "run/encoder.json")  # N may differ
    with pytest.raises(UserError, match="obs_shape"):
        check_encoder_fits(desc, state_spec(obs_size=10), "run/encoder.json")
    with pytest.raises(UserError, match="obs_kind"):
        check_encoder_fits(desc, image_spec(), "run/encoder.json")


@pytest.mark.parametrize("kind,base,obs", [CASES[0], CASES[3]])
def test_checkpoint_round_trip(tmp_path, kind, base, obs):
    spec = _spec(obs)
    enc = build_encoder(EncoderConfig(kind=kind, base=base), spec)
    save_checkpoint(
        tmp_path,
        Checkpoint(
            step=3,
            modules={"encoder": enc},
            optimizers={},
            schedulers={},
            state={},
            module_meta={"encoder": enc.describe()},
        ),
    )
    loaded = load_encoder(tmp_path)
    assert loaded.cfg == enc.cfg and loaded.spec == spec
    x = random_batch(spec, 2, k=0)["obs"][:, 0]
    torch.testing.assert_close(loaded(x), enc(x))
    assert set(loaded.state_dict()) == set(enc.state_dict())


def test_load_encoder_errors(tmp_path):
    with pytest.raises(UserError, match="no checkpoint"):
        load_encoder(tmp_path)
    enc = build_encoder(EncoderConfig(), state_spec())
    save_checkpoint(tmp_path, Checkpoint(step=1, modules={"encoder": enc}, optimizers={}, schedulers={}, state={}))
    with pytest.raises(UserError, match="encoder.json"):
        load_encoder(tmp_path)


def test_sinusoidal_embedding_rows_differ():
    p = sinusoidal_embedding(6, 68)
    assert p.shape == (6, 68)
    assert np.linalg.matrix_rank(p.numpy()) == 6
    torch.testing.assert_close(p[0, 1::2], torch.ones(34))


# Safetensors keys are how encoders and policies are reused: these are the names checkpoints hold.
SAVED_KEYS = {
    "mlp": [
        "base.net.0.bias",
        "base.net.0.weight",
        "base.net.1.bias",
        "base.net.1.weight",
        "base.net.3.bias",
        "base.net.3.weight",
        "base.net.4.bias",
        "base.net.4.weight",
        "base.net.6.bias",
        "base.net.6.weight",
    ],
    "mat": [
        "base.0.bias",
        "base.0.weight",
        "base.1.bias",
        "base.1.weight",
        "blocks.0.attn.proj.bias",
        "blocks.0.attn.proj.weight",
        "blocks.0.attn.qkv.bias",
        "blocks.0.attn.qkv.weight",
        "blocks.0.ln1.bias",
        "blocks.0.ln1.weight",
        "blocks.0.ln2.bias",
        "blocks.0.ln2.weight",
        "blocks.0.mlp.0.bias",
        "blocks.0.mlp.0.weight",
        "blocks.0.mlp.2.bias",
        "blocks.0.mlp.2.weight",
        "ln.bias",
        "ln.weight",
    ],
}


@pytest.mark.parametrize("kind", ["mlp", "mat"])
def test_parameter_names_are_those_of_saved_checkpoints(kind):
    assert sorted(build_encoder(EncoderConfig(kind=kind), state_spec()).state_dict()) == SAVED_KEYS[kind]


def test_both_attention_layouts_compute_the_same_function():
    """The encoders' (qkv / proj) and the MAT decoder's (MultiheadAttention names) parameters hold the same
    numbers in the same order, so one attention implementation serves both."""
    from ma2cl.pretrain.layers import Attention

    torch.manual_seed(0)
    enc_style, torch_style = Attention(8, 2, layout="qkv"), Attention(8, 2, layout="torch")
    torch_style.load_state_dict(
        {
            "in_proj_weight": enc_style.qkv.weight,
            "in_proj_bias": enc_style.qkv.bias,
            "out_proj.weight": enc_style.proj.weight,
            "out_proj.bias": enc_style.proj.bias,
        }
    )
    x = torch.randn(3, 5, 8)
    for causal in (False, True):
        torch.testing.assert_close(enc_style(x, causal=causal), torch_style(x, causal=causal))
    ref = torch.nn.MultiheadAttention(8, 2, batch_first=True)
    ref.load_state_dict(torch_style.state_dict())
    torch.testing.assert_close(enc_style(x), ref(x, x, x, need_weights=False)[0], rtol=1e-5, atol=1e-5)
