"""The README's main job, end to end, on a tiny budget: collect -> pretrain -> probe -> fine-tune -> eval."""

import json

import pytest

from ma2cl.core.demo import DemoConfig, demo
from ma2cl.core.errors import UserError


def test_demo_pipeline_end_to_end(tmp_path):
    out = tmp_path / "demo"
    res = demo(
        DemoConfig(
            out=out,
            episodes=30,
            episode_steps=24,
            workers=2,
            pretrain_steps=20,
            finetune_steps=960,
            envs=2,
            eval_episodes=1,
        )
    )
    assert set(res["stages"]) == {"collect", "pretrain", "probe", "finetune", "eval"}
    report = json.loads((out / "probe" / "probe.json").read_text())
    assert set(report["encoders"]) == {"pretrain", "random", "raw"}
    assert json.loads((out / "summary.json").read_text())["stages"].keys() == res["stages"].keys()
    assert res["mean_return"] < 0  # drone rewards are negative squared distances
    for run in ("pretrain", "finetune"):
        assert (out / run / "config.json").is_file() and (out / run / "checkpoints" / "last").exists()
    # a rerun replaces its own previous output, but never a directory it did not write
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(UserError, match="not a previous demo"):
        demo(DemoConfig(out=other))
    assert (other / "keep.txt").exists()
