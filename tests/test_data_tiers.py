"""Datasets of known quality: ``finetune --log-dataset`` (the replay tier: content, crash, resume), the
behaviour policy and mean return every dataset records (``info --json``), ``collect --policy
RUN/checkpoints/STEP`` and the checkpoint picker of ``ma2cl tiers``."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_runs import TINY_FINETUNE

from ma2cl.collect.collector import CollectConfig, collect
from ma2cl.collect.registry import EnvConfig, MamujocoOptions, make_env
from ma2cl.core.cli import main
from ma2cl.core.config import load_json, parse, save_json
from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import read_json
from ma2cl.core.runs import checkpoint_dir, checkpoint_returns, read_metrics
from ma2cl.datasets.reader import open_dataset
from ma2cl.datasets.writer import write_dataset
from ma2cl.finetune.tiers import collect_command, pick_tiers
from ma2cl.finetune.train import FinetuneConfig, finetune

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def tiny(out: Path, log: Path | None, episode_steps: int, **kw) -> FinetuneConfig:
    """Updates of 2 envs x 8 steps on HalfCheetah-2x3 (as tests/test_finetune_jobs.py's tiny runs)."""
    env = EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=episode_steps)
    return FinetuneConfig(**{**TINY_FINETUNE, "env": env, "out": out, "log_dataset": log, **kw})


def info_json(path: Path, capsys) -> dict:
    capsys.readouterr()  # (what the jobs before printed)
    with pytest.raises(SystemExit) as e:
        main(["info", str(path), "--json"])
    assert e.value.code == 0
    return json.loads(capsys.readouterr().out)


def last_state(run: Path) -> dict:
    return read_json(run / "checkpoints" / "last" / "training_state" / "state.json")


def assert_replays(ds, env_options: EnvConfig, positions) -> None:
    """Episode ``e``: ``env.reset(seed)`` and the stored actions give the stored observations and rewards."""
    env = make_env(env_options)
    for e in positions:
        ep = np.array([e])
        obs, actions, reward = ds.read("obs", ep), ds.read("actions", ep), ds.read("reward", ep)
        step = env.reset(int(ds.episode_seed[e]))
        np.testing.assert_array_equal(step.obs, obs[0])
        for t in range(len(actions)):
            step = env.step(actions[t])
            assert step.reward == pytest.approx(reward[t], rel=1e-6)
            if t + 1 < len(actions):
                np.testing.assert_array_equal(step.obs, obs[t + 1])
        assert step.terminated or step.truncated
    env.close()


def test_log_dataset_holds_the_finished_episodes_as_executed(tmp_path, capsys):
    """Episodes of 5 steps, rollouts of 8: episodes straddle rollouts; each env's last, unfinished one is dropped."""
    cfg = tiny(tmp_path / "run", tmp_path / "replay", episode_steps=5)
    run = finetune(cfg)
    ended = capsys.readouterr().out.strip().splitlines()[-1]
    finished = sum(last_state(run)["episodes"])
    assert finished == 6  # 16 steps per environment: 3 whole episodes each
    assert ended.startswith(f"finetune: --log-dataset {tmp_path / 'replay'}: 6 episodes, mean return ")
    assert ended.endswith("(2 episodes still running at the end are not stored)")
    s = info_json(tmp_path / "replay", capsys)
    assert s["episodes"] == finished and s["steps"] == 5 * finished
    ds = open_dataset(tmp_path / "replay")
    np.testing.assert_array_equal(ds.episode_index, np.arange(finished))
    assert len(set(ds.episode_seed.tolist())) == finished
    actions = ds.read("actions")
    assert np.abs(actions).max() <= 1.0 and (np.abs(actions) == 1.0).any()  # clipped, as executed
    per_episode = [ds.read("reward", np.array([e])).astype(np.float64).sum() for e in range(finished)]
    mean = float(np.mean(per_episode))
    assert s["behaviour"]["mean_return"] == pytest.approx(mean)
    assert s["behaviour"]["policy"] == {"name": "replay", "run": str(run.resolve()), "algo": "mappo", "seed": 0}
    assert ds.meta["mean_return"] == pytest.approx(mean) and ds.meta["mean_return_episodes"] == finished
    assert ds.read("truncated").sum() == finished
    assert_replays(ds, cfg.env, [0, 3, 5])  # env 1's first one straddles the first two rollouts
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["info", str(tmp_path / "replay")])
    assert f"behaviour: replay ({run.resolve()}, algo mappo, seed 0), mean return {mean:.4g}" in capsys.readouterr().out
    assert not (tmp_path / "replay" / ".lock").exists()


KILL_AT_UPDATE = """
import os, signal, sys
from ma2cl.core.config import load_json
import ma2cl.finetune.train as train
calls = []
real = train.Learner.update
def update(self, buf):
    calls.append(1)
    if len(calls) == int(sys.argv[2]):
        os.kill(os.getpid(), signal.SIGKILL)
    return real(self, buf)
train.Learner.update = update
train.finetune(load_json(train.FinetuneConfig, sys.argv[1]))
"""


def test_sigkill_leaves_a_readable_dataset_and_resume_equals_a_straight_run(tmp_path, capsys):
    """Episodes of 16 steps, checkpoint after update 2 (16 steps per env: aligned). Killed (SIGKILL) in update 4,
    after the rollout in which 2 more episodes were committed: they are retracted on --resume and collected
    again, so the dataset equals that of a run that was never interrupted."""
    kw = dict(episode_steps=16, steps=64, checkpoint_every=32)
    straight = finetune(tiny(tmp_path / "straight", tmp_path / "straight-data", **kw))
    cfg = tiny(tmp_path / "run", tmp_path / "data", **kw)
    save_json(cfg, tmp_path / "cfg.json")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.run([sys.executable, "-c", KILL_AT_UPDATE, str(tmp_path / "cfg.json"), "4"], env=env, cwd=ROOT)
    assert p.returncode == -signal.SIGKILL
    killed = info_json(tmp_path / "data", capsys)
    assert killed["episodes"] == 4 and killed["steps"] == 64  # 32 steps per env, all committed
    assert last_state(tmp_path / "run")["env_steps"] == 32
    finetune(tiny(tmp_path / "run", tmp_path / "data", resume=True, **kw))
    a, b = open_dataset(tmp_path / "straight-data"), open_dataset(tmp_path / "data")
    assert [s.name for s in b.shards] == ["shard-00-000.h5", "shard-01-000.h5"]
    assert b.shard_limits == {"shard-00-000.h5": 2}  # the episodes after the checkpoint, retracted
    np.testing.assert_array_equal(b.episode_index, np.arange(4))
    for field in ("obs", "actions", "reward", "truncated", "global_state", "labels/root_pos"):
        np.testing.assert_array_equal(a.read(field), b.read(field), err_msg=field)
    np.testing.assert_array_equal(a.episode_seed, b.episode_seed)
    resumed = info_json(tmp_path / "data", capsys)
    assert resumed["behaviour"]["mean_return"] == pytest.approx(float(a.episode_return.mean()))
    assert [x["from_step"] for x in b.meta["replay"]["attempts"]] == [0, 32]
    assert last_state(straight)["env_steps"] == last_state(tmp_path / "run")["env_steps"] == 64


def test_interrupt_mid_episode_then_resume_has_no_duplicates(tmp_path, monkeypatch, capsys):
    """Ctrl-C in update 4; the checkpoint (step 32: 16 steps per env) is mid-episode (episodes of 5 steps), so the
    resumed environments restart their episodes: the dataset keeps the 6 episodes finished by the checkpoint,
    retracts the 6 finished after it, and holds only whole, replayable episodes."""
    import ma2cl.finetune.train as train

    kw = dict(episode_steps=5, steps=64, checkpoint_every=32)
    real, calls = train.Learner.update, []

    def interrupted(self, buf):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(self, buf)

    monkeypatch.setattr(train.Learner, "update", interrupted)
    with pytest.raises(KeyboardInterrupt):
        finetune(tiny(tmp_path / "run", tmp_path / "data", **kw))
    monkeypatch.setattr(train.Learner, "update", real)
    assert info_json(tmp_path / "data", capsys)["episodes"] == 12  # 32 steps per env: 6 episodes each, of which
    assert sum(last_state(tmp_path / "run")["episodes"]) == 6  # 3 each ended by the checkpoint
    cfg = tiny(tmp_path / "run", tmp_path / "data", resume=True, **kw)
    finetune(cfg)
    ds = open_dataset(tmp_path / "data")
    finished = sum(last_state(tmp_path / "run")["episodes"])
    np.testing.assert_array_equal(ds.episode_index, np.arange(finished))
    assert finished == ds.n_episodes == 12 and ds.n_steps == 5 * finished  # (16 + 16 steps per env after it)
    assert len(set(ds.episode_seed.tolist())) == finished
    assert ds.shard_limits == {"shard-00-000.h5": 6}
    assert_replays(ds, cfg.env, [5, 6, 11])  # the last before the checkpoint, the first and last after it
    assert info_json(tmp_path / "data", capsys)["behaviour"]["mean_return"] == pytest.approx(ds.episode_return.mean())


def test_log_dataset_refuses_unusable_directories(tmp_path):
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(UserError, match="--log-dataset .*is not empty"):
        finetune(tiny(tmp_path / "run", tmp_path / "other", 8))
    with pytest.raises(UserError, match="is the run's --out"):
        finetune(tiny(tmp_path / "run", tmp_path / "run", 8))
    with pytest.raises(UserError, match="holds the run's --out"):
        finetune(tiny(tmp_path / "new" / "run", tmp_path / "new", 8))
    assert not (tmp_path / "run").exists()  # refused before the run directory was made
    spec = make_env(EnvConfig(env="mamujoco/HalfCheetah-2x3", episode_steps=8)).spec
    write_dataset(tmp_path / "random", spec, [], meta={"policy": {"name": "random"}})
    with pytest.raises(UserError, match="already holds a dataset"):
        finetune(tiny(tmp_path / "run", tmp_path / "random", 8))
    run = finetune(tiny(tmp_path / "run", tmp_path / "data", 8, checkpoint_every=16, steps=16))
    os.replace(tmp_path / "data", tmp_path / "data-moved")
    os.replace(tmp_path / "random", tmp_path / "data")  # another dataset where the run logs
    with pytest.raises(UserError, match="holds another dataset"):
        finetune(tiny(run, tmp_path / "data", 8, checkpoint_every=16, steps=32, resume=True))
    os.replace(tmp_path / "data", tmp_path / "random")  # none
    with pytest.raises(UserError, match="holds no dataset, but the run resumes from env step 16"):
        finetune(tiny(run, tmp_path / "data", 8, checkpoint_every=16, steps=32, resume=True))


def test_collect_from_one_checkpoint_records_it(tmp_path, capsys):
    """``collect --policy RUN/checkpoints/STEP`` loads that checkpoint and records it; ``--policy RUN`` the last."""
    run = finetune(tiny(tmp_path / "run", None, 8, checkpoint_every=16))
    env = MamujocoOptions(env="mamujoco/HalfCheetah-2x3", episode_steps=8)

    def collect_from(policy: Path, out: str, **kw) -> dict:
        kw = {"episodes": 2, "workers": 0, "seed": 3, "deterministic": True, "progress": False, **kw}
        collect(CollectConfig(env=env, policy=str(policy), out=tmp_path / out, **kw))
        return info_json(tmp_path / out, capsys)

    early = collect_from(run / "checkpoints" / "000000016", "early")
    last = collect_from(run, "last")
    pinned = collect_from(run / "checkpoints" / "000000032", "pinned")
    policy = early["behaviour"]["policy"]
    assert policy["name"] == "run" and policy["step"] == 16 and policy["run_dir"] == str(run.resolve())
    assert policy["checkpoint"] == str((run / "checkpoints" / "000000016").resolve())
    assert last["behaviour"]["policy"]["step"] == pinned["behaviour"]["policy"]["step"] == 32
    actions = {name: open_dataset(tmp_path / name).read("actions") for name in ("early", "last", "pinned")}
    np.testing.assert_array_equal(actions["last"], actions["pinned"])
    assert not np.array_equal(actions["early"], actions["last"])
    plain = collect_from(run / "checkpoints" / "16", "plain")  # the step as a plain number: the same checkpoint
    assert plain["behaviour"]["policy"]["checkpoint"] == policy["checkpoint"]
    np.testing.assert_array_equal(open_dataset(tmp_path / "plain").read("actions"), actions["early"])
    ds = open_dataset(tmp_path / "early")
    assert early["behaviour"]["mean_return"] == pytest.approx(ds.read("reward").astype(np.float64).sum() / 2)
    assert ds.meta["mean_return"] == pytest.approx(early["behaviour"]["mean_return"])
    # a --resume whose RUN now means another checkpoint is refused (the dataset would mix two policies)
    link = run / "checkpoints" / "last"
    link.unlink()
    link.symlink_to("000000016")
    with pytest.raises(UserError, match="another behaviour policy.*pass --policy .*000000032"):
        collect_from(run, "last", episodes=3, resume=True)


def test_datasets_without_behaviour_fields_report_it_from_the_data(tmp_path, capsys):
    from ma2cl.pretrain.synthetic import drone_like_spec, linear_team_episodes

    spec = drone_like_spec(n_agents=2)
    episodes = list(linear_team_episodes(spec, 3, 6, noise=0.1, seed=0))
    write_dataset(tmp_path / "old", spec, episodes)  # a manifest with no policy and no mean return
    s = info_json(tmp_path / "old", capsys)
    expected = np.mean([e.reward.astype(np.float64).sum() for e in episodes])
    assert s["behaviour"] == {"policy": None, "mean_return": pytest.approx(expected)}
    with pytest.raises(SystemExit):
        main(["info", str(tmp_path / "old")])
    assert f"behaviour: policy unknown (not recorded), mean return {expected:.4g}" in capsys.readouterr().out


def synthetic_run(path: Path, evals: dict[int, float], checkpoints: list[int]) -> Path:
    """A run directory with ``checkpoints/<step>/`` folders and eval/mean_return rows at ``evals``' steps."""
    for step in checkpoints:
        (path / "checkpoints" / f"{step:09d}").mkdir(parents=True)
    rows = [{"step": s, "train/policy_loss": 0.1} for s in range(100, 600, 50)]
    rows += [{"step": s, "eval/mean_return": r, "eval/std_return": 1.0} for s, r in evals.items()]
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in sorted(rows, key=lambda r: r["step"])))
    save_json(tiny(path, None, 8), path / "config.json")
    return path


def test_tier_picker_normalises_by_the_random_return(tmp_path, capsys):
    # step 250 has no evaluation at its step; step 450's evaluation has no checkpoint
    evals = {100: 10.0, 200: 40.0, 240: 55.0, 300: 70.0, 400: 100.0, 450: 200.0, 500: 95.0}
    run = synthetic_run(tmp_path / "run", evals, [100, 200, 250, 300, 400, 500])
    listed = checkpoint_returns(run)
    assert [(c["step"], c["eval_return"]) for c in listed] == [
        (100, 10.0),
        (200, 40.0),
        (250, None),
        (300, 70.0),
        (400, 100.0),
        (500, 95.0),
    ]
    # --policy RUN/checkpoints/best names the same checkpoint as the expert pick
    assert checkpoint_dir(run / "checkpoints" / "best") == run / "checkpoints" / "000000400"
    unrated = synthetic_run(tmp_path / "unrated", {}, [100, 200])
    with pytest.raises(UserError, match=r"unrated/checkpoints/best: no checkpoint has an evaluation"):
        checkpoint_dir(unrated / "checkpoints" / "best")
    plain = pick_tiers(listed, 0.33)  # scores R / 100: 0.1, 0.4, 0.7, 1.0, 0.95
    assert plain["expert"]["step"] == 400 and plain["medium"]["step"] == 200
    normalised = pick_tiers(listed, 0.33, random_return=-20.0)  # (R + 20) / 120: 0.25, 0.5, 0.75, 1.0
    assert normalised["medium"]["step"] == 100 and normalised["medium"]["score"] == pytest.approx(0.25)
    assert pick_tiers(listed, 0.7)["medium"]["step"] == 300
    with pytest.raises(UserError, match="not above it"):
        pick_tiers(listed, 0.33, random_return=100.0)
    with pytest.raises(UserError, match="--eval-every"):
        pick_tiers([c for c in listed if c["eval_return"] is None])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["tiers", str(run), "--random-return", "-20", "--json"])
    assert e.value.code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["medium"]["checkpoint"] == str(run / "checkpoints" / "000000100")
    assert out["expert"]["checkpoint"] == str(run / "checkpoints" / "000000400")
    # the printed command collects from that checkpoint, in the run's environment
    args = shlex.split(out["medium"]["collect"])
    assert args[:2] == ["ma2cl", "collect"]
    collect_cfg = parse(CollectConfig, args[2:], prog="ma2cl collect")
    assert collect_cfg.policy == out["medium"]["checkpoint"]
    assert collect_cfg.env == load_json(FinetuneConfig, run / "config.json").env
    assert collect_command(run, "X", "medium").endswith("--policy X --episodes 100 --out data/medium")


def test_retracted_episodes_are_not_read(tmp_path):
    """``retract_episodes`` lowers ``shard_limits``; readers use only the first episodes of such shards."""
    from ma2cl.datasets.writer import ShardWriter, retract_episodes, shard_name, write_manifest
    from ma2cl.pretrain.synthetic import drone_like_spec, linear_team_episodes

    spec = drone_like_spec(n_agents=2)
    episodes = list(linear_team_episodes(spec, 5, 6, noise=0.1, seed=1))
    path = tmp_path / "d"
    write_manifest(path, spec, {"policy": {"name": "random"}})
    for attempt, indices in ((0, [0, 1, 2]), (1, [3, 4])):
        with ShardWriter(path / shard_name(attempt, 0), spec) as w:
            for i in indices:
                w.append(episodes[i], i)
    assert retract_episodes(path, 2) == 2
    ds = open_dataset(path)
    assert ds.shard_limits == {"shard-00-000.h5": 2, "shard-01-000.h5": 0}
    np.testing.assert_array_equal(ds.episode_index, [0, 1])
    np.testing.assert_array_equal(ds.read("obs"), np.concatenate([episodes[0].obs, episodes[1].obs]))
    assert ds.meta["mean_return"] == pytest.approx(np.mean([episodes[i].episode_return for i in (0, 1)]))
    assert ds.meta["policy"] == {"name": "random"}
    manifest = read_json(path / "manifest.json")
    manifest["shard_limits"] = {"shard-00-000.h5": -1}
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(UserError, match="field 'shard_limits'"):
        open_dataset(path)


def test_every_checkpoint_is_evaluated_when_eval_every_divides_checkpoint_every(tmp_path):
    """Evaluations fall at the first update at or past each multiple of --eval-every, so with 16 steps per update
    and --eval-every 24 dividing --checkpoint-every 48, the checkpoints at 48 and 96 both have their evaluation
    (counting steps since the last evaluation would put them at 32, 64, 96 and leave 48 unrated)."""
    run = finetune(tiny(tmp_path / "run", None, 8, steps=96, eval_every=24, checkpoint_every=48, final_eval=False))
    evals = [r["step"] for r in read_metrics(run) if "eval/mean_return" in r]
    assert evals == [32, 48, 80, 96]
    listed = checkpoint_returns(run)
    assert [c["step"] for c in listed] == [48, 96] and all(c["eval_return"] is not None for c in listed)
