"""A new pretraining objective, defined and registered here (no library file changes), is a full citizen:
the job trains it, records it and its options, checkpoints it, resumes it, and its encoder loads and probes
like any other; the command line and the benchmark offer it."""

from __future__ import annotations

import json
from dataclasses import dataclass

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file
from torch import Tensor, nn

from ma2cl.core.cli import main
from ma2cl.core.config import load_json
from ma2cl.core.runs import read_metrics
from ma2cl.core.seeding import seed_everything
from ma2cl.datasets.reader import open_dataset
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder, load_encoder
from ma2cl.pretrain.objectives import Objective, ObjectiveOptions, get_objective, objective_names, register_objective
from ma2cl.pretrain.train import PretrainConfig, pretrain

torch.set_num_threads(1)


@dataclass
class NextStepOptions(ObjectiveOptions):
    """Predict each agent's next embedding from its current one."""

    predictor_hidden: int = 16
    """Hidden width of the predictor."""


@register_objective("next_step", NextStepOptions)
class NextStep(Objective):
    """BYOL-style: predictor(encoder(o_t-1)) against the EMA target encoder's embedding of o_t, per agent."""

    options: NextStepOptions

    def __init__(self, options: NextStepOptions, encoder, spec):
        super().__init__(options, encoder, spec)
        self.window_k = 1
        e = encoder.embed_dim
        self.predictor = nn.Sequential(
            nn.Linear(e, options.predictor_hidden), nn.GELU(), nn.Linear(options.predictor_hidden, e)
        )

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        obs, _ = self.check_batch(batch)
        pred = F.normalize(self.predictor(self.encoder(obs[:, -2])), dim=-1)
        with torch.no_grad():
            target = F.normalize(self.target_encoder(obs[:, -1]), dim=-1)
        loss = (2 - 2 * (pred * target).sum(-1)).mean()
        return loss, {"loss": loss.detach()}


def _cfg(data, out, **kw):
    base = dict(
        data=data,
        out=out,
        objective="next_step",
        loss=NextStepOptions(predictor_hidden=8),
        encoder=EncoderConfig(kind="mlp", embed_dim=16, hidden=16),
        steps=12,
        batch=16,
        lr=1e-3,
        log_every=2,
        val_every=6,
        val_batches=1,
        checkpoint_every=6,
        keep_checkpoints=0,
        progress=False,
        tensorboard=False,
    )
    return PretrainConfig(**(base | kw))


def test_registered_objective_is_listed_with_its_options():
    entry = get_objective("next_step")
    assert entry.objective is NextStep and entry.options is NextStepOptions and NextStep.name == "next_step"
    assert objective_names()[:3] == ("ma2cl", "major", "curl") and "next_step" in objective_names()
    assert "next_step" not in objective_names(auxiliary=True)  # not offered as a fine-tuning aux loss
    assert set(objective_names(auxiliary=True)) == {"ma2cl", "major"}


def test_new_objective_trains_checkpoints_resumes_loads_and_probes(team_data, tmp_path, capsys):
    run = tmp_path / "run"
    summary = pretrain(_cfg(team_data, run))
    rows = read_metrics(run)
    train = [r for r in rows if "loss" in r]
    assert [r["step"] for r in train] == list(range(2, 13, 2))
    assert train[-1]["loss"] != train[0]["loss"] and summary["step"] == 12
    assert [r["step"] for r in rows if "val_loss" in r] == [6, 12]  # no accuracy: validation logs the loss
    saved = json.loads((run / "config.json").read_text())
    assert saved["objective"] == "next_step" and saved["loss"] == {"tau": 0.01, "predictor_hidden": 8}
    last = run / "checkpoints" / "last"
    state = json.loads((last / "training_state" / "state.json").read_text())
    assert state["objective"] == "next_step" and state["step"] == 12
    objective_keys = set(load_file(str(last / "objective.safetensors")))
    assert "predictor.0.weight" in objective_keys and any(k.startswith("target_encoder.") for k in objective_keys)

    trained = load_encoder(run)  # the encoder moved away from its init
    seed_everything(0)
    initial = build_encoder(EncoderConfig(kind="mlp", embed_dim=16, hidden=16), open_dataset(team_data).spec)
    assert set(trained.state_dict()) == set(initial.state_dict())
    assert any(not torch.equal(trained.state_dict()[k], v) for k, v in initial.state_dict().items())

    assert load_json(PretrainConfig, run / "config.json").loss == NextStepOptions(predictor_hidden=8)
    assert pretrain(_cfg(team_data, run, steps=14, resume=True))["step"] == 14

    with pytest.raises(SystemExit) as e:
        main(
            [
                "probe",
                str(run),
                "--data",
                str(team_data),
                "--baseline",
                "raw",
                "--out",
                str(tmp_path / "probe"),
                "--json",
            ]
        )
    assert e.value.code == 0
    report = json.loads((tmp_path / "probe" / "probe.json").read_text())
    assert set(report["encoders"]) == {"run", "raw"} and set(report["encoders"]["run"]["categories"]) >= {"own"}


def test_command_line_and_benchmark_offer_the_new_objective(team_data, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["pretrain", str(team_data), "--objective", "next_step", "--help"])
    assert e.value.code == 0
    assert "--loss.predictor-hidden" in capsys.readouterr().out
    with pytest.raises(SystemExit) as e:
        main(
            [
                "pretrain",
                str(team_data),
                "--objective",
                "next_step",
                "--loss.predictor-hidden",
                "4",
                "--steps",
                "2",
                "--batch",
                "8",
                "--embed-dim",
                "8",
                "--out",
                str(tmp_path / "cli"),
                "--no-progress",
                "--no-tensorboard",
            ]
        )
    assert e.value.code == 0
    assert json.loads((tmp_path / "cli" / "config.json").read_text())["loss"]["predictor_hidden"] == 4

    from ma2cl.bench.pretrain import PretrainBenchConfig, bench_pretrain

    res = bench_pretrain(
        PretrainBenchConfig(objective="next_step", case="mlp", mlp_batches=(8,), iters=1, warmup=0, device="cpu")
    )
    assert res["objective"] == "next_step" and res["results"][0]["objective_ms"] > 0


def test_register_objective_checks_what_it_is_given():
    with pytest.raises(TypeError, match="dataclass subclassing ObjectiveOptions"):
        register_objective("broken", dict)
    with pytest.raises(TypeError, match="not an Objective subclass"):
        register_objective("broken", NextStepOptions)(nn.Linear)
    with pytest.raises(ValueError, match="objective name"):
        register_objective("two words", NextStepOptions)
    assert "broken" not in objective_names()
