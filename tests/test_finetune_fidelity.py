"""Fine-tuning against the reference implementations (per-dimension PPO ratio, ValueNorm per minibatch, clipped
actions for the auxiliary loss, preset learning rates) and no silent failure (non-finite values, inputs checked
before the run directory exists, resume below the finished steps, the closing message)."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_runs import TINY_FINETUNE

from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.errors import UserError
from ma2cl.core.runs import Checkpoint, read_metrics, save_checkpoint
from ma2cl.finetune.buffer import RolloutBuffer
from ma2cl.finetune.ppo import ValueNorm, entropy_mean, policy_loss, value_loss
from ma2cl.finetune.train import FinetuneConfig, Learner, finetune, resolve
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.synthetic import state_spec

torch.set_num_threads(1)

CHEETAH = EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=8)


def tiny(out: Path, env: EnvConfig = CHEETAH, **kw) -> FinetuneConfig:
    """2 updates of 2 envs x 8 steps, episodes of 8 steps, small networks."""
    return FinetuneConfig(**{**TINY_FINETUNE, "env": env, "out": out, **kw})


# ----------------------------------------------------------------------------- A1: the PPO ratio


def _hand_batch():
    """B=2 rows, N=2 agents, A=3 dimensions; agent 1 has 2 real dimensions; row 1 agent 0 is inactive."""
    old = torch.log(torch.tensor([[[0.5, 0.2, 0.1], [0.4, 0.3, 0.0]], [[0.1, 0.6, 0.2], [0.2, 0.2, 0.0]]]))
    new = torch.log(torch.tensor([[[0.6, 0.19, 0.1], [0.5, 0.3, 0.0]], [[0.3, 0.3, 0.2], [0.21, 0.1, 0.0]]]))
    dims = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    old, new = old.nan_to_num(neginf=0.0) * dims, new.nan_to_num(neginf=0.0) * dims  # 0 at padded entries
    adv = torch.tensor([[1.5, -2.0], [0.7, 1.0]])
    active = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
    return new, old, adv, active, dims


def test_per_dimension_loss_and_clip_fraction_equal_the_plain_formula():
    new, old, adv, active, dims = _hand_batch()
    eps = 0.1
    loss, info = policy_loss(new, old, adv, active, eps, ratio="per-dim", dims=dims)
    total, clipped, entries, agents = 0.0, 0, 0, 0
    for b in range(2):
        for n in range(2):
            if not active[b, n]:
                continue
            agents += 1
            for a in range(3):
                if not dims[n, a]:
                    continue
                r = math.exp(float(new[b, n, a] - old[b, n, a]))
                A = float(adv[b, n])
                total += min(r * A, min(max(r, 1 - eps), 1 + eps) * A)
                clipped += abs(r - 1) > eps
                entries += 1
    assert float(loss) == pytest.approx(-total / agents, rel=1e-6)
    assert info["clip_frac"] == pytest.approx(clipped / entries)
    # the joint ratio: one per agent from the summed log-probabilities, a different loss on the same batch
    joint, joint_info = policy_loss(new, old, adv, active, eps, ratio="joint", dims=dims)
    r = torch.exp(new.sum(-1) - old.sum(-1))
    expected = torch.min(r * adv, r.clamp(1 - eps, 1 + eps) * adv)
    assert float(joint) == pytest.approx(-float((expected * active).sum() / active.sum()), rel=1e-6)
    assert joint_info["clip_frac"] == pytest.approx(float((((r - 1).abs() > eps) * active).sum() / active.sum()))
    assert float(joint) != pytest.approx(float(loss))


def test_entropy_is_summed_over_dimensions_jointly_and_averaged_per_dimension():
    ent = torch.tensor([[[1.0, 2.0, 3.0], [4.0, 6.0, 0.0]], [[9.0, 9.0, 9.0], [1.0, 1.0, 0.0]]])
    _, _, _, active, dims = _hand_batch()
    assert float(entropy_mean(ent, active, "joint", dims)) == pytest.approx((6 + 10 + 2) / 3)
    assert float(entropy_mean(ent, active, "per-dim", dims)) == pytest.approx((2 + 5 + 1) / 3)
    # discrete log-probabilities and entropies ([B, N]) are one dimension: both modes agree
    lp, adv = torch.randn(4, 3), torch.randn(4, 3)
    ones = torch.ones(4, 3)
    a, _ = policy_loss(lp, lp.flip(0), adv, ones, 0.2, ratio="joint")
    b, _ = policy_loss(lp, lp.flip(0), adv, ones, 0.2, ratio="per-dim", dims=torch.ones(3, 1))
    torch.testing.assert_close(a, b)


def test_mat_presets_take_the_per_dimension_ratio_and_mappo_keeps_the_joint_one():
    for preset in ("default", "maqc", "mamujoco", "auto"):
        cfg = FinetuneConfig(env=CHEETAH, preset=preset)
        assert resolve(dataclasses.replace(cfg, algo="mat")).ratio == "per-dim", preset
        assert resolve(dataclasses.replace(cfg, algo="mappo")).ratio == "joint", preset
        assert resolve(dataclasses.replace(cfg, algo="mat", ratio="joint")).ratio == "joint"
        assert resolve(cfg).value_norm_update == "minibatch"
    with pytest.raises(UserError, match="--ratio sum: expected one of per-dim, joint"):
        resolve(FinetuneConfig(env=CHEETAH, ratio="sum"))  # type: ignore[arg-type]


def _rollout(learner: Learner, spec, steps: int = 4, n_envs: int = 2, action_scale: float = 1.0) -> RolloutBuffer:
    """A rollout of the learner's policy on random observations (actions scaled after sampling)."""
    buf = RolloutBuffer(spec, steps=steps, n_envs=n_envs)
    buf.obs.copy_(torch.randn(buf.obs.shape))
    buf.global_state.copy_(torch.randn(buf.global_state.shape))
    buf.rewards.copy_(torch.randn(buf.rewards.shape) * 5 + 3)
    with torch.no_grad():
        for t in range(steps):
            actions, _, buf.values[t] = learner.policy.act(buf.obs[t], buf.global_state[t])
            buf.actions[t] = actions * action_scale
            buf.log_prob[t], _, _ = learner.policy.evaluate_actions(buf.obs[t], buf.global_state[t], buf.actions[t])
        buf.values[steps] = learner.policy.values(buf.obs[steps], buf.global_state[steps])
    buf.compute_returns(learner.raw_values(buf.values), 0.99, 0.95)
    return buf


def _learner(algo: str = "mat", **kw) -> tuple[Learner, object]:
    torch.manual_seed(0)
    spec = state_spec(n_agents=2, obs_size=6, act_size=3, global_state_size=5)
    cfg = resolve(
        FinetuneConfig(
            env=CHEETAH,
            algo=algo,
            preset="default",
            envs=2,
            rollout=4,
            epochs=2,
            minibatches=2,
            hidden=16,
            embed_dim=16,
            workers=0,
            aux_batch=4,
            **kw,
        )
    )
    return Learner(cfg, spec), spec


@pytest.mark.parametrize("ratio", ["per-dim", "joint"])
def test_the_learner_uses_the_configured_ratio(ratio):
    learner, spec = _learner("mat", ratio=ratio)
    batch = _rollout(learner, spec).flat()
    batch["advantages"] = torch.randn(batch["advantages"].shape)
    with torch.no_grad():
        for p in learner.policy.actor_parameters():
            p.add_(torch.randn_like(p) * 0.05)  # a moved policy, so ratios leave 1
        log_prob, _, _ = learner.policy.evaluate_actions(batch["obs"], batch["global_state"], batch["actions"])
        _, metrics = learner.loss(batch, None, None)
    for mode in ("per-dim", "joint"):
        loss, _ = policy_loss(
            log_prob, batch["log_prob"], batch["advantages"], batch["active"], learner.cfg.clip, mode, learner.dims
        )
        assert (float(loss) == pytest.approx(metrics["policy_loss"], rel=1e-6)) == (mode == ratio), mode


# ----------------------------------------------------------------------------- A3: ValueNorm per minibatch


def _replayed_value_norm(data_returns: torch.Tensor, seed: int, epochs: int, minibatches: int) -> ValueNorm:
    """Each minibatch's returns fed in the update's order (its per-epoch permutations, from the same seed)."""
    torch.manual_seed(seed)
    vn = ValueNorm()
    rows = data_returns.shape[0]
    mb = rows // minibatches
    for _ in range(epochs):
        perm = torch.randperm(rows)
        for m in range(minibatches):
            vn.update(data_returns[perm[m * mb : (m + 1) * mb]])
    return vn


def test_value_norm_takes_each_minibatch_in_order_and_rollout_mode_once():
    learner, spec = _learner("mappo")
    buf = _rollout(learner, spec)
    torch.manual_seed(5)
    learner.update(buf)
    replay = _replayed_value_norm(buf.flat()["returns"], 5, epochs=2, minibatches=2)
    for k, v in replay.state_dict().items():
        torch.testing.assert_close(learner.value_norm.state_dict()[k], v, rtol=0, atol=0, msg=k)
    once, _ = _learner("mappo", value_norm_update="rollout")
    once.update(buf)
    whole = ValueNorm()
    whole.update(buf.flat()["returns"])
    for k, v in whole.state_dict().items():
        torch.testing.assert_close(once.value_norm.state_dict()[k], v, rtol=0, atol=0, msg=k)
    assert not torch.equal(once.value_norm.debiasing_term, learner.value_norm.debiasing_term)


def test_value_norm_is_updated_before_the_minibatch_value_loss():
    learner, spec = _learner("mappo")
    data = _rollout(learner, spec).flat()
    data["advantages"] = torch.randn(data["advantages"].shape)
    expected_vn = ValueNorm()
    expected_vn.load_state_dict(learner.value_norm.state_dict())
    expected_vn.update(data["returns"], data["active"])
    with torch.no_grad():
        _, _, values = learner.policy.evaluate_actions(data["obs"], data["global_state"], data["actions"])
    expected = value_loss(
        values,
        data["values"],
        data["returns"],
        data["active"],
        learner.cfg.value_clip,
        learner.cfg.huber_delta,
        expected_vn,
    )
    metrics = learner.minibatch_step(data, None, None, "test")
    assert metrics["value_loss"] == pytest.approx(float(expected), rel=1e-6)


# ----------------------------------------------------------------------------- A5: the auxiliary loss's actions


def test_the_auxiliary_loss_sees_the_clipped_actions(monkeypatch):
    learner, spec = _learner("mat", aux="ma2cl")
    buf = _rollout(learner, spec, action_scale=4.0)
    assert buf.actions.abs().max() > 1.5
    seen: list[torch.Tensor] = []
    real_loss = learner.objective.loss

    def recording_loss(window):
        seen.append(window["actions"])
        return real_loss(window)

    monkeypatch.setattr(learner.objective, "loss", recording_loss)
    learner.update(buf)
    assert seen and all(a.abs().max() <= 1.0 for a in seen)
    assert any((a.abs() == 1.0).any() for a in seen)  # clipped, not rescaled
    # the window is the buffer's actions clipped entry by entry, at the sampled positions
    starts = buf.window_starts(1)
    window = buf.sample_windows(1, 16, generator=torch.Generator().manual_seed(3), starts=starts)
    idx = torch.randint(len(starts), (16,), generator=torch.Generator().manual_seed(3)).numpy()
    t, e = starts[idx, 0], starts[idx, 1]
    raw = torch.stack([buf.actions[t - 1, e], buf.actions[t, e]], 1)
    torch.testing.assert_close(window["actions"], raw.clamp(-1, 1))


def test_a_separate_auxiliary_optimiser_steps_after_the_ppo_step_with_its_own_clipping():
    """--aux-optimizer separate (the MA2CL authors' code): the PPO step's gradient is the PPO loss's alone (joint:
    PPO + aux, clipped together), then the auxiliary loss takes its own Adam step (eps 1e-8) over the encoder
    and the objective's parameters, its gradient clipped on its own."""
    plain, spec = _learner("mat")
    separate, _ = _learner("mat", aux="ma2cl", aux_optimizer="separate")
    joint, _ = _learner("mat", aux="ma2cl")
    for other in (separate, joint):  # one initialisation (the same seed, the policy built first)
        for k, v in plain.policy.state_dict().items():
            assert torch.equal(other.policy.state_dict()[k], v), k
    buf = _rollout(plain, spec)
    data = buf.flat()
    data["advantages"] = torch.randn(data["advantages"].shape)
    starts = buf.window_starts(separate.objective.window_k)
    ppo_only = plain.minibatch_step(dict(data), None, None, "test")
    encoder_before = {k: v.clone() for k, v in separate.policy.encoder.state_dict().items()}
    m_sep = separate.minibatch_step(dict(data), buf, starts, "test")
    m_joint = joint.minibatch_step(dict(data), buf, starts, "test")
    assert m_sep["actor_grad_norm"] == pytest.approx(ppo_only["actor_grad_norm"], rel=1e-6)
    assert m_joint["actor_grad_norm"] != pytest.approx(ppo_only["actor_grad_norm"], rel=1e-3)
    assert "aux_grad_norm" in m_sep and "aux_grad_norm" not in m_joint and "aux_loss" in m_sep
    aux_opt = separate.optimizers["aux"]
    assert [g["eps"] for g in aux_opt.param_groups] == [1e-8, 1e-8] and "aux" not in joint.optimizers
    in_aux = {id(p) for g in aux_opt.param_groups for p in g["params"]}
    in_actor = {id(p) for g in separate.optimizers["actor"].param_groups for p in g["params"]}
    own = [p for p in separate.objective.parameters() if p.requires_grad and id(p) not in in_actor]
    assert own and {id(p) for p in own} <= in_aux  # the objective's own parameters: the aux optimiser only
    assert {id(p) for p in separate.policy.encoder.parameters()} <= in_aux & in_actor
    # the encoder moved by two steps: the PPO step (as the plain learner's) and then the auxiliary one
    moved = [k for k, v in separate.policy.encoder.state_dict().items() if not torch.equal(v, encoder_before[k])]
    after_ppo = plain.policy.encoder.state_dict()
    assert moved and any(not torch.equal(separate.policy.encoder.state_dict()[k], after_ppo[k]) for k in moved)


# ----------------------------------------------------------------------------- A6: preset learning rates


def test_mappo_mamujoco_preset_uses_the_reference_learning_rates():
    cfg = resolve(FinetuneConfig(env=CHEETAH, algo="mappo"))
    assert cfg.preset == "mamujoco" and (cfg.lr, cfg.critic_lr) == (5e-4, 5e-4)


# ----------------------------------------------------------------------------- B2: non-finite values


def _pretrained_with_nan(tmp_path: Path) -> Path:
    spec = make_env(CHEETAH).spec
    enc = build_encoder(EncoderConfig(kind="mat", embed_dim=16, hidden=16), spec)
    with torch.no_grad():
        next(iter(enc.parameters())).view(-1)[0] = float("nan")
    run = tmp_path / "pretrain"
    save_checkpoint(run, Checkpoint(1, {"encoder": enc}, {}, {}, {}, module_meta={"encoder": enc.describe()}))
    return run


def test_a_nan_in_the_pretrained_encoder_is_reported_at_load_time(tmp_path):
    pre = _pretrained_with_nan(tmp_path)
    with pytest.raises(UserError, match=r"--encoder .*encoder\.safetensors holds non-finite weights"):
        finetune(tiny(tmp_path / "run", algo="mat", encoder=pre))
    assert not (tmp_path / "run").exists()


def _good_last(run: Path) -> tuple[Path, bytes]:
    last = (run / "checkpoints" / "last").resolve()
    return last, (last / "policy.safetensors").read_bytes()


@pytest.mark.parametrize("fault", ["weights", "gradients"])
def test_a_non_finite_update_fails_fast_and_keeps_the_good_checkpoint(tmp_path, monkeypatch, fault):
    import ma2cl.finetune.train as train

    real_update, calls = train.Learner.update, []

    def faulty_update(self, buf):
        calls.append(1)
        if len(calls) == 2:
            param = self.policy.actor_parameters()[-1]
            if fault == "weights":
                with torch.no_grad():
                    param.fill_(float("nan"))
            else:
                param.register_hook(lambda g: g * float("nan"))
        return real_update(self, buf)

    monkeypatch.setattr(train.Learner, "update", faulty_update)
    run = tmp_path / "run"
    with pytest.raises(UserError) as err:
        finetune(tiny(run, algo="mappo", checkpoint_every=16))
    msg = str(err.value)
    assert "update 2 (env steps 16-32)" in msg and "--lr" in msg and "--critic-lr" in msg
    assert ("the loss is nan" if fault == "weights" else "gradient norm is non-finite") in msg
    last, _ = _good_last(run)
    assert last.name == "000000016" and f"{last} is unchanged" in msg
    assert [r["step"] for r in read_metrics(run) if "train/policy_loss" in r] == [16]


def test_a_checkpoint_is_never_written_from_non_finite_weights(tmp_path):
    from ma2cl.finetune.train import FinetuneJob

    job = FinetuneJob(resolve(tiny(tmp_path / "run")))
    try:
        job.checkpoint()
        last, good = _good_last(job.run.path)
        with torch.no_grad():
            next(iter(job.policy.parameters())).view(-1)[0] = float("inf")
        with pytest.raises(UserError, match=f"non-finite weights .*not checkpointed.*{last} is unchanged"):
            job.checkpoint()
    finally:
        job.close()
    assert _good_last(job.run.path) == (last, good)


def test_non_finite_rewards_are_blamed_on_the_environment(tmp_path, monkeypatch):
    from ma2cl.collect.vec import VecTeamEnv

    real_step = VecTeamEnv.step

    def nan_step(self, actions):
        b = real_step(self, actions)
        b.reward[1] = float("nan")
        return b

    monkeypatch.setattr(VecTeamEnv, "step", nan_step)
    with pytest.raises(UserError, match=r"environment\(s\) \[1\] returned a non-finite reward at rollout step 0"):
        finetune(tiny(tmp_path / "run"))


@pytest.mark.parametrize(
    "flag,value", [("lr", float("nan")), ("critic_lr", float("inf")), ("clip", 0.0), ("entropy", float("nan"))]
)
def test_non_finite_or_out_of_range_numbers_are_refused_naming_the_flag(tmp_path, flag, value):
    with pytest.raises(UserError, match=f"--{flag.replace('_', '-')} {value}: expected a finite number"):
        finetune(tiny(tmp_path / "run", **{flag: value}))
    assert not (tmp_path / "run").exists()


# ----------------------------------------------------------------------------- B5, B7, B8: the job


@pytest.mark.parametrize("case", ["unknown env", "env option", "encoder kind", "missing encoder"])
def test_a_failing_command_leaves_no_run_directory_and_the_corrected_one_runs(tmp_path, case):
    spec = make_env(CHEETAH).spec
    enc = build_encoder(EncoderConfig(kind="mlp", embed_dim=16, hidden=16), spec)
    save_checkpoint(
        tmp_path / "mlp", Checkpoint(1, {"encoder": enc}, {}, {}, {}, module_meta={"encoder": enc.describe()})
    )
    bad = {
        "unknown env": dict(env=EnvConfig(env="mamujoco/NoSuchRobot-2x3")),
        "env option": dict(env=EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=-1)),
        "encoder kind": dict(algo="mat", encoder=tmp_path / "mlp"),
        "missing encoder": dict(encoder=tmp_path / "nothing"),
    }[case]
    run = tmp_path / "run"
    with pytest.raises(UserError):
        finetune(tiny(run, **bad))
    assert not run.exists()
    assert (finetune(tiny(run, steps=16)) / "checkpoints" / "last").exists()


def test_resume_below_the_finished_steps_says_so_and_changes_nothing(tmp_path, capsys):
    run = finetune(tiny(tmp_path / "run"))
    saved = (run / "config.json").read_text()
    with pytest.raises(
        UserError,
        match=r"--steps 16: the run in --out .* has already trained 32 steps; pass "
        r"--steps 32 or more",
    ):
        finetune(tiny(run, resume=True, steps=16))
    assert (run / "config.json").read_text() == saved
    capsys.readouterr()
    finetune(tiny(run, resume=True, steps=32))
    assert "already holds 32 steps (--steps 32); nothing to train" in capsys.readouterr().out
    assert [r["step"] for r in read_metrics(run) if "train/policy_loss" in r] == [16, 32]


def test_a_run_saved_before_the_ratio_options_resumes_with_its_old_behaviour(tmp_path):
    run = finetune(tiny(tmp_path / "run", algo="mat", steps=16, ratio="joint", value_norm_update="rollout"))
    cfg_file = run / "config.json"
    old = {k: v for k, v in json.loads(cfg_file.read_text()).items() if k not in ("ratio", "value_norm_update")}
    cfg_file.write_text(json.dumps(old))
    finetune(tiny(run, algo="mat", steps=32, resume=True))
    resumed = json.loads(cfg_file.read_text())
    assert (resumed["ratio"], resumed["value_norm_update"]) == ("joint", "rollout")


def test_the_job_ends_by_saying_where_its_output_went(tmp_path, capsys):
    run = finetune(tiny(tmp_path / "run", steps=16))
    out = capsys.readouterr().out.strip().splitlines()[-1]
    assert out.startswith("finetune: 16 steps of mappo on mamujoco/HalfCheetah-2x3, eval mean return ")
    assert f"policy in {run / 'checkpoints' / 'last'}, metrics in {run / 'metrics.jsonl'}" in out
    assert np.isfinite(float(out.split("eval mean return ")[1].split(";")[0]))
