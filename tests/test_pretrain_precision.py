"""``ma2cl pretrain --precision``: a short bf16 run follows the fp32 one within a stated tolerance, keeps its weights,
gradients and AdamW state in fp32, still stops on a non-finite loss; configs saved with the old ``amp`` field load."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ma2cl.core.cli import main
from ma2cl.core.config import from_dict
from ma2cl.core.runs import last_checkpoint, read_metrics
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.objectives import build_objective
from ma2cl.pretrain.synthetic import random_batch, state_spec
from ma2cl.pretrain.train import PretrainConfig, make_autocast, make_optimizer, pretrain, train_step

torch.set_num_threads(1)

# The tolerance docs/pretrain.md states: over the first 40 steps every logged loss of a bf16 run is within 5% (relative)
# of the fp32 run with the same seed, batches and masks, and the first step's loss within 1%. Measured on the test
# data: at most 0.9% (MAT encoder) and 1.4% (MLP encoder) over 40 steps, 0.1-0.2% at step 1.
STEP_TOLERANCE = 0.05
FIRST_STEP_TOLERANCE = 0.01


def _run(data, out, precision: str, kind: str) -> np.ndarray:
    pretrain(
        PretrainConfig(
            data=data,
            out=out,
            steps=40,
            batch=32,
            log_every=1,
            val_every=0,
            checkpoint_every=0,
            progress=False,
            tensorboard=False,
            precision=precision,
            encoder=EncoderConfig(kind=kind, embed_dim=32),
        )
    )
    return np.array([r["loss"] for r in read_metrics(out) if "loss" in r])


@pytest.mark.parametrize("kind", ["mlp", "mat"])
def test_bf16_losses_follow_fp32_and_weights_and_optimiser_stay_fp32(team_data, tmp_path, kind):
    fp32 = _run(team_data, tmp_path / "fp32", "fp32", kind)
    bf16 = _run(team_data, tmp_path / "bf16", "bf16", kind)
    assert len(fp32) == len(bf16) == 40
    rel = np.abs(bf16 - fp32) / np.abs(fp32)
    assert rel[0] <= FIRST_STEP_TOLERANCE and rel.max() <= STEP_TOLERANCE, rel
    assert rel.max() > 0  # bf16 did compute in bf16: the losses are not those of fp32
    assert fp32[-5:].mean() < 0.5 * fp32[:5].mean() and bf16[-5:].mean() < 0.5 * bf16[:5].mean()  # both learn
    assert json.loads((tmp_path / "bf16" / "config.json").read_text())["precision"] == "bf16"
    last = last_checkpoint(tmp_path / "bf16")
    files = [last / "encoder.safetensors", last / "objective.safetensors"]
    files.append(last / "training_state" / "optimizer_adamw.safetensors")
    for f in files:
        floats = {k: v.dtype for k, v in load_file(str(f)).items() if v.is_floating_point()}
        assert floats and set(floats.values()) == {torch.float32}, (f.name, floats)


def test_bf16_step_keeps_parameters_gradients_and_adamw_state_fp32():
    torch.manual_seed(0)
    spec = state_spec(n_agents=6, obs_size=9, act_size=1)
    obj = build_objective("ma2cl", None, build_encoder(EncoderConfig(kind="mat"), spec), spec)
    params = [p for p in obj.parameters() if p.requires_grad]
    opt = make_optimizer(params, PretrainConfig(data=Path(".")))  # reads only the optimiser fields
    autocast = make_autocast(torch.device("cpu"), "bf16")
    batch = random_batch(spec, 16, k=1, generator=torch.Generator().manual_seed(0))
    with autocast:  # the forward does compute in bf16
        z = obj.encoder(batch["obs"][:, -1])
    assert z.dtype == torch.bfloat16
    for _ in range(3):
        metrics = train_step(obj, obj, opt, None, params, batch, 1.0, autocast)
    assert metrics["loss"].dtype == torch.float32 and torch.isfinite(metrics["loss"])
    assert all(t.dtype == torch.float32 for t in obj.state_dict().values() if t.is_floating_point())
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in params)
    states = [s for p in params for s in opt.state[p].values() if torch.is_tensor(s) and s.is_floating_point()]
    assert len(states) == 3 * len(params) and {s.dtype for s in states} == {torch.float32}


def test_non_finite_loss_under_bf16_ends_the_job_naming_the_step(team_data, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["pretrain", str(team_data), "--precision", "bf16", "--steps", "40", "--lr", "1000", "--warmup", "0"]
    args += ["--batch", "16", "--log-every", "5", "--val-every", "0", "--no-progress", "--no-tensorboard"]
    with pytest.raises(SystemExit) as e:
        main([*args, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1
    assert "the loss or gradient norm is NaN or infinite" in err[0] and "--lr 1000.0 is too high" in err[0]
    assert last_checkpoint(out) is None


@pytest.mark.parametrize(
    "amp, device, expected",
    [("on", "cpu", "bf16"), ("off", "cuda", "fp32"), ("auto", "cpu", "fp32"), ("auto", "cuda", "bf16")],
)
def test_configs_saved_with_amp_load_with_the_precision_they_ran_in(amp, device, expected):
    cfg = from_dict(PretrainConfig, {"data": "d", "amp": amp, "device": device}, "config.json")
    assert cfg.precision == expected and not hasattr(cfg, "amp")


def test_amp_flag_names_its_replacement_and_bad_precisions_are_refused(capsys):
    with pytest.raises(SystemExit) as e:
        main(["pretrain", "data", "--amp", "on"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "ma2cl: error: --amp: replaced by --precision {fp32,bf16} (--amp on = --precision bf16)"
    ]
    from ma2cl.core.errors import UserError

    with pytest.raises(UserError, match="--precision fp16: expected fp32 or bf16"):
        make_autocast(torch.device("cpu"), "fp16")
