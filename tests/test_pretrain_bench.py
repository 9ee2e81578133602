"""The pretraining benchmark runs and reports what docs/pretrain.md tabulates."""

from __future__ import annotations

import json

import torch

from ma2cl.pretrain.bench import PretrainBenchConfig, bench_pretrain

torch.set_num_threads(1)


def test_bench_reports_samples_per_s_and_overhead(tmp_path):
    out = tmp_path / "bench.json"
    res = bench_pretrain(PretrainBenchConfig(case="mlp", mlp_batches=(16,), iters=2, warmup=1, device="cpu", out=out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    (r,) = res["results"]
    assert r["case"] == "mlp" and r["batch"] == 16 and r["n_agents"] == 6 and r["obs_shape"] == [9]
    assert r["samples_per_s"] == 16 / (r["update_ms"] / 1000)
    assert r["encoder_ms"] > 0 and r["objective_ms"] > 0
    assert r["overhead_ratio"] == (r["objective_ms"] - r["encoder_ms"]) / r["encoder_ms"]
