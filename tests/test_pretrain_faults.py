"""Pretraining under faults: non-finite losses, gradients, inputs and weights end the job with one line (exit 2)
and never replace a good checkpoint; a resume asking for fewer steps than done is refused; messages name flags."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import ma2cl.pretrain.train as train_mod
from ma2cl.core.cli import main
from ma2cl.core.runs import last_checkpoint, read_metrics

torch.set_num_threads(1)
FAST = ["--batch", "16", "--log-every", "5", "--val-every", "0", "--no-progress", "--no-tensorboard"]


def _run(args: list[str], capsys) -> tuple[int, list[str], list[str]]:
    """Exit code, stdout lines and stderr lines of ``ma2cl ARGS``."""
    with pytest.raises(SystemExit) as e:
        main(args)
    captured = capsys.readouterr()
    return e.value.code, captured.out.strip().splitlines(), captured.err.strip().splitlines()


def _assert_finite_checkpoint(out) -> int:
    """The step of RUN/checkpoints/last, after checking that every weight in it is finite."""
    last = last_checkpoint(out)
    for f in last.glob("*.safetensors"):
        for key, value in load_file(str(f)).items():
            assert torch.isfinite(value).all(), (f.name, key)
    return json.loads((last / "training_state" / "state.json").read_text())["step"]


@pytest.fixture(scope="module")
def nan_data(tmp_path_factory):
    """A small dataset whose observation at step 5 of every episode holds a NaN for agent 0 (written with the
    writer's finiteness check switched off, as a dataset of an older version could be)."""
    import ma2cl.datasets.format as fmt
    from ma2cl.datasets.writer import write_dataset
    from ma2cl.pretrain.synthetic import drone_like_spec, linear_team_episodes

    spec = drone_like_spec(n_agents=4)
    episodes = linear_team_episodes(spec, 10, 20, noise=0.1, seed=0)
    for ep in episodes:
        ep.obs[5, 0, 2] = np.nan
    path = tmp_path_factory.mktemp("nan") / "team"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fmt, "_check_finite", lambda *a, **k: None)
        write_dataset(path, spec, episodes)
    return path


def test_diverging_lr_fails_fast_naming_the_step_and_lr(team_data, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = _run(
        [
            "pretrain",
            str(team_data),
            "--encoder",
            "mlp",
            "--steps",
            "40",
            "--lr",
            "1000",
            "--warmup",
            "0",
            "--checkpoint-every",
            "20",
            "--out",
            str(out),
            *FAST,
        ],
        capsys,
    )
    assert code == 2 and len(err) == 1
    step = int(re.search(r"pretrain: step (\d+):", err[0]).group(1))
    assert 1 <= step <= 5 and "--lr 1000.0 is too high" in err[0] and "input batch is finite" in err[0]
    assert "no checkpoint was written" in err[0] and last_checkpoint(out) is None
    for row in read_metrics(out):  # nothing non-finite was logged as a number
        assert all(v is None or isinstance(v, str) or np.isfinite(v) for v in row.values())


def test_non_finite_input_names_the_dataset_episode_and_step(nan_data, tmp_path, capsys):
    out = tmp_path / "run"
    code, _, err = _run(
        ["pretrain", str(nan_data), "--encoder", "mlp", "--steps", "30", "--out", str(out), *FAST], capsys
    )
    assert code == 2 and len(err) == 1
    assert f"dataset {nan_data} holds non-finite values" in err[0] and "--lr" not in err[0]
    assert re.search(r"'obs' of episode \d+, step 5\b", err[0]), err[0]


@pytest.mark.parametrize(
    "poison_at, expected",
    [
        (12, r"pretrain: step 13: the loss or gradient norm is NaN or infinite; its input batch is finite"),
        (14, r"pretrain: step 14: non-finite weights \(encoder\.[^)]*\), not checkpointed; its input batch is finite"),
    ],
    ids=["next-loss", "weights"],
)
def test_non_finite_weights_never_replace_a_good_checkpoint(team_data, tmp_path, monkeypatch, poison_at, expected):
    """Weights go to inf after update ``poison_at`` (whose loss and gradient are finite); checkpoints are due every
    7 steps: the one at step 14 is refused, by the next step's loss or by the check of the weights themselves;
    last stays at step 7 with finite weights."""
    real = train_mod.train_step
    calls = []

    def poisoned(model, objective, *args, **kw):
        metrics = real(model, objective, *args, **kw)
        calls.append(1)
        if len(calls) == poison_at:
            with torch.no_grad():
                next(objective.encoder.parameters()).fill_(float("inf"))
        return metrics

    monkeypatch.setattr(train_mod, "train_step", poisoned)
    out = tmp_path / "run"
    cfg = train_mod.PretrainConfig(
        data=team_data,
        out=out,
        steps=21,
        batch=16,
        log_every=100,
        val_every=0,
        checkpoint_every=7,
        keep_checkpoints=0,
        progress=False,
        tensorboard=False,
    )
    cfg.encoder.kind = "mlp"
    with pytest.raises(train_mod.UserError, match=expected) as e:
        train_mod.pretrain(cfg)
    assert str(e.value).endswith(f"{last_checkpoint(out)} is unchanged")
    assert _assert_finite_checkpoint(out) == 7


def test_resume_with_fewer_steps_than_done_is_refused(team_data, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["pretrain", str(team_data), "--encoder", "mlp", "--out", str(out), *FAST]
    code, stdout, _ = _run([*args, "--steps", "10"], capsys)
    assert code == 0
    assert stdout[-1].endswith(f"encoder in {out / 'checkpoints' / 'last'}, metrics in {out / 'metrics.jsonl'}")
    config = (out / "config.json").read_text()
    code, _, err = _run([*args, "--steps", "5", "--resume"], capsys)
    assert code == 2 and len(err) == 1
    assert "--resume --steps 5" in err[0] and "already done 10 steps" in err[0]
    assert (out / "config.json").read_text() == config  # the run directory is untouched
    assert _assert_finite_checkpoint(out) == 10


@pytest.mark.parametrize(
    "flags, expected",
    [
        (["--loss.masked-agents", "9"], "--loss.masked-agents 9: expected 1..4"),
        (["--loss.recon-blocks", "0"], "--loss.recon-blocks 0: expected >= 1"),
        (["--encoder", "mat", "--heads", "3", "--embed-dim", "32"], "--heads 3: must divide --embed-dim 32"),
    ],
)
def test_messages_name_flags(team_data, tmp_path, capsys, flags, expected):
    code, _, err = _run(
        ["pretrain", str(team_data), "--steps", "2", "--out", str(tmp_path / "r"), *flags, *FAST], capsys
    )
    assert code == 2 and len(err) == 1 and expected in err[0], err
