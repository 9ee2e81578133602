"""The fast paths of fine-tuning compute what the plain ones do: MAT's lean attention and
incremental decoding, the per-epoch minibatch gathers; and the throughput benchmark reports."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from ma2cl.bench.finetune import FinetuneBenchConfig, bench_finetune, bench_shape, time_shares
from ma2cl.collect.registry import EnvConfig
from ma2cl.finetune.algorithms import algorithm_names
from ma2cl.finetune.mat import Attention, DecodeBlock
from ma2cl.finetune.policy import build_policy
from ma2cl.finetune.train import FinetuneConfig, resolve
from ma2cl.pretrain.synthetic import state_spec

torch.set_num_threads(1)


@pytest.mark.parametrize("heads", [1, 2])
def test_attention_loads_multihead_attention_weights_and_computes_the_same(heads):
    """Checkpoints written with torch's MultiheadAttention load with the same keys and give the same outputs."""
    torch.manual_seed(0)
    ref = torch.nn.MultiheadAttention(8, heads, batch_first=True)
    for p in ref.parameters():
        p.data.normal_()
    ours = Attention(8, heads)
    ours.load_state_dict(ref.state_dict())  # strict: identical keys and shapes
    q_in, kv_in = torch.randn(3, 5, 8), torch.randn(3, 5, 8)
    causal = torch.triu(torch.ones(5, 5, dtype=torch.bool), diagonal=1)
    want = ref(q_in, kv_in, kv_in, attn_mask=causal, need_weights=False)[0]
    got = ours.attend(ours.query(q_in), *ours.keys_values(kv_in), causal=True)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    want_self = ref(kv_in, kv_in, kv_in, need_weights=False)[0]
    torch.testing.assert_close(
        ours.attend(*ours.query_keys_values(kv_in), causal=False), want_self, rtol=1e-5, atol=1e-5
    )


def test_incremental_decoding_step_equals_teacher_forced_block():
    torch.manual_seed(0)
    block = DecodeBlock(8, 2)
    for p in block.parameters():
        p.data.add_(0.3 * torch.randn_like(p))
    x, rep = torch.randn(4, 6, 8), torch.randn(4, 6, 8)
    full = block(x, rep)
    cache = block.start(rep)
    steps = torch.cat([block.step(x[:, i : i + 1], i, cache) for i in range(6)], 1)
    torch.testing.assert_close(steps, full, rtol=1e-5, atol=1e-5)


def test_mat_deterministic_act_is_the_teacher_forced_mode():
    """Deterministic decoding feeds each agent's mean action to the next: the teacher-forced mean of
    those actions must reproduce them (a wrong shift or cache would not)."""
    torch.manual_seed(0)
    spec = dataclasses.replace(
        state_spec(n_agents=4, obs_size=5, act_size=2, global_state_size=3), act_valid_size=(2, 1, 2, 2)
    )
    cfg = resolve(FinetuneConfig(env=EnvConfig(env="mamujoco/HalfCheetah-2x3"), algo="mat", gain=1.0))
    policy = build_policy(cfg, spec)
    obs = torch.randn(7, 4, 5)
    actions, _, _ = policy.act(obs, torch.zeros(7, 3), deterministic=True)
    mean = policy.decoder(policy.shift_actions(actions), policy.encoder(obs)) * policy.act_mask
    torch.testing.assert_close(mean, actions, rtol=1e-5, atol=1e-5)
    assert actions.abs().sum() > 0


def test_bench_shape_keeps_the_presets_batch():
    env = EnvConfig(env="mamujoco/HalfCheetah-6x1")
    assert bench_shape(env, "mat", FinetuneBenchConfig(workers=2)) == (40, 100)  # the preset's 40 x 100
    assert bench_shape(env, "mat", FinetuneBenchConfig(vec_envs=4)) == (4, 1000)  # same batch, 4 envs
    assert bench_shape(env, "mat", FinetuneBenchConfig(vec_envs=4, rollout=7)) == (4, 7)
    assert bench_shape(EnvConfig(env="drones/leader_follower"), "mappo", FinetuneBenchConfig(vec_envs=8)) == (8, 500)


def test_time_shares_drop_the_warm_up_update_and_rows_without_timings():
    rows = [
        {"step": 40, "perf/rollout_s": 50.0, "perf/env_s": 1.0, "perf/update_s": 50.0},  # warm-up
        {"step": 80, "perf/rollout_s": 2.0, "perf/env_s": 1.5, "perf/update_s": 2.0},
        {"step": 80, "eval/mean_return": 3.0},
        {"step": 120, "perf/rollout_s": 1.0, "perf/env_s": 0.5, "perf/update_s": 3.0},
    ]
    got = time_shares(rows, batch=40)
    # 2 timed updates x 40 steps in (2 + 2) + (1 + 3) = 8 s; env 2 s, rest of the rollouts 1 s, updates 5 s
    assert got == pytest.approx(
        {
            "train_sps": 10.0,
            "rollout_sps": 80 / 3,
            "env_share": 0.25,
            "act_share": 0.125,
            "update_share": 0.625,
            "timed_s": 8.0,
        }
    )


def test_bench_runs_every_algorithm_and_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    algos = list(algorithm_names())
    rows = bench_finetune(
        FinetuneBenchConfig(
            envs=["mamujoco/HalfCheetah-2x3"],
            algos=algos,
            workers=1,
            vec_envs=2,
            rollout=20,
            updates=2,
            raw_steps=100,
            preset="default",
            json_out=out,
        )
    )
    assert [r["algo"] for r in rows] == algos
    assert json.loads(out.read_text()) == rows
    for r in rows:
        assert r["batch"] == 40 and r["raw_sps"] > 0 and r["train_sps"] > 0
        assert 0 < r["env_share"] < 1 and 0 < r["act_share"] < 1 and 0 < r["update_share"] < 1
