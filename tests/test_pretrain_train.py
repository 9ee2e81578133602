"""The pretraining job: CLI, checkpoints, retrieval on identifiable data, exact resume, DDP equivalence."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ma2cl.core.cli import main
from ma2cl.core.runs import read_metrics
from ma2cl.datasets.synthetic import synthetic_episodes, synthetic_spec
from ma2cl.datasets.writer import write_dataset
from ma2cl.pretrain.encoders import EncoderConfig, load_encoder
from ma2cl.pretrain.objectives import MA2CLOptions
from ma2cl.pretrain.train import PretrainConfig, StepBatches, lr_factor, pretrain

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _cfg(data, out, **kw):
    base = dict(
        data=data,
        out=out,
        steps=20,
        batch=32,
        log_every=5,
        val_every=10,
        val_batches=2,
        checkpoint_every=10,
        keep_checkpoints=0,
        progress=False,
        tensorboard=False,
    )
    base.update(kw)
    return PretrainConfig(**base)


def test_cli_run_writes_metrics_and_a_loadable_encoder(team_data, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(SystemExit) as e:
        main(
            [
                "pretrain",
                str(team_data),
                "--objective",
                "ma2cl",
                "--encoder",
                "mat",
                "--steps",
                "10",
                "--batch",
                "16",
                "--out",
                str(out),
                "--log-every",
                "5",
                "--no-progress",
                "--no-tensorboard",
            ]
        )
    assert e.value.code == 0
    rows = read_metrics(out)
    train = [r for r in rows if "loss" in r]
    assert [r["step"] for r in train] == [5, 10]
    for key in ("loss", "acc", "online_std", "target_std", "grad_norm", "samples_per_s", "lr"):
        assert np.isfinite(train[-1][key]), key
    assert any("val_loss" in r for r in rows)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["encoder"]["kind"] == "mat" and cfg["objective"] == "ma2cl" and cfg["loss"]["masked_agents"] == 1
    enc = load_encoder(out)
    saved = load_file(str(out / "checkpoints" / "last" / "encoder.safetensors"))
    assert set(saved) == set(enc.state_dict())
    obj = load_file(str(out / "checkpoints" / "last" / "objective.safetensors"))
    assert "similarity.W" in obj and not any(k.startswith("encoder.") for k in obj)


def test_user_errors_exit_2(team_data, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["pretrain", str(team_data), "--encoder", "cnn", "--out", str(tmp_path / "r"), "--steps", "2"])
    assert e.value.code == 2
    assert "'cnn' needs image" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["pretrain", str(tmp_path / "missing"), "--out", str(tmp_path / "r2")])
    assert e.value.code == 2


def test_loss_flags_belong_to_the_chosen_objective(capsys):
    with pytest.raises(SystemExit) as e:
        main(["pretrain", "data", "--objective", "major", "--loss.masked-agents", "2"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["ma2cl: error: --loss.masked-agents: an option of --objective ma2cl, not of --objective major"]
    with pytest.raises(SystemExit) as e:
        main(["pretrain", "data", "--objective", "major", "--help"])
    assert e.value.code == 0
    shown = capsys.readouterr().out
    assert "--loss.major-steps" in shown and "--loss.masked-agents" not in shown and "{ma2cl,major,curl" in shown


# A config.json as written before the encoder options were nested and the objective options split
# per objective (flat encoder fields, one loss with every objective's options).
FLAT_LAYOUT = {
    "objective": "ma2cl",
    "encoder": "mat",
    "encoder_base": "auto",
    "embed_dim": 32,
    "hidden": 64,
    "layers": 2,
    "blocks": 1,
    "heads": 2,
    "loss": {
        "masked_agents": 1,
        "mask_strategy": "previous",
        "k": 1,
        "mask_noise_std": 1.0,
        "action_tokens": True,
        "agent_embedding": "sinusoidal",
        "projector_hidden": 512,
        "recon_blocks": 1,
        "recon_heads": 1,
        "tau": 0.01,
        "negatives": "batch",
        "target_projector_init": "copy",
        "major_steps": 1,
        "major_blocks": 1,
        "major_heads": 1,
        "curl_shift": 4,
        "curl_noise_std": 0.1,
    },
    "steps": 5,
    "batch": 32,
    "lr": 0.0005,
    "weight_decay": 0.0,
    "adam_eps": 1e-06,
    "warmup": 100,
    "final_lr_ratio": 0.1,
    "grad_clip": 1.0,
    "seed": 0,
    "workers": 0,
    "cache": True,
    "log_every": 5,
    "val_every": 10,
    "val_batches": 2,
    "checkpoint_every": 5,
    "keep_checkpoints": 0,
    "resume": False,
    "device": "auto",
    "amp": "auto",
    "compile": "auto",
    "tensorboard": False,
    "progress": False,
}


def test_configs_saved_in_the_flat_layout_load_and_resume(team_data, tmp_path):
    from ma2cl.core.config import load_json, parse

    run = tmp_path / "run"
    cfg = _cfg(
        team_data,
        run,
        steps=5,
        checkpoint_every=5,
        encoder=EncoderConfig(kind="mat", embed_dim=32, heads=2),
        loss=MA2CLOptions(negatives="batch"),
    )
    pretrain(cfg)
    (run / "config.json").write_text(json.dumps({"data": str(team_data), "out": str(run), **FLAT_LAYOUT}))
    loaded = load_json(PretrainConfig, run / "config.json")
    assert (loaded.encoder, loaded.loss, loaded.steps) == (cfg.encoder, cfg.loss, 5)
    again = parse(PretrainConfig, ["--config", str(run / "config.json"), "--steps", "10", "--resume"], prog="x")
    assert again.loss.negatives == "batch" and again.encoder.heads == 2
    summary = pretrain(again)  # resumes: same options in the current layout
    assert summary["step"] == 10 and [r["step"] for r in read_metrics(run) if "loss" in r] == [5, 10]
    assert json.loads((run / "config.json").read_text())["encoder"]["kind"] == "mat"
    assert load_encoder(run).cfg == cfg.encoder


def test_retrieval_accuracy_rises_from_chance_to_above_09(team_data, tmp_path):
    torch.manual_seed(0)
    summary = pretrain(
        _cfg(
            team_data,
            tmp_path / "run",
            steps=200,
            batch=64,
            log_every=10,
            lr=1e-3,
            val_every=0,
            checkpoint_every=0,
            encoder=EncoderConfig(embed_dim=32),
        )
    )
    rows = [r for r in read_metrics(tmp_path / "run") if "acc" in r]
    assert rows[0]["acc"] < 0.5  # chance is 1/4
    assert rows[-1]["acc"] > 0.9 and summary["val_acc"] > 0.9


def test_step_batches_are_fixed_by_seed_and_step_and_sliced_per_process(team_data):
    from ma2cl.datasets.reader import open_dataset

    w = open_dataset(team_data).windows(k=1, split="train")
    full = StepBatches(w, 8, seed=3, masked_agents=1, n_agents=4)
    halves = [StepBatches(w, 8, seed=3, rank=r, world=2, masked_agents=1, n_agents=4) for r in (0, 1)]
    a = full[5]
    torch.testing.assert_close(a["obs"], full[5]["obs"])
    assert not torch.equal(a["obs"], full[6]["obs"])
    joined = {k: torch.cat([halves[0][5][k], halves[1][5][k]]) for k in a}
    for k in a:
        torch.testing.assert_close(joined[k], a[k])
    assert (a["t"] >= 1).all()


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    f = [lr_factor(s, 10, 100, 0.1) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(b <= a + 1e-12 for a, b in zip(f[10:], f[11:]))
    assert lr_factor(100, 10, 100, 0.1) == pytest.approx(0.1)


@pytest.mark.parametrize("objective", ["ma2cl", "curl"])
def test_resume_reproduces_an_uninterrupted_run(team_data, tmp_path, objective):
    full = tmp_path / "full"
    pretrain(_cfg(team_data, full, objective=objective, workers=0))
    # Interrupt after step 10: a copy of the run whose newest checkpoint is step 10.
    part = tmp_path / "part"
    shutil.copytree(full, part, symlinks=True)
    shutil.rmtree(part / "checkpoints" / "000000020")
    (part / "checkpoints" / "last").unlink()
    (part / "checkpoints" / "last").symlink_to("000000010")
    pretrain(_cfg(team_data, part, objective=objective, resume=True, workers=1))  # workers do not matter
    for name in ("encoder", "objective"):
        a = load_file(str(full / "checkpoints" / "000000020" / f"{name}.safetensors"))
        b = load_file(str(part / "checkpoints" / "000000020" / f"{name}.safetensors"))
        for key in a:
            assert torch.equal(a[key], b[key]), (name, key)

    def strip(rows):
        return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in rows]

    assert strip(read_metrics(full)) == strip(read_metrics(part))
    # Interrupted before its first checkpoint: the resumed run starts over and keeps none of the earlier rows.
    if objective == "ma2cl":
        early = tmp_path / "early"
        shutil.copytree(full, early, symlinks=True)
        shutil.rmtree(early / "checkpoints")
        pretrain(_cfg(team_data, early, objective=objective, resume=True, workers=0))
        assert strip(read_metrics(full)) == strip(read_metrics(early))


def test_seeds_make_the_runs_of_each_seed_and_resume_the_unfinished_ones(team_data, tmp_path, capsys):
    seeds = tmp_path / "seeds"
    summary = pretrain(_cfg(team_data, seeds, seeds=(0, 3), steps=10, checkpoint_every=5))
    assert summary["seeds"] == [0, 3] and [r["step"] for r in summary["runs"]] == [10, 10]
    alone = tmp_path / "alone"
    pretrain(_cfg(team_data, alone, seed=3, steps=10, checkpoint_every=5))
    a = load_file(str(alone / "checkpoints" / "last" / "encoder.safetensors"))
    b = load_file(str(seeds / "seed-3" / "checkpoints" / "last" / "encoder.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = load_file(str(seeds / "seed-0" / "checkpoints" / "last" / "encoder.safetensors"))
    assert any(not torch.equal(a[k], other[k]) for k in a)
    saved = json.loads((seeds / "seed-3" / "config.json").read_text())
    assert saved["seed"] == 3 and saved["seeds"] == [] and saved["out"] == str(seeds / "seed-3")
    # More steps with --resume: both continue; a new seed starts.
    summary = pretrain(_cfg(team_data, seeds, seeds=(0, 3, 5), steps=15, checkpoint_every=5, resume=True))
    assert [r["step"] for r in summary["runs"]] == [15, 15, 15]
    assert (seeds / "seed-5" / "checkpoints" / "000000015").is_dir()
    capsys.readouterr()
    pretrain(_cfg(team_data, seeds, seeds=(0,), steps=15, checkpoint_every=5, resume=True))  # finished: says so
    assert f"{seeds / 'seed-0'} already holds 15 steps (--steps 15); nothing to train" in capsys.readouterr().out
    from ma2cl.core.errors import UserError

    with pytest.raises(UserError, match="--seeds 1 1"):
        pretrain(_cfg(team_data, tmp_path / "dup", seeds=(1, 1)))
    with pytest.raises(UserError, match="holds a single run"):
        pretrain(_cfg(team_data, alone, seeds=(0,)))


def test_resume_refuses_changed_options(team_data, tmp_path):
    pretrain(_cfg(team_data, tmp_path / "r", steps=5, checkpoint_every=5))
    from ma2cl.core.errors import UserError

    with pytest.raises(UserError, match="lr"):
        pretrain(_cfg(team_data, tmp_path / "r", steps=10, lr=1e-2, resume=True))
    with pytest.raises(UserError, match="already holds a run"):
        pretrain(_cfg(team_data, tmp_path / "r", steps=10))


def _losses(run: Path) -> np.ndarray:
    return np.array([r["loss"] for r in read_metrics(run) if "loss" in r])


def test_two_process_ddp_matches_one_process(team_data, tmp_path):
    """Same global batch: the per-step loss of 2 gloo processes equals 1 process within 1e-4 (relative)."""
    args = [
        "pretrain",
        str(team_data),
        "--objective",
        "ma2cl",
        "--encoder",
        "mat",
        "--steps",
        "12",
        "--batch",
        "32",
        "--log-every",
        "1",
        "--val-every",
        "0",
        "--checkpoint-every",
        "12",
        "--no-progress",
        "--no-tensorboard",
    ]
    with pytest.raises(SystemExit) as e:  # one process: in this one (a subprocess costs an import)
        main([*args, "--out", str(tmp_path / "one")])
    assert e.value.code == 0
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT.parent))
    torchrun = Path(sys.executable).parent / "torchrun"
    two = subprocess.run(
        [
            str(torchrun),
            "--standalone",
            "--nproc-per-node",
            "2",
            "-m",
            "ma2cl.core.cli",
            *args,
            "--out",
            str(tmp_path / "two"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert two.returncode == 0, two.stderr[-2000:]
    a, b = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert len(a) == len(b) == 12
    np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-5)
    assert a[0] != a[-1]  # it did train
    ea = load_file(str(tmp_path / "one" / "checkpoints" / "last" / "encoder.safetensors"))
    eb = load_file(str(tmp_path / "two" / "checkpoints" / "last" / "encoder.safetensors"))
    for key in ea:
        torch.testing.assert_close(eb[key], ea[key], rtol=1e-3, atol=1e-5)


def test_datasets_synthetic_images_train_with_cnn(tmp_path):
    spec = synthetic_spec(obs_kind="image", n_agents=2, hw=(48, 64), channels=4)
    write_dataset(tmp_path / "img", spec, synthetic_episodes(spec, [12] * 10))
    s = pretrain(
        _cfg(
            tmp_path / "img",
            tmp_path / "run",
            encoder=EncoderConfig(kind="cnn", embed_dim=16),
            steps=3,
            batch=8,
            log_every=1,
            val_every=0,
            checkpoint_every=0,
            loss=MA2CLOptions(projector_hidden=32),
        )
    )
    assert np.isfinite(s["loss"])
    assert load_encoder(tmp_path / "run").cfg.kind == "cnn"
