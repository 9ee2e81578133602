"""Linear probes: ridge against theory, shuffled labels, categories, skipped targets, the report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ma2cl.core.cli import main
from ma2cl.core.config import load_json
from ma2cl.core.errors import UserError
from ma2cl.datasets.reader import open_dataset
from ma2cl.datasets.writer import write_dataset
from ma2cl.pretrain.encoders import EncoderConfig
from ma2cl.pretrain.probe import (
    ProbeConfig,
    _featurizers,
    label_category,
    probe,
    random_baselines,
    ridge_probe,
    target_set,
)
from ma2cl.pretrain.synthetic import drone_like_spec, linear_team_episodes
from ma2cl.pretrain.train import PretrainConfig, pretrain

torch.set_num_threads(1)


@pytest.mark.parametrize("sigma", [0.25, 0.5, 1.0])
def test_ridge_r2_matches_the_noise_level(sigma):
    """x = [y + sigma*e, z] M: the best linear R^2 of each unit-variance target is 1 / (1 + sigma^2)."""
    mix = np.random.default_rng(7).normal(size=(7, 7))  # the same mixing for every split

    def make(seed, m):
        r = np.random.default_rng(seed)
        y = r.normal(size=(m, 3))
        return np.concatenate([y + sigma * r.normal(size=y.shape), r.normal(size=(m, 4))], 1) @ mix, y

    (xtr, ytr), (xva, yva), (xte, yte) = make(1, 20000), make(2, 4000), make(3, 20000)
    res = ridge_probe(xtr, ytr, xva, yva, xte, yte)
    np.testing.assert_allclose(res["r2"], 1.0 / (1.0 + sigma**2), atol=0.015)
    np.testing.assert_allclose(res["mse"], sigma**2 / (1 + sigma**2), atol=0.02)


def test_shuffled_labels_give_no_r2():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6000, 16))
    y = x[:, :3] @ rng.normal(size=(3, 3))
    y_shuffled = y[rng.permutation(len(y))]
    res = ridge_probe(x[:4000], y_shuffled[:4000], x[4000:4500], y_shuffled[4000:4500], x[4500:], y_shuffled[4500:])
    assert (res["r2"] <= 0.05).all()
    assert (ridge_probe(x[:4000], y[:4000], x[4000:4500], y[4000:4500], x[4500:], y[4500:])["r2"] > 0.99).all()


def test_label_categories_by_declared_axis_and_name():
    spec = drone_like_spec(n_agents=4, constant_label=True)
    assert label_category("position", 0) == "own"
    assert label_category("teammates_rel_position", 0) == "teammates"
    assert label_category("ball", None) == "global"
    assert label_category("teammates_mean", None) == "global"
    ts = target_set(spec)
    assert ts.names[:3] == ["position/0", "position/1", "position/2"]
    assert ts.categories.count("teammates") == 9 and ts.categories.count("own") == 6 + 1
    assert ts.categories.count("global") == spec.global_state_size


@pytest.fixture(scope="module")
def probe_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("probe") / "team"
    spec = drone_like_spec(n_agents=3, constant_label=True)
    write_dataset(path, spec, linear_team_episodes(spec, 40, 50, noise=0.5, seed=0, signature=0.0))
    return path


def test_probe_end_to_end_report(probe_data, tmp_path, capsys):
    run = tmp_path / "enc"
    pretrain(
        PretrainConfig(
            data=probe_data,
            out=run,
            encoder=EncoderConfig(kind="mat"),
            steps=5,
            batch=16,
            progress=False,
            tensorboard=False,
            val_every=0,
        )
    )
    out = tmp_path / "report"
    capsys.readouterr()  # the pretraining job's own lines
    with pytest.raises(SystemExit) as e:
        main(
            [
                "probe",
                str(run),
                "--data",
                str(probe_data),
                "--baseline",
                "random",
                "--baseline",
                "raw",
                "--out",
                str(out),
                "--json",
            ]
        )
    assert e.value.code == 0
    report = json.loads((out / "probe.json").read_text())
    printed = capsys.readouterr()
    assert json.loads(printed.out) == report  # --json: stdout is the report alone
    assert f"report in {out / 'probe.json'}" in printed.err  # where the output went
    assert set(report["encoders"]) == {"enc", "random", "raw"}
    assert report["skipped"] == ["constant/0"]
    raw = report["encoders"]["raw"]
    # raw obs = [position + 0.5 e, velocity + 0.5 e'] M: R^2 of own targets = 1 / (1 + 0.25)
    for t in ("position/0", "velocity/2"):
        assert raw["targets"][t]["r2"] == pytest.approx(0.8, abs=0.05)
    assert set(raw["categories"]) == {"own", "teammates", "global", "teammates_beyond_own"}
    assert raw["mean"] == pytest.approx(np.mean([raw["categories"][c] for c in ("own", "teammates", "global")]))
    # the raw observation adds nothing beyond itself; only the team (mat) encoders get a held-out-agent probe
    assert abs(raw["categories"]["teammates_beyond_own"]) < 0.01
    assert "held_out_agent" in report["encoders"]["enc"] and "held_out_agent" not in raw
    assert (out / "probe.md").read_text().count("|") > 10 and (out / "probe.png").stat().st_size > 1000
    ds = open_dataset(probe_data)
    assert sum(report["episodes"].values()) == ds.n_episodes
    assert report["rows"]["test"] == int(ds.episode_length[ds.split("test")].sum()) * 3
    saved = load_json(ProbeConfig, out / "config.json")  # the resolved job, loadable with --config
    assert list(saved.baseline) == ["random", "raw"] and Path(saved.data) == probe_data and saved.json


def test_each_architecture_has_its_random_init_baseline(probe_data, tmp_path):
    """--baseline random: one random-init copy per distinct encoder architecture, each from --seed."""
    from ma2cl.pretrain.encoders import build_encoder, encoder_from_description

    spec = open_dataset(probe_data).spec
    runs = {name: tmp_path / name for name in "abc"}
    for name, kind in zip("abc", ("mlp", "mat", "mlp")):
        pretrain(
            PretrainConfig(
                data=probe_data,
                out=runs[name],
                encoder=EncoderConfig(kind=kind),
                steps=1,
                batch=8,
                progress=False,
                tensorboard=False,
                val_every=0,
            )
        )
    names = random_baselines([build_encoder(EncoderConfig(kind=k), spec).describe() for k in ("mat", "mlp", "mat")])
    assert [(n, d["config"]["kind"]) for n, d in names.items()] == [("random", "mat"), ("random-mlp", "mlp")]
    cfg = ProbeConfig(data=probe_data, encoders=tuple(runs.values()), baseline=("random",), seed=3, device="cpu")
    feats = _featurizers(cfg, spec, torch.device("cpu"))
    assert list(feats) == ["a", "b", "c", "random", "random-mat"]
    for name, run in [("random", "a"), ("random-mat", "b")]:
        assert feats[name].cfg == feats[run].cfg
        torch.manual_seed(3)
        fresh = encoder_from_description(feats[run].describe())
        assert all(torch.equal(x, y) for x, y in zip(feats[name].state_dict().values(), fresh.state_dict().values()))


def test_splits_are_disjoint(probe_data):
    ds = open_dataset(probe_data)
    tr, va, te = (set(ds.split(s).tolist()) for s in ("train", "val", "test"))
    assert not (tr & va or tr & te or va & te) and len(tr | va | te) == ds.n_episodes


def test_probe_errors(probe_data):
    with pytest.raises(UserError, match="random needs an encoder"):
        probe(ProbeConfig(data=probe_data, baseline=("random",)))
    with pytest.raises(UserError, match="at least one encoder"):
        probe(ProbeConfig(data=probe_data))
