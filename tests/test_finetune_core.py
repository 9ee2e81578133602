"""PPO core, policies and encoder reuse of the fine-tuning stage, against hand computations."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from ma2cl.collect.registry import EnvConfig
from ma2cl.core.errors import UserError
from ma2cl.core.runs import Checkpoint, save_checkpoint
from ma2cl.finetune import algorithms
from ma2cl.finetune.algorithms import ALGORITHMS, Algorithm, get_algorithm
from ma2cl.finetune.buffer import RolloutBuffer
from ma2cl.finetune.policy import POLICY_MEMBERS, build_policy, describe_policy
from ma2cl.finetune.ppo import ValueNorm, gae, normalize_advantages, policy_loss, value_loss
from ma2cl.finetune.train import FinetuneConfig, Learner, resolve
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.synthetic import image_spec, state_spec

torch.set_num_threads(1)


def _gae_1d(rewards, values, final=None, term=None, trunc=None, gamma=0.9, lam=0.8):
    T = len(rewards)
    r = np.asarray(rewards, np.float32).reshape(T, 1, 1)
    v = np.asarray(values, np.float32).reshape(T + 1, 1, 1)
    f = np.zeros((T, 1, 1), np.float32) if final is None else np.asarray(final, np.float32).reshape(T, 1, 1)
    te = np.zeros((T, 1), bool) if term is None else np.asarray(term, bool).reshape(T, 1)
    tr = np.zeros((T, 1), bool) if trunc is None else np.asarray(trunc, bool).reshape(T, 1)
    adv, ret = gae(r, v, f, te, tr, gamma, lam)
    return adv.ravel(), ret.ravel()


def test_gae_matches_hand_computation():
    # delta2 = 3 + .9*.2 - .3 = 2.88; delta1 = 2 + .9*.3 - .4 = 1.87; delta0 = 1 + .9*.4 - .5 = .86
    adv, ret = _gae_1d([1, 2, 3], [0.5, 0.4, 0.3, 0.2])
    a2 = 2.88
    a1 = 1.87 + 0.72 * a2
    a0 = 0.86 + 0.72 * a1
    np.testing.assert_allclose(adv, [a0, a1, a2], rtol=1e-6)
    np.testing.assert_allclose(ret, adv + [0.5, 0.4, 0.3], rtol=1e-6)


def test_gae_bootstraps_on_truncation_not_on_termination():
    # truncated after t=1: V(final) = 1.0 replaces values[2] (which belongs to the next episode)
    adv, _ = _gae_1d([1, 2, 3], [0.5, 0.4, 0.3, 0.2], final=[0, 1.0, 0], trunc=[0, 1, 0])
    np.testing.assert_allclose(adv, [0.86 + 0.72 * 2.5, 2.5, 2.88], rtol=1e-6)
    # terminated after t=1: no bootstrap at all
    adv, _ = _gae_1d([1, 2, 3], [0.5, 0.4, 0.3, 0.2], final=[0, 1.0, 0], term=[0, 1, 0])
    np.testing.assert_allclose(adv, [0.86 + 0.72 * 1.6, 1.6, 2.88], rtol=1e-6)
    # both flags set: termination wins
    adv2, _ = _gae_1d([1, 2, 3], [0.5, 0.4, 0.3, 0.2], final=[0, 1.0, 0], term=[0, 1, 0], trunc=[0, 1, 0])
    np.testing.assert_allclose(adv2, adv)


def test_value_norm_hand_computation_and_roundtrip():
    vn = ValueNorm(beta=0.5)
    vn.update(torch.tensor([1.0, 3.0]))
    mean, var = vn.mean_var()
    assert float(mean) == pytest.approx(2.0) and float(var) == pytest.approx(1.0)
    assert float(vn.normalize(torch.tensor(4.0))) == pytest.approx(2.0)
    vn.update(torch.tensor([0.0, 0.0, 7.0]), mask=torch.tensor([1.0, 1.0, 0.0]))  # masked entry ignored
    mean, var = vn.mean_var()
    assert float(mean) == pytest.approx(0.5 / 0.75)
    assert float(var) == pytest.approx(1.25 / 0.75 - (0.5 / 0.75) ** 2)
    x = torch.randn(10)
    torch.testing.assert_close(vn.denormalize(vn.normalize(x)), x)
    # the statistics are buffers: a checkpoint restores them
    vn2 = ValueNorm(beta=0.5)
    vn2.load_state_dict(vn.state_dict())
    torch.testing.assert_close(vn2.normalize(x), vn.normalize(x))


def test_policy_loss_hand_computation():
    old = torch.zeros(1, 2)
    logp = torch.log(torch.tensor([[1.5, 0.5]]))
    adv = torch.tensor([[1.0, -1.0]])
    # min(r A, clip(r) A) = [min(1.5, 1.2), min(-0.5, -0.8)] = [1.2, -0.8]
    loss, info = policy_loss(logp, old, adv, torch.ones(1, 2), clip=0.2)
    assert float(loss) == pytest.approx(-0.2)
    assert info["clip_frac"] == pytest.approx(1.0)
    loss, _ = policy_loss(logp, old, adv, torch.tensor([[1.0, 0.0]]), clip=0.2)  # inactive agent ignored
    assert float(loss) == pytest.approx(-1.2)


def test_value_loss_hand_computation():
    values, old, ret = torch.tensor([[0.0, 5.0]]), torch.zeros(1, 2), torch.tensor([[3.0, 20.0]])
    # clipped = [0, 1]; errors: original [3, 15], clipped [3, 19]; Huber(10): 4.5, 100, 140 -> max [4.5, 140]
    loss = value_loss(values, old, ret, torch.ones(1, 2), clip=1.0, huber_delta=10.0, value_norm=None)
    assert float(loss) == pytest.approx((4.5 + 140.0) / 2)
    loss = value_loss(values, old, ret, torch.tensor([[1.0, 0.0]]), clip=1.0, huber_delta=10.0, value_norm=None)
    assert float(loss) == pytest.approx(4.5)
    # with a ValueNorm the returns are normalised before comparing
    vn = ValueNorm(beta=0.5)
    vn.update(torch.tensor([1.0, 3.0]))  # mean 2, std 1
    loss = value_loss(
        torch.zeros(1, 1),
        torch.zeros(1, 1),
        torch.tensor([[4.0]]),
        torch.ones(1, 1),
        clip=10.0,
        huber_delta=10.0,
        value_norm=vn,
    )
    assert float(loss) == pytest.approx(0.5 * 2.0**2)


def test_advantage_normalisation_over_active_entries():
    adv = torch.tensor([[1.0, 3.0, 100.0]])
    out = normalize_advantages(adv, torch.tensor([[1.0, 1.0, 0.0]]), eps=0.0)
    torch.testing.assert_close(out, torch.tensor([[-1.0, 1.0, 0.0]]))


def _cfg(algo: str, **kw) -> FinetuneConfig:
    return resolve(FinetuneConfig(env=EnvConfig(env="mamujoco/HalfCheetah-2x3"), algo=algo, **kw))


def _padded_spec(kind: str = "continuous"):
    spec = state_spec(n_agents=3, obs_size=7, act_size=3, global_state_size=5)
    if kind == "discrete":
        return dataclasses.replace(spec, act_kind="discrete", act_size=4, act_valid_size=(4, 4, 4))
    return dataclasses.replace(spec, act_valid_size=(3, 1, 2))


@pytest.mark.parametrize("kind", ["continuous", "discrete"])
def test_mat_teacher_forced_log_probs_equal_autoregressive_sampler(kind):
    torch.manual_seed(0)
    spec = _padded_spec(kind)
    # --init ours: the reference's gain-0.01 attention leaves agent 2 almost independent of agent 0 at init
    policy = build_policy(_cfg("mat", blocks=2, heads=2, init="ours"), spec)
    obs = torch.randn(6, 3, 7)
    actions, log_prob, values = policy.act(obs, torch.zeros(6, 5))
    lp2, ent, values2 = policy.evaluate_actions(obs, torch.zeros(6, 5), actions)
    torch.testing.assert_close(lp2, log_prob, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(values2, values)
    per_agent = (6, 3) if kind == "discrete" else (6, 3, 3)  # continuous: per action dimension
    assert log_prob.shape == ent.shape == per_agent and torch.isfinite(ent).all()
    # the decoder really is autoregressive: agent 2's distribution changes with agent 0's action
    other = actions.clone()
    other[:, 0] = (other[:, 0] + 1) % 4 if kind == "discrete" else other[:, 0] + 1.0
    lp3, _, _ = policy.evaluate_actions(obs, torch.zeros(6, 5), other)
    assert not torch.allclose(lp3[:, 2], lp2[:, 2])
    # ...and is causal: changing the last agent's action leaves the earlier agents' log-probs alone
    last = actions.clone()
    last[:, 2] = (last[:, 2] + 1) % 4 if kind == "discrete" else last[:, 2] + 1.0
    lp4, _, _ = policy.evaluate_actions(obs, torch.zeros(6, 5), last)
    torch.testing.assert_close(lp4[:, :2], lp2[:, :2])


def test_padded_action_entries_do_not_count():
    torch.manual_seed(0)
    spec = _padded_spec()
    policy = build_policy(_cfg("mappo", init_std=0.5), spec)
    obs = torch.randn(4, 3, 7)
    actions, log_prob, _ = policy.act(obs, torch.randn(4, 5))
    assert (actions[:, 1, 1:] == 0).all() and (actions[:, 2, 2:] == 0).all()
    junk = actions.clone()
    junk[:, 1, 1:] = 5.0  # agent 1 has one real action entry
    lp, ent, _ = policy.evaluate_actions(obs, torch.randn(4, 5), junk)
    torch.testing.assert_close(lp, log_prob)
    # entropy of a Gaussian per real entry: 0.5 + 0.5 log(2 pi) + log std; 0 at padded entries
    per = 0.5 + 0.5 * np.log(2 * np.pi) + np.log(0.5)
    real = torch.tensor([[1.0, 1, 1], [1, 0, 0], [1, 1, 0]])
    torch.testing.assert_close(ent[0], per * real)
    assert (lp[:, 1, 1:] == 0).all() and (lp[:, 2, 2:] == 0).all()


def _fill_rollout(learner: Learner, spec, steps: int, n_envs: int) -> RolloutBuffer:
    """A rollout of the learner's policy on random observations (a truncation in env 0)."""
    buf = RolloutBuffer(spec, steps=steps, n_envs=n_envs)
    buf.obs.copy_(torch.randn(buf.obs.shape))
    buf.global_state.copy_(torch.randn(buf.global_state.shape))
    buf.rewards.copy_(torch.randn(buf.rewards.shape))
    buf.truncated[1, 0] = True
    with torch.no_grad():
        for t in range(steps):
            buf.actions[t], buf.log_prob[t], buf.values[t] = learner.policy.act(buf.obs[t], buf.global_state[t])
        buf.values[steps] = learner.policy.values(buf.obs[steps], buf.global_state[steps])
    buf.compute_returns(learner.raw_values(buf.values), 0.99, 0.95)
    return buf


@pytest.mark.parametrize("name,act_kind", [(a.name, kind) for a in ALGORITHMS.values() for kind in a.action_kinds])
def test_every_registered_algorithm_builds_acts_evaluates_and_updates(name, act_kind):
    """The contract of the Policy protocol, for every entry of the registry and each action kind it supports."""
    torch.manual_seed(0)
    spec = _padded_spec(act_kind)
    cfg = resolve(
        FinetuneConfig(
            env=EnvConfig(env="mamujoco/HalfCheetah-2x3"),
            algo=name,
            preset="default",
            envs=2,
            rollout=4,
            epochs=1,
            minibatches=2,
            hidden=16,
            embed_dim=16,
            workers=0,
        )
    )
    learner = Learner(cfg, spec)
    policy = learner.policy
    assert all(hasattr(policy, m) for m in POLICY_MEMBERS) and describe_policy(policy)["algo"] == name
    assert policy.encoder.cfg.kind in get_algorithm(name).encoder_kinds
    buf = _fill_rollout(learner, spec, steps=4, n_envs=2)
    actions_shape = (2, 3) if act_kind == "discrete" else (2, 3, spec.act_size)
    assert buf.actions[0].shape == buf.log_prob[0].shape == actions_shape and buf.values[0].shape == (2, 3)
    # the training pass scores the rollout's actions as the rollout did, with the same values
    log_prob, entropy, values = policy.evaluate_actions(buf.obs[2], buf.global_state[2], buf.actions[2])
    torch.testing.assert_close(log_prob, buf.log_prob[2], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(values, buf.values[2], rtol=1e-5, atol=1e-5)
    assert entropy.shape == actions_shape and torch.isfinite(entropy).all()
    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    metrics = learner.update(buf)
    assert {"policy_loss", "value_loss", "entropy"} <= set(metrics) and all(np.isfinite(list(metrics.values())))
    moved = {id(p) for n, p in policy.named_parameters() if not torch.equal(p, before[n])}
    assert moved & {id(p) for p in policy.actor_parameters()}
    critic = {id(p) for p in policy.critic_parameters()}
    assert not critic or moved & critic


def test_fresh_encoder_kind_follows_the_observation_kind_not_the_env_id():
    """The config names a state-vector env; the spec (what the env gives) decides, whatever its id."""
    state, image = state_spec(n_agents=2, obs_size=7, act_size=2), image_spec(n_agents=2, act_size=2)
    assert not image.env_id.startswith("drones/")
    assert build_policy(_cfg("mappo"), image).encoder.cfg.kind == "cnn"
    assert build_policy(_cfg("mappo"), state).encoder.cfg.kind == "mlp"
    assert build_policy(_cfg("mat"), image).encoder.cfg.kind == "mat"
    assert build_policy(_cfg("mat"), state).encoder.cfg.kind == "mat"
    with pytest.raises(UserError, match="--encoder-kind: encoder kind 'mat' cannot be the encoder of --algo mappo"):
        build_policy(_cfg("mappo", encoder_kind="mat"), state)


def test_capabilities_of_an_entry_are_checked_before_building(monkeypatch):
    """A toy algorithm registered from the test: continuous actions only, mlp encoders only."""
    toy = Algorithm(
        name="toy",
        summary="MAPPO's policy, continuous actions only",
        build=algorithms.MAPPO.build,
        presets={"maqc": {"envs": 3}},
        encoder_kinds=("mlp",),
        default_encoder={"state": "mlp"},
        action_kinds=("continuous",),
        needs_global_state=True,
    )
    monkeypatch.setitem(ALGORITHMS, "toy", toy)
    cfg = _cfg("toy")
    assert cfg.preset == "default" and cfg.envs == 8  # auto: it has no mamujoco preset
    assert resolve(FinetuneConfig(env=EnvConfig(env="drones/flock"), algo="toy")).envs == 3
    with pytest.raises(UserError, match="--preset mamujoco: unknown for --algo toy; expected one of default, maqc"):
        _cfg("toy", preset="mamujoco")
    assert build_policy(cfg, _padded_spec()).algo == "mappo"
    with pytest.raises(UserError, match="--algo toy: .* discrete actions"):
        build_policy(cfg, _padded_spec("discrete"))
    with pytest.raises(UserError, match="--algo toy: needs a global state"):
        build_policy(cfg, dataclasses.replace(_padded_spec(), global_state_size=0))
    with pytest.raises(UserError, match="--algo toy: synthetic/rgb has image observations"):
        build_policy(cfg, image_spec(n_agents=3))
    with pytest.raises(UserError, match="kind 'cnn' cannot be the encoder of --algo toy .* use --algo mappo"):
        build_policy(dataclasses.replace(cfg, encoder_kind="cnn"), image_spec(n_agents=3))
    with pytest.raises(ValueError, match="default encoder kinds"):
        dataclasses.replace(toy, default_encoder={"state": "cnn"})
    monkeypatch.setitem(ALGORITHMS, "bad", dataclasses.replace(toy, name="bad", build=lambda *_: torch.nn.Linear(1, 1)))
    with pytest.raises(TypeError, match="algorithm 'bad': .* Linear, .*missing: act, actor_parameters, algo"):
        build_policy(_cfg("bad"), _padded_spec())
    with pytest.raises(UserError, match="--algo nope: unknown; expected one of mappo, mat, toy"):
        _cfg("nope")


def test_mappo_critic_uses_global_state_only():
    spec = _padded_spec()
    policy = build_policy(_cfg("mappo"), spec)
    gs = torch.randn(2, 5)
    v1 = policy.values(torch.randn(2, 3, 7), gs)
    v2 = policy.values(torch.randn(2, 3, 7), gs)
    torch.testing.assert_close(v1, v2)
    assert v1.shape == (2, 3)
    names = {n.split(".")[0] for n, _ in policy.named_parameters()}
    assert {"encoder", "action_head", "critic", "log_std"} <= names
    assert not {id(p) for p in policy.critic_parameters()} & {id(p) for p in policy.actor_parameters()}


def _save_pretrained(tmp_path: Path, enc_cfg: EncoderConfig, spec) -> tuple[Path, torch.nn.Module]:
    torch.manual_seed(123)
    enc = build_encoder(enc_cfg, spec)
    for p in enc.parameters():  # make them clearly not a fresh initialisation
        p.data.add_(0.1 * torch.randn_like(p))
    run = tmp_path / "pretrain"
    save_checkpoint(run, Checkpoint(10, {"encoder": enc}, {}, {}, {}, module_meta={"encoder": enc.describe()}))
    return run, enc


@pytest.mark.parametrize("algo,kind", [("mappo", "mlp"), ("mat", "mat")])
def test_loaded_encoder_outputs_equal_pretrained(tmp_path, algo, kind):
    spec = state_spec(n_agents=3, obs_size=7, act_size=2, global_state_size=5)
    run, enc = _save_pretrained(tmp_path, EncoderConfig(kind=kind, embed_dim=32, hidden=48), spec)
    cfg = dataclasses.replace(_cfg(algo), encoder=run)
    policy = build_policy(cfg, spec)
    obs = torch.randn(5, 3, 7)
    torch.testing.assert_close(policy.encoder(obs), enc(obs))
    assert policy.encoder.embed_dim == 32  # the architecture comes from the checkpoint
    assert set(policy.state_dict()) >= {"encoder." + k for k in enc.state_dict()}


def test_loaded_image_encoder_outputs_equal_pretrained(tmp_path):
    spec = image_spec(n_agents=2, act_size=3)
    run, enc = _save_pretrained(tmp_path, EncoderConfig(kind="cnn", embed_dim=16), spec)
    cfg = resolve(FinetuneConfig(env=EnvConfig(env="drones/leader_follower", obs="rgb"), algo="mappo", encoder=run))
    policy = build_policy(cfg, spec)
    obs = torch.randint(0, 256, (2, 2, 48, 64, 4), dtype=torch.uint8)
    torch.testing.assert_close(policy.encoder(obs), enc(obs))


def test_encoder_mismatch_is_a_user_error(tmp_path):
    state = state_spec(n_agents=3, obs_size=7, act_size=2, global_state_size=5)
    run, _ = _save_pretrained(tmp_path, EncoderConfig(kind="mlp"), state)
    with pytest.raises(UserError, match="kind 'mlp' cannot be the encoder of --algo mat"):  # wrong architecture
        build_policy(dataclasses.replace(_cfg("mat"), encoder=run), state)
    with pytest.raises(UserError, match="obs_shape"):  # wrong observation size
        build_policy(dataclasses.replace(_cfg("mappo"), encoder=run), dataclasses.replace(state, obs_shape=(9,)))
    with pytest.raises(UserError, match="obs_kind"):  # wrong observation type
        build_policy(dataclasses.replace(_cfg("mappo"), encoder=run), image_spec(n_agents=3))
    with pytest.raises(UserError, match="not found"):
        resolve(FinetuneConfig(env=EnvConfig(env="mamujoco/HalfCheetah-2x3"), encoder=tmp_path / "missing"))
    with pytest.raises(UserError, match="frozen"):
        resolve(FinetuneConfig(env=EnvConfig(env="mamujoco/HalfCheetah-2x3"), aux="ma2cl", encoder_mode="frozen"))


def test_presets_fill_only_unset_fields():
    cfg = resolve(FinetuneConfig(env=EnvConfig(env="mamujoco/HalfCheetah-2x3"), algo="mat", lr=1e-3))
    assert cfg.preset == "mamujoco" and cfg.lr == 1e-3  # explicit flag wins
    assert (cfg.envs, cfg.rollout, cfg.epochs, cfg.minibatches, cfg.clip, cfg.entropy) == (40, 100, 10, 40, 0.05, 0.001)
    cfg = resolve(FinetuneConfig(env=EnvConfig(env="drones/flock"), algo="mappo"))
    assert (cfg.preset, cfg.lr, cfg.critic_lr, cfg.epochs, cfg.minibatches, cfg.aux_batch, cfg.aux_tau) == (
        "maqc",
        5e-4,
        5e-3,
        5,
        4,
        512,
        0.01,
    )


def test_buffer_windows_never_cross_episodes():
    spec = state_spec(n_agents=2, obs_size=3, act_size=1)
    buf = RolloutBuffer(spec, steps=6, n_envs=2)
    buf.truncated[2, 0] = True  # env 0: episode ends after step 2 -> obs[3] starts a new one
    buf.terminated[0, 1] = True  # env 1: ends after step 0
    for t in range(7):
        buf.obs[t] = t
    starts = {tuple(x) for x in buf.window_starts(1).tolist()}
    assert (3, 0) not in starts and (1, 1) not in starts
    assert {(1, 0), (2, 0), (4, 0), (5, 0), (2, 1), (5, 1)} <= starts
    starts2 = {tuple(x) for x in buf.window_starts(2).tolist()}
    assert starts2 == {(2, 0), (5, 0), (3, 1), (4, 1), (5, 1)}
    batch = buf.sample_windows(1, 64)
    assert batch["obs"].shape == (64, 2, 2, 3) and batch["actions"].shape == (64, 2, 2, 1)
    assert (batch["obs"][:, 1] - batch["obs"][:, 0] == 1).all()  # consecutive steps
