"""``ma2cl finetune --seeds``: a seed inside a batch behaves like the separate run with that seed (the same first
rollout, and losses, returns and parameters after 3 updates within 1e-4), for MAPPO and MAT, fresh and from a
pretrained encoder, with and without the auxiliary MA2CL loss; run directories, resume and errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from tiny_runs import TINY_FINETUNE

from ma2cl.collect.registry import EnvConfig, make_env
from ma2cl.core.config import load_json
from ma2cl.core.errors import UserError
from ma2cl.core.runs import Checkpoint, read_metrics, save_checkpoint
from ma2cl.finetune.batch import SeedBatch
from ma2cl.finetune.train import FinetuneConfig, FinetuneJob, PhaseTimes, finetune, resolve
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder

ENV = EnvConfig(env="drones/leader_follower", obs="kin", agents=2, episode_steps=6)
SEEDS = (0, 3)
UPDATES = 3
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
DEVICES = ["cpu", pytest.param("cuda", marks=needs_cuda)]


def tiny(out: Path, **kw) -> FinetuneConfig:
    """3 updates of 2 envs x 8 steps (episodes of 6 steps end inside rollouts), 2 epochs of 2 minibatches."""
    base = {**TINY_FINETUNE, "env": ENV, "steps": UPDATES * 16, "epochs": 2, "final_eval": False, "out": out}
    return FinetuneConfig(**{**base, **kw})


def pretrained(tmp: Path, kind: str) -> Path:
    spec = make_env(ENV).spec
    torch.manual_seed(11)
    enc = build_encoder(EncoderConfig(kind=kind, embed_dim=16, hidden=16), spec)
    run = tmp / f"pretrain-{kind}"
    save_checkpoint(run, Checkpoint(1, {"encoder": enc}, {}, {}, {}, module_meta={"encoder": enc.describe()}))
    return run


def separate(cfg: FinetuneConfig, seed: int) -> dict:
    job = FinetuneJob(resolve(dataclasses.replace(cfg, seed=seed, out=Path(cfg.out) / f"sep-{seed}")))
    job.start_envs()
    try:
        first, metrics = None, []
        for _ in range(UPDATES):
            finished = job.rollout(PhaseTimes())
            if first is None:
                first = {k: getattr(job.buf, k).clone() for k in ("obs", "actions", "rewards", "log_prob")}
            metrics.append((job.update(PhaseTimes()), finished))
        return {"first": first, "metrics": metrics, "params": job.learner.policy.state_dict()}
    finally:
        job.close()


def batched(cfg: FinetuneConfig) -> list[dict]:
    batch = SeedBatch(resolve(dataclasses.replace(cfg, seeds=SEEDS, out=Path(cfg.out) / "batch")))
    batch.start_envs()
    try:
        firsts, metrics = None, []
        for _ in range(UPDATES):
            finished = batch.rollout(PhaseTimes())
            if firsts is None:
                firsts = [
                    {k: getattr(j.buf, k).clone() for k in ("obs", "actions", "rewards", "log_prob")}
                    for j in batch.jobs
                ]
            metrics.append((batch.update(PhaseTimes()), finished))
        return [
            {
                "first": firsts[s],
                "metrics": [(m[s], f[s]) for m, f in metrics],
                "params": job.learner.policy.state_dict(),
            }
            for s, job in enumerate(batch.jobs)
        ]
    finally:
        batch.close()


CASES = {
    "mappo": dict(algo="mappo"),
    "mat": dict(algo="mat"),
    "mappo-aux": dict(algo="mappo", aux="ma2cl"),
    "mat-aux": dict(algo="mat", aux="ma2cl"),
    "mappo-frozen-encoder": dict(algo="mappo", encoder="mlp", encoder_mode="frozen"),
    "mat-encoder-aux": dict(algo="mat", encoder="mat", aux="ma2cl"),
    "mat-aux-separate-optimiser": dict(algo="mat", aux="ma2cl", aux_optimizer="separate"),
    "mappo-aux-separate-optimiser": dict(algo="mappo", aux="ma2cl", aux_optimizer="separate"),
}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", list(CASES))
def test_a_seed_in_a_batch_is_its_separate_run(case, device, tmp_path):
    kw = dict(CASES[case])
    if "encoder" in kw:
        kw["encoder"] = pretrained(tmp_path, kw["encoder"])
    cfg = tiny(tmp_path, device=device, **kw)
    together = batched(cfg)
    for s, seed in enumerate(SEEDS):
        alone = separate(cfg, seed)
        for k, v in alone["first"].items():  # the first rollout: the same environment trajectories and actions
            torch.testing.assert_close(together[s]["first"][k], v, rtol=1e-5, atol=1e-6, msg=f"seed {seed}: {k}")
        for u, ((m_b, f_b), (m_a, f_a)) in enumerate(zip(together[s]["metrics"], alone["metrics"])):
            assert f_b == pytest.approx(f_a, rel=1e-4), f"seed {seed}, update {u + 1}: episode returns"
            assert m_b.keys() == m_a.keys()
            for key in m_a:
                assert m_b[key] == pytest.approx(m_a[key], rel=1e-4, abs=1e-6), f"seed {seed}, update {u + 1}: {key}"
        for key, v in alone["params"].items():  # relative to the tensor's norm: Adam turns rounding-level
            # gradient differences of near-zero entries into relative differences of that entry's step
            b = together[s]["params"][key]
            rel = float((b - v).norm() / v.norm().clamp(min=1e-6))
            assert rel < 1e-4, f"seed {seed}: {key} differs by {rel:.2g} (relative norm)"
    # the seeds differ from each other (independent runs, not copies)
    assert not torch.equal(together[0]["first"]["actions"], together[1]["first"]["actions"])


@pytest.mark.parametrize("device", DEVICES)
def test_seeds_write_ordinary_run_directories_and_resume(device, tmp_path, capsys):
    out = tmp_path / "runs"
    cfg = dataclasses.replace(tiny(out, device=device), steps=32, seeds=SEEDS, checkpoint_every=16, final_eval=True)
    finetune(cfg)
    for seed in SEEDS:
        run = out / f"seed-{seed}"
        saved = load_json(FinetuneConfig, run / "config.json")
        assert saved.seed == seed and saved.seeds == () and saved.out == run
        assert [r["step"] for r in read_metrics(run) if "train/policy_loss" in r] == [16, 32]
        assert (run / "checkpoints" / "last" / "policy.safetensors").is_file()
    before = {s: (out / f"seed-{s}" / "metrics.jsonl").read_text() for s in SEEDS}
    # resume of the whole batch to more steps: each seed continues exactly like its own resumed run
    finetune(dataclasses.replace(cfg, steps=48, resume=True))
    alone = tmp_path / "alone"
    finetune(dataclasses.replace(tiny(alone), steps=32, seed=3, checkpoint_every=16, final_eval=True))
    finetune(dataclasses.replace(tiny(alone), steps=48, seed=3, checkpoint_every=16, final_eval=True, resume=True))
    rows_b = [r for r in read_metrics(out / "seed-3") if "train/policy_loss" in r]
    rows_a = [r for r in read_metrics(alone) if "train/policy_loss" in r]
    assert [r["step"] for r in rows_b] == [16, 32, 48]
    for a, b in zip(rows_a, rows_b):
        assert b["train/policy_loss"] == pytest.approx(a["train/policy_loss"], rel=1e-4, abs=1e-6)
    assert all((out / f"seed-{s}" / "metrics.jsonl").read_text().startswith(before[s]) for s in SEEDS)
    assert "2 seeds [0, 3]" in capsys.readouterr().out


def test_bad_seed_lists_are_refused(tmp_path):
    with pytest.raises(UserError, match="--seeds 1 1: expected distinct seeds"):
        resolve(tiny(tmp_path, seeds=(1, 1)))
    with pytest.raises(UserError, match="--log-dataset with --seeds"):
        resolve(tiny(tmp_path, seeds=(0, 1), log_dataset=tmp_path / "replay"))


@needs_cuda
@pytest.mark.parametrize("case", ["mappo", "mat-aux"])
def test_the_learner_on_cuda_trains_like_the_cpu_run(case, tmp_path):
    """--device cuda: the same first rollout (noise and masks come from the CPU generator), and the same losses and
    weights after 3 updates up to floating-point rounding."""
    cpu = separate(tiny(tmp_path / "cpu", **CASES[case]), SEEDS[1])
    gpu = separate(tiny(tmp_path / "gpu", device="cuda", **CASES[case]), SEEDS[1])
    for k, v in cpu["first"].items():
        torch.testing.assert_close(gpu["first"][k], v, rtol=1e-4, atol=1e-5, msg=k)
    for u, ((m_g, _), (m_c, _)) in enumerate(zip(gpu["metrics"], cpu["metrics"])):
        for key in m_c:
            assert m_g[key] == pytest.approx(m_c[key], rel=1e-3, abs=1e-5), f"update {u + 1}: {key}"
    for key, v in cpu["params"].items():
        g = gpu["params"][key]
        assert g.device.type == "cuda"
        assert float((g.cpu() - v).norm() / v.norm().clamp(min=1e-6)) < 1e-3, key


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal needs a machine without CUDA")
def test_device_cuda_without_a_gpu_is_refused_before_anything_is_written(tmp_path):
    with pytest.raises(UserError, match="--device cuda: no CUDA device is available"):
        finetune(tiny(tmp_path / "run", device="cuda"))
    assert not (tmp_path / "run").exists()
