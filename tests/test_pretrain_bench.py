"""The pretraining benchmark: its timer reports the best timed run in ms, and a run reports what
docs/pretrain.md tabulates for every requested batch."""

from __future__ import annotations

import json
import math
import time

import pytest
import torch

from ma2cl.bench.pretrain import PretrainBenchConfig, _best_ms, bench_pretrain
from ma2cl.core.errors import UserError

torch.set_num_threads(1)


def test_best_ms_is_the_fastest_timed_run_in_ms_per_function():
    durations = {"a": iter([0.05, 0.02, 0.004, 0.02]), "b": iter([0.0, 0.03, 0.03, 0.03])}  # first call = warmup
    fns = {name: (lambda it=it: time.sleep(next(it))) for name, it in durations.items()}
    ms = _best_ms(fns, iters=3, warmup=1, device=torch.device("cpu"))
    assert set(ms) == {"a", "b"}
    assert 4.0 <= ms["a"] < 20.0  # the 4 ms run, not the warmup or the mean
    assert ms["b"] >= 30.0  # milliseconds, not seconds


def test_bench_reports_each_batch_and_the_objective_costs_more_than_its_encoder(tmp_path):
    out = tmp_path / "bench.json"
    res = bench_pretrain(PretrainBenchConfig(case="mlp", mlp_batches=(8, 16), iters=2, warmup=1, device="cpu", out=out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert res["objective"] == "ma2cl" and res["device"] == "cpu"
    assert [r["batch"] for r in res["results"]] == [8, 16]
    for r in res["results"]:
        assert r["case"] == "mlp" and r["n_agents"] == 6 and r["obs_shape"] == [9]
        assert all(math.isfinite(r[k]) and r[k] > 0 for k in ("update_ms", "objective_ms", "encoder_ms"))
        # MA2CL's forward + backward contains the encoder's own work plus projectors and reconstruction
        # (about 8x the encoder's time at this size), so a timer attributing the wrong function fails here
        assert r["objective_ms"] > r["encoder_ms"]


def test_bench_objective_choice_comes_from_the_registry():
    with pytest.raises(UserError, match="ma2cl, major, curl"):
        bench_pretrain(PretrainBenchConfig(objective="simclr", case="mlp", iters=1, warmup=0, device="cpu"))
