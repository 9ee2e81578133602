"""End-to-end fine-tuning jobs with tiny budgets: every algorithm x encoder type x aux loss,
pretrained encoders, exact resume, evaluation, plots and trained runs as behaviour policies."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from tiny_runs import TINY_FINETUNE

from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.cli import main
from ma2cl.core.errors import UserError
from ma2cl.core.runs import Checkpoint, read_metrics, save_checkpoint
from ma2cl.finetune.algorithms import algorithm_names, get_algorithm
from ma2cl.finetune.policy import load_policy
from ma2cl.finetune.train import PRESET_FIELDS, FinetuneConfig, finetune
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder

torch.set_num_threads(1)


def tiny(env: EnvConfig, out: Path, **kw) -> FinetuneConfig:
    """A budget of 2 updates of 2 envs x 8 steps, episodes of 8 steps."""
    return FinetuneConfig(**{**TINY_FINETUNE, "env": env, "out": out, **kw})


def drones(obs: str) -> EnvConfig:
    return EnvConfig(env="drones/leader_follower", obs=obs, agents=2, episode_steps=8)


@pytest.mark.parametrize("aux", ["none", "ma2cl", "major"])
@pytest.mark.parametrize("obs", ["kin", "rgb"])
@pytest.mark.parametrize("algo", algorithm_names())
def test_every_algorithm_encoder_and_aux_runs_end_to_end(tmp_path, algo, obs, aux):
    run = finetune(tiny(drones(obs), tmp_path / "run", algo=algo, aux=aux))
    rows = read_metrics(run)
    train = [r for r in rows if "train/policy_loss" in r]
    assert [r["step"] for r in train] == [16, 32]
    assert all(np.isfinite(r["train/policy_loss"]) and np.isfinite(r["train/value_loss"]) for r in train)
    if aux != "none":
        assert all(np.isfinite(r["train/aux_loss"]) for r in train)
    assert any("eval/mean_return" in r for r in rows)
    enc = json.loads((run / "checkpoints" / "last" / "encoder.json").read_text())
    expected = {("mappo", "kin"): "mlp", ("mappo", "rgb"): "cnn", ("mat", "kin"): "mat", ("mat", "rgb"): "mat"}
    if (algo, obs) in expected:
        assert enc["config"]["kind"] == expected[(algo, obs)]
    assert enc["config"]["kind"] in get_algorithm(algo).encoder_kinds
    # the saved config is fully resolved (no preset placeholders left)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["preset"] == "maqc" and all(cfg[k] is not None for k in PRESET_FIELDS)


def _pretrained(tmp_path: Path, kind: str, env: EnvConfig) -> tuple[Path, torch.nn.Module]:
    spec = make_env(env).spec
    torch.manual_seed(7)
    enc = build_encoder(EncoderConfig(kind=kind, embed_dim=16, hidden=16), spec)
    run = tmp_path / f"pretrain-{kind}"
    save_checkpoint(run, Checkpoint(1, {"encoder": enc}, {}, {}, {}, module_meta={"encoder": enc.describe()}))
    return run, enc


def test_frozen_pretrained_encoder_stays_fixed_while_the_rest_trains(tmp_path, monkeypatch):
    import ma2cl.finetune.train as train

    initial: dict[str, torch.Tensor] = {}  # the run's own weights before its first update
    real_init = train.Learner.__init__

    def recording_init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        initial.update({k: v.detach().clone() for k, v in self.policy.state_dict().items()})

    monkeypatch.setattr(train.Learner, "__init__", recording_init)
    env = drones("kin")
    pre, enc = _pretrained(tmp_path, "mlp", env)
    run = finetune(tiny(env, tmp_path / "run", algo="mappo", encoder=pre, encoder_mode="frozen"))
    after = load_file(str(run / "checkpoints" / "last" / "encoder.safetensors"))
    for k, v in enc.state_dict().items():
        torch.testing.assert_close(after[k], v)
        torch.testing.assert_close(initial[f"encoder.{k}"], v)  # the pretrained weights were loaded
    policy = load_file(str(run / "checkpoints" / "last" / "policy.safetensors"))
    assert policy.keys() == initial.keys()
    for k in ("action_head.weight", "log_std"):
        assert not torch.allclose(policy[k], initial[k]), k
    assert any(not torch.allclose(policy[k], initial[k]) for k in policy if k.startswith("critic."))


def test_finetuned_encoder_moves_and_lr_scale_zero_keeps_it(tmp_path):
    env = drones("kin")
    pre, enc = _pretrained(tmp_path, "mat", env)
    run = finetune(tiny(env, tmp_path / "a", algo="mat", encoder=pre, aux="ma2cl"))
    after = load_file(str(run / "checkpoints" / "last" / "encoder.safetensors"))
    assert any(not torch.allclose(after[k], v) for k, v in enc.state_dict().items())
    run = finetune(tiny(env, tmp_path / "b", algo="mat", encoder=pre, encoder_lr_scale=0.0))
    after = load_file(str(run / "checkpoints" / "last" / "encoder.safetensors"))
    for k, v in enc.state_dict().items():
        torch.testing.assert_close(after[k], v)


def test_wrong_pretrained_encoder_fails_before_training(tmp_path):
    pre, _ = _pretrained(tmp_path, "cnn", drones("rgb"))
    with pytest.raises(UserError, match="obs_kind"):
        finetune(tiny(drones("kin"), tmp_path / "run", algo="mappo", encoder=pre))
    assert not (tmp_path / "run" / "checkpoints").exists()


def _weights(run: Path) -> dict[str, torch.Tensor]:
    last = run / "checkpoints" / "last"
    out = {f"policy.{k}": v for k, v in load_file(str(last / "policy.safetensors")).items()}
    out.update({f"vn.{k}": v for k, v in load_file(str(last / "value_norm.safetensors")).items()})
    for name in ("actor", "aux"):  # the auxiliary optimiser with --aux-optimizer separate
        if (last / "training_state" / f"optimizer_{name}.safetensors").is_file():
            optimizer = load_file(str(last / "training_state" / f"optimizer_{name}.safetensors"))
            out.update({f"opt_{name}.{k}": v for k, v in optimizer.items()})
    return out


@pytest.mark.parametrize(
    "algo,checkpoint_every,aux_optimizer",
    [("mappo", 32, "joint"), ("mat", 32, "joint"), ("mappo", 64, "joint"), ("mat", 32, "separate")],
)
def test_resume_after_a_crash_is_exact(tmp_path, monkeypatch, algo, checkpoint_every, aux_optimizer):
    """A run killed after its checkpoint at step 32 (or, checkpointing every 64, before its first) and resumed
    equals one that ran straight through: weights, optimiser moments (the auxiliary optimiser's too), value
    normaliser, learning-rate schedule and metrics (the rows the killed attempt logged are not repeated)."""
    import ma2cl.finetune.train as train

    env = EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=8)
    aux = "ma2cl" if algo == "mat" else "none"
    kw = dict(
        algo=algo, steps=64, checkpoint_every=checkpoint_every, lr_decay=True, aux=aux, aux_optimizer=aux_optimizer
    )
    straight = finetune(tiny(env, tmp_path / "straight", **kw))

    real_update, calls = train.Learner.update, []

    def crashing_update(self, buf):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_update(self, buf)

    monkeypatch.setattr(train.Learner, "update", crashing_update)
    with pytest.raises(KeyboardInterrupt):
        finetune(tiny(env, tmp_path / "resumed", **kw))
    monkeypatch.setattr(train.Learner, "update", real_update)
    assert read_metrics(tmp_path / "resumed")  # the killed attempt logged rows
    part = finetune(tiny(env, tmp_path / "resumed", resume=True, **kw))
    a, b = _weights(straight), _weights(part)
    assert a.keys() == b.keys() and any(k.startswith("opt_aux.") for k in a) == (aux_optimizer == "separate")
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in rows]  # noqa: E731
    assert strip(read_metrics(straight)) == strip(read_metrics(part))
    # the resumed run writes the checkpoints the straight one wrote, none more at its first update
    names = lambda run: sorted(p.name for p in (run / "checkpoints").iterdir())  # noqa: E731
    assert names(part) == names(straight)


def test_resume_with_other_options_is_refused(tmp_path):
    env = drones("kin")
    run = finetune(tiny(env, tmp_path / "run"))
    with pytest.raises(UserError, match="differs"):
        finetune(tiny(env, run, resume=True, clip=0.3))
    with pytest.raises(UserError, match="already holds a run"):
        finetune(tiny(env, run))


def _assert_phase_timings_fit_between_log_rows(run: Path) -> None:
    """perf/rollout_s + perf/update_s of an update lie inside the wall time between its metrics row and the
    previous one (recovered from the cumulative perf/steps_per_s): a timer that accumulated across updates,
    counted a phase twice or used other units would not; the env wait is a part of the rollout."""
    rows = [r for r in read_metrics(run) if "perf/rollout_s" in r]
    elapsed = [r["step"] / r["perf/steps_per_s"] for r in rows]  # seconds since the first rollout began
    for r, begin, end in zip(rows, [0.0] + elapsed[:-1], elapsed):
        assert 0 < r["perf/env_s"] < r["perf/rollout_s"]
        assert r["perf/rollout_s"] + r["perf/update_s"] <= end - begin + 1e-9


@pytest.mark.parametrize("seeds", [(), (0, 1)])
def test_a_killed_env_worker_stops_the_run_in_one_line_and_resume_finishes_it(tmp_path, monkeypatch, seeds):
    import os
    import signal

    from ma2cl.collect.vec import VecTeamEnv

    real_step, calls = VecTeamEnv.step, []

    def step_then_kill(self, actions):  # the worker dies (SIGKILL, as the out-of-memory killer does) mid-rollout
        calls.append(1)
        if len(calls) == 12:
            os.kill(self._procs[0].pid, signal.SIGKILL)
            self._procs[0].join(timeout=10)
        return real_step(self, actions)

    monkeypatch.setattr(VecTeamEnv, "step", step_then_kill)
    cfg = tiny(drones("kin"), tmp_path / "run", workers=1, seeds=seeds)
    with pytest.raises(UserError) as e:
        finetune(cfg)
    out = tmp_path / "run"
    assert str(e.value).startswith("finetune: environment worker 0 of 1 (pid ")
    assert str(e.value).endswith(
        f"drones/leader_follower) died (killed by SIGKILL, e.g. out of memory); the checkpoints in "
        f"{out} are kept: run the same command with --resume to continue from "
        f"the last one (fewer --envs or --seeds per process need less memory)"
    )
    monkeypatch.undo()
    finetune(dataclasses.replace(cfg, resume=True))
    for run in [out / f"seed-{s}" for s in seeds] or [out]:
        assert [r["step"] for r in read_metrics(run) if "train/policy_loss" in r] == [16, 32]


@pytest.mark.parametrize("seeds", [(), (0, 1)])
def test_wall_time_continues_across_resume(tmp_path, monkeypatch, seeds):
    """perf/wall_s counts a run's training time over its starts: the first start's updates are slowed by 0.5 s
    and it is killed after its step-32 checkpoint; the resumed start's rows continue from the checkpoint's time
    instead of restarting at 0, and the checkpoint holds it."""
    import time

    import ma2cl.finetune.train as train

    real_log = train.FinetuneJob.log

    def slow_then_crash(self, metrics, finished, times):
        if self.state["env_steps"] == 48:
            raise KeyboardInterrupt
        time.sleep(0.5)
        real_log(self, metrics, finished, times)

    cfg = tiny(
        EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=8),
        tmp_path / "run",
        steps=64,
        checkpoint_every=32,
        seeds=seeds,
    )
    monkeypatch.setattr(train.FinetuneJob, "log", slow_then_crash)
    with pytest.raises(KeyboardInterrupt):
        finetune(cfg)
    monkeypatch.undo()
    finetune(dataclasses.replace(cfg, resume=True))
    for run in [tmp_path / "run" / f"seed-{s}" for s in seeds] or [tmp_path / "run"]:
        wall = {r["step"]: r["perf/wall_s"] for r in read_metrics(run) if "perf/wall_s" in r}
        assert list(wall) == [16, 32, 48, 64]
        assert 0.5 <= wall[16] < wall[32] < wall[48] < wall[64]
        assert wall[32] >= 1.0  # both slowed updates
        ckpts = run / "checkpoints"
        state = {n: json.loads((ckpts / f"{n:09d}" / "training_state" / "state.json").read_text()) for n in (32, 64)}
        assert wall[32] <= state[32]["wall_s"] <= wall[48]
        assert state[64]["wall_s"] >= wall[64]


def test_worker_processes_eval_cli_plot_and_behaviour_policy(tmp_path, capsys):
    env = EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=8)
    run = finetune(tiny(env, tmp_path / "run", algo="mat", workers=1))
    _assert_phase_timings_fit_between_log_rows(run)
    with pytest.raises(SystemExit) as e:
        main(["eval", str(run), "--episodes", "2", "--json"])
    assert e.value.code == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(result["returns"]) == 2 and result["mean_return"] == pytest.approx(np.mean(result["returns"]))
    assert result["lengths"] == [8, 8]
    png = tmp_path / "curves.png"
    with pytest.raises(SystemExit) as e:
        main(["plot", str(run), "--out", str(png), "--metric", "train/value_loss"])
    assert e.value.code == 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the run as a behaviour policy for the collector
    team = make_env(env)
    policy = load_policy(run, team.spec, deterministic=True)
    step = team.reset(seed=3)
    policy.reset(step)
    a = policy.act(step)
    assert a.shape == (team.spec.n_agents, team.spec.act_size) and a.dtype == np.float32
    np.testing.assert_array_equal(a, policy.act(step))  # deterministic
    with pytest.raises(UserError, match="act_size"):  # a team the policy was not trained for
        load_policy(run, dataclasses.replace(team.spec, act_size=team.spec.act_size + 1))


def test_workers_resolve_to_at_most_one_per_environment():
    from ma2cl.finetune.train import resolve

    env = EnvConfig(env="mamujoco/HalfCheetah-2x3")
    assert resolve(FinetuneConfig(env=env, envs=3, workers=8)).workers == 3
    assert resolve(FinetuneConfig(env=env, envs=3, workers=0)).workers == 0
    assert 1 <= resolve(FinetuneConfig(env=env, envs=3)).workers <= 3
    with pytest.raises(UserError, match="--workers -1"):
        resolve(FinetuneConfig(env=env, envs=3, workers=-1))
