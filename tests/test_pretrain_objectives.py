"""Objectives: MA2CL against a hand computation, masking, gradients, EMA; MAJOR and CURL basics."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ma2cl.core.errors import UserError
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.objectives import MA2CLOptions, build_objective, get_objective, random_shift
from ma2cl.pretrain.synthetic import identifiable_batch, image_spec, random_batch, state_spec

torch.set_num_threads(1)


def _ma2cl(n=3, d=5, a=2, e=8, **cfg):
    spec = state_spec(n_agents=n, obs_size=d, act_size=a)
    enc = build_encoder(EncoderConfig(kind="mlp", embed_dim=e, hidden=8), spec)
    return spec, build_objective("ma2cl", MA2CLOptions(projector_hidden=16, **cfg), enc, spec)


@pytest.mark.parametrize("negatives", ["team", "batch"])
def test_ma2cl_loss_equals_hand_computation(negatives):
    torch.manual_seed(0)
    spec, obj = _ma2cl(negatives=negatives)
    b, n = 2, 3
    batch = random_batch(spec, b, k=1)
    batch["mask_index"] = torch.tensor([[1], [2]])
    loss, metrics = obj.loss(batch)

    # By hand, one sample and one agent at a time.
    obs, act = batch["obs"], batch["actions"]
    total, hits = 0.0, 0
    targets = [obj.target_projector(obj.target_encoder(obs[i : i + 1, 1]))[0] for i in range(b)]  # [N, E] each
    for i in range(b):
        m = int(batch["mask_index"][i, 0])
        o = obs[i, 1].clone()
        a_ = act[i, 1].clone()
        o[m], a_[m] = obs[i, 0, m], act[i, 0, m]  # 'previous' masking
        z_hat = obj.projector(obj.encoder(o[None]))[0]  # [N, E]
        tokens = torch.cat([z_hat, a_], dim=1) + obj.agent_embedding.table[:n]
        y_hat = obj.recon(tokens[None])[0, :, :8]
        q = y_hat[m]
        keys = targets[i] if negatives == "team" else torch.cat(targets)
        pos = m if negatives == "team" else i * n + m
        scores = torch.stack([q @ obj.similarity.W @ keys[j] for j in range(len(keys))])
        total += -(scores[pos] - torch.logsumexp(scores, 0))
        hits += int(scores.argmax() == pos)
    torch.testing.assert_close(loss, total / b, rtol=1e-5, atol=1e-5)
    assert float(metrics["acc"]) == hits / b


def test_only_masked_agents_contribute():
    torch.manual_seed(1)
    spec, obj = _ma2cl(n=4, masked_agents=2)
    y_hat = torch.randn(3, 4, 8, requires_grad=True)
    y = torch.randn(3, 4, 8)
    idx = torch.tensor([[0, 2], [1, 3], [3, 0]])
    loss, _ = obj.contrastive_loss(y_hat, y, idx)
    loss.backward()
    mask = torch.zeros(3, 4, dtype=torch.bool).scatter_(1, idx, True)
    assert (y_hat.grad[mask].abs().sum(-1) > 0).all()
    assert (y_hat.grad[~mask] == 0).all()


def test_gradients_reach_online_parts_and_never_targets():
    spec, obj = _ma2cl(agent_embedding="learned")
    loss, _ = obj.loss(random_batch(spec, 4, k=1))
    loss.backward()
    for part in (obj.encoder, obj.projector, obj.recon, obj.similarity, obj.agent_embedding):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in part.parameters()), part
    for part in (obj.target_encoder, obj.target_projector):
        assert all(not p.requires_grad and p.grad is None for p in part.parameters())


def test_ema_formula():
    spec, obj = _ma2cl(tau=0.25)
    with torch.no_grad():
        for p in list(obj.encoder.parameters()) + list(obj.projector.parameters()):
            p.add_(torch.randn_like(p))
    before = [p.clone() for p in list(obj.target_encoder.parameters()) + list(obj.target_projector.parameters())]
    online = list(obj.encoder.parameters()) + list(obj.projector.parameters())
    obj.ema_update()
    after = list(obj.target_encoder.parameters()) + list(obj.target_projector.parameters())
    assert len(after) == len(online)
    for t0, t1, o in zip(before, after, online):
        torch.testing.assert_close(t1, 0.75 * t0 + 0.25 * o)


@pytest.mark.parametrize("strategy", ["previous", "previous_noise", "noise", "zero"])
def test_mask_strategies_touch_only_masked_agents(strategy):
    torch.manual_seed(2)
    spec, obj = _ma2cl(n=4, masked_agents=2, mask_strategy=strategy, k=2)
    obs = torch.randn(6, 4, 5)
    prev = torch.randn(6, 4, 5)
    act, act_prev = torch.rand(6, 4, 2), torch.rand(6, 4, 2)
    idx = obj.sample_mask(6, torch.device("cpu"))
    assert idx.shape == (6, 2) and (idx[:, 0] != idx[:, 1]).all()
    mask = torch.zeros(6, 4, dtype=torch.bool).scatter_(1, idx, True)
    o_in, a_in = obj.masked_inputs(obs, prev, act, act_prev, idx)
    torch.testing.assert_close(o_in[~mask], obs[~mask])
    torch.testing.assert_close(a_in[~mask], act[~mask])
    expected = {"previous": prev[mask], "zero": torch.zeros_like(prev[mask])}
    if strategy in expected:
        torch.testing.assert_close(o_in[mask], expected[strategy])
    elif strategy == "previous_noise":
        assert not torch.allclose(o_in[mask], prev[mask])
        assert (o_in[mask] - prev[mask]).std() == pytest.approx(1.0, rel=0.5)
    else:
        assert not torch.allclose(o_in[mask], obs[mask])


def test_mask_sampler_is_uniform_over_agents():
    torch.manual_seed(3)
    _, obj = _ma2cl(n=4)
    counts = torch.bincount(obj.sample_mask(40000, torch.device("cpu")).reshape(-1), minlength=4).float()
    assert (counts / counts.sum() - 0.25).abs().max() < 0.01


def test_window_batch_shape_is_checked_and_options_validated():
    spec, obj = _ma2cl()
    with pytest.raises(ValueError, match="batch\\['obs'\\]"):
        obj.loss({"obs": torch.zeros(2, 1, 3, 5), "actions": torch.zeros(2, 1, 3, 2)})  # needs k+1 = 2 steps
    with pytest.raises(UserError, match="--loss.masked-agents 4"):
        _ma2cl(n=3, masked_agents=4)
    with pytest.raises(UserError, match="--loss.recon-heads 4"):
        _ma2cl(e=8, a=2, recon_heads=4)  # 10 % 4 != 0
    with pytest.raises(UserError, match="--objective"):
        build_objective("simclr", None, build_encoder(EncoderConfig(), spec), spec)
    with pytest.raises(UserError, match="MAJOROptions"):  # another objective's options
        build_objective("major", MA2CLOptions(), build_encoder(EncoderConfig(), spec), spec)


def _train(obj, spec, steps, batch, lr=1e-3, seed=0):
    torch.manual_seed(seed)
    opt = torch.optim.AdamW([p for p in obj.parameters() if p.requires_grad], lr=lr)
    rng = np.random.default_rng(seed)
    accs = []
    for _ in range(steps):
        loss, m = obj.loss(identifiable_batch(spec, batch, k=obj.window_k, rng=rng))
        opt.zero_grad()
        loss.backward()
        opt.step()
        obj.ema_update()
        accs.append(float(m["acc"]))
    return accs


@pytest.mark.parametrize("kind", ["mlp", "mat"])
def test_ma2cl_retrieval_goes_from_chance_to_above_09(kind):
    torch.manual_seed(0)
    spec = state_spec(n_agents=4, obs_size=9, act_size=2)
    enc = build_encoder(EncoderConfig(kind=kind, embed_dim=32), spec)
    obj = build_objective("ma2cl", None, enc, spec)
    accs = _train(obj, spec, steps=150, batch=64)
    assert np.mean(accs[:3]) < 0.5  # chance = 1/4
    assert np.mean(accs[-10:]) > 0.9


@pytest.mark.parametrize("name", ["major", "curl"])
def test_baselines_learn_and_only_online_parts_get_gradients(name):
    torch.manual_seed(0)
    spec = state_spec(n_agents=4, obs_size=9, act_size=2)
    enc = build_encoder(EncoderConfig(kind="mlp", embed_dim=32), spec)
    obj = build_objective(name, None, enc, spec)
    loss, m = obj.loss(identifiable_batch(spec, 8, k=obj.window_k))
    loss.backward()
    assert all(p.grad is not None for p in obj.encoder.parameters())
    assert all(p.grad is None for p in obj.target_encoder.parameters())
    for key in ("loss", "acc", "online_std", "target_std"):
        assert math.isfinite(float(m[key]))
    obj.zero_grad()
    losses = []
    opt = torch.optim.AdamW([p for p in obj.parameters() if p.requires_grad], lr=1e-3)
    rng = np.random.default_rng(0)
    for _ in range(60):
        loss, _ = obj.loss(identifiable_batch(spec, 32, k=obj.window_k, rng=rng))
        opt.zero_grad()
        loss.backward()
        opt.step()
        obj.ema_update()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-10:]) < np.mean(losses[:5])


@pytest.mark.parametrize("name", ["ma2cl", "major", "curl"])
def test_image_objectives_run_on_uint8_windows(name):
    torch.manual_seed(0)
    spec = image_spec(n_agents=3, hw=(48, 64), channels=4)
    enc = build_encoder(EncoderConfig(kind="cnn", embed_dim=16), spec)
    small = {"ma2cl": {"projector_hidden": 32, "mask_strategy": "previous_noise"}, "major": {"projector_hidden": 32}}
    obj = build_objective(name, get_objective(name).options(**small.get(name, {})), enc, spec)
    loss, m = obj.loss(random_batch(spec, 4, k=obj.window_k))
    loss.backward()
    assert math.isfinite(float(loss.detach())) and all(p.grad is not None for p in obj.encoder.parameters())


def test_random_shift_translates_and_keeps_dtype():
    img = torch.arange(2 * 6 * 7 * 1, dtype=torch.uint8).view(2, 6, 7, 1)
    torch.testing.assert_close(random_shift(img, 0), img)
    torch.manual_seed(0)
    out = random_shift(img, 2)
    assert out.dtype == torch.uint8 and out.shape == img.shape
    for i in range(2):  # each output is a clamped translate of its input
        found = False
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                r = (torch.arange(6) + dy).clamp(0, 5)
                c = (torch.arange(7) + dx).clamp(0, 6)
                found |= torch.equal(out[i], img[i][r][:, c])
        assert found


def test_state_module_holds_everything_but_the_online_encoder():
    spec, obj = _ma2cl()
    keys = set(obj.state_module().state_dict())
    assert not any(k.startswith("encoder.") for k in keys)
    assert any(k.startswith("target_encoder.") for k in keys) and "similarity.W" in keys
    assert len(keys) + len(obj.encoder.state_dict()) == len(obj.state_dict())
