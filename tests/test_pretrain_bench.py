"""The pretraining benchmark: its timer reports the median timed run in ms, and a run reports what
docs/pretrain.md tabulates for every requested case, batch, precision and thread count."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
import torch

from ma2cl.bench.pretrain import PretrainBenchConfig, _median_ms, bench_pretrain
from ma2cl.core.errors import UserError

torch.set_num_threads(1)


def test_median_ms_is_the_middle_timed_run_in_ms_per_function():
    durations = {"a": iter([0.08, 0.002, 0.02, 0.06]), "b": iter([0.0, 0.03, 0.03, 0.03])}  # first call = warmup
    fns = {name: (lambda it=it: time.sleep(next(it))) for name, it in durations.items()}
    ms = _median_ms(fns, iters=3, warmup=1, device=torch.device("cpu"))
    assert set(ms) == {"a", "b"}
    assert 20.0 <= ms["a"] < 27.0  # the 20 ms run: not the minimum (2), the mean (27.3) or the warmup (80)
    assert ms["b"] >= 30.0  # milliseconds, not seconds


def test_bench_reports_each_batch_and_the_objective_costs_more_than_its_encoder(tmp_path):
    out = tmp_path / "bench.json"
    # 7 timed runs: their median holds when the machine preempts this process for up to 3 of them
    res = bench_pretrain(PretrainBenchConfig(case="mlp", mlp_batches=(8, 16), iters=7, warmup=1, device="cpu", out=out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert res["objective"] == "ma2cl" and res["device"] == "cpu"
    assert [r["batch"] for r in res["results"]] == [8, 16]
    for r in res["results"]:
        assert r["case"] == "mlp" and r["n_agents"] == 6 and r["obs_shape"] == [9]
        assert (r["precision"], r["threads"], r["compiled"]) == ("fp32", 1, False)
        assert all(math.isfinite(r[k]) and r[k] > 0 for k in ("update_ms", "objective_ms", "encoder_ms"))
        # MA2CL's forward + backward contains the encoder's own work plus projectors and reconstruction
        # (about 8x the encoder's time at this size), so a timer attributing the wrong function fails here
        assert r["objective_ms"] > r["encoder_ms"]


def test_bench_objective_choice_comes_from_the_registry():
    with pytest.raises(UserError, match="ma2cl, major, curl"):
        bench_pretrain(PretrainBenchConfig(objective="simclr", case="mlp", iters=1, warmup=0, device="cpu"))


def test_authors_case_reports_each_precision_and_thread_count():
    res = bench_pretrain(
        PretrainBenchConfig(
            case="authors", authors_batches=(8,), precisions=("fp32", "bf16"), threads=(1, 2), iters=1, warmup=0,
            device="cpu",
        )
    )  # fmt: skip
    rows = res["results"]
    assert [(r["threads"], r["precision"]) for r in rows] == [(1, "fp32"), (1, "bf16"), (2, "fp32"), (2, "bf16")]
    assert all(r["case"] == "authors" and r["n_agents"] == 6 and r["batch"] == 8 for r in rows)
    assert all(math.isfinite(r["samples_per_s"]) and r["samples_per_s"] > 0 for r in rows)
    assert torch.get_num_threads() == 1  # the thread count is restored
    with pytest.raises(UserError, match="--threads 0"):
        bench_pretrain(PretrainBenchConfig(case="authors", threads=(0,), iters=1, warmup=0, device="cpu"))


@pytest.mark.parametrize("objective", ["ma2cl", "major"])
def test_seed_batching_rows_time_the_stacked_update_whose_gradients_match(objective):
    res = bench_pretrain(
        PretrainBenchConfig(objective=objective, case="mlp", mlp_batches=(8,), seeds=3, iters=2, warmup=1, device="cpu")
    )
    (row,) = res["seed_batching"]
    assert (row["case"], row["seeds"], row["batch"]) == ("mlp", 3, 8)
    assert row["batched_ms"] > 0 and row["separate_ms"] > 0
    assert row["speedup"] == pytest.approx(row["separate_ms"] / row["batched_ms"])
    # the batched call computes each seed's own gradients: a mix-up of seeds' weights or batches would differ by O(1)
    assert row["max_grad_diff"] < 1e-4


def test_run_all_rewrites_its_table_and_keeps_the_hand_written_sections(tmp_path, monkeypatch):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "run_all", Path(__file__).resolve().parents[1] / "bench" / "run_all.py"
    )
    run_all = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(run_all)
    monkeypatch.setattr(run_all, "machine", lambda: "test machine")
    out = tmp_path / "throughput.md"
    out.write_text("# Throughput of every stage\n\n| old | table |\n\n## Hand-written\n\nkept text\n")
    run_all.write_table([("a", "b", "1", "base 2", "0.50x", "ma2cl x")], out, q=True)
    text = out.read_text()
    assert "| old | table |" not in text and "| a | b | 1 | base 2 | 0.50x | `ma2cl x` |" in text
    assert text.endswith("\n## Hand-written\n\nkept text\n")
