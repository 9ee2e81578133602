"""The environment API: a family registered from outside the library, per-family options on the
command line and in Python (``ma2cl.make_env``), saved configs, the TeamEnv guards and the
behaviour-policy protocol."""

from __future__ import annotations

import inspect
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pytest
import tyro

import ma2cl
from ma2cl.collect import registry
from ma2cl.collect.collector import CollectConfig, collect
from ma2cl.collect.options import EnvOptions
from ma2cl.collect.policies import POLICIES, BehaviourPolicy, RandomPolicy, ZeroPolicy, register_policy, run_loader
from ma2cl.collect.registry import DronesOptions, MamujocoOptions, make_env, options_from_json, register_family
from ma2cl.core.cli import main
from ma2cl.core.config import from_dict, parse, to_dict
from ma2cl.core.env import TeamEnv, TeamSpec, TeamStep
from ma2cl.core.errors import UserError
from ma2cl.core.seeds import collection_episode_seed
from ma2cl.datasets.reader import open_dataset

# ----------------------------------------------------------------------------- a toy family


@dataclass
class ToyOptions(EnvOptions):
    """toy/line and toy/ring: agents on a line, each moved by its action."""

    env: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="ENV")] = "toy/line"
    """Environment id: toy/line or toy/ring."""
    agents: int = 2
    """Number of agents."""
    speed: float = 0.5
    """Distance moved per unit of action."""
    start: Literal["zero", "random"] = "zero"
    """Start positions: all at 0, or uniform in [-1, 1] from the reset seed."""


class ToyEnv(TeamEnv):
    """obs [N, 1] float32 = position; position += speed * action; reward -sum |position|."""

    def __init__(self, cfg: ToyOptions):
        n, self.cfg = cfg.agents, cfg
        steps = cfg.episode_steps or 5
        self.spec = TeamSpec(
            env_id=cfg.env,
            n_agents=n,
            obs_kind="state",
            obs_shape=(1,),
            obs_dtype="float32",
            obs_valid_size=(1,) * n,
            act_kind="continuous",
            act_size=1,
            act_valid_size=(1,) * n,
            global_state_size=n,
            labels={"position": (n, 1)},
            control_hz=10.0,
            max_steps=steps,
            options={**to_dict(cfg), "episode_steps": steps},
            label_agent_axis={"position": 0},
        )
        self.pos, self.t, self.closed = np.zeros((n, 1), np.float32), 0, False

    def _observe(self, reward: float) -> TeamStep:
        obs = self.pos.copy()
        return TeamStep(obs, obs.reshape(-1), {"position": obs}, reward, False, self.t >= self.spec.max_steps)

    def _reset(self, seed):
        rng = np.random.default_rng(seed)
        self.pos = (
            rng.uniform(-1, 1, self.pos.shape) if self.cfg.start == "random" else np.zeros(self.pos.shape)
        ).astype(np.float32)
        self.t = 0
        return self._observe(0.0)

    def _step(self, actions):
        self.pos = self.pos + np.float32(self.cfg.speed) * self.check_actions(actions)
        self.t += 1
        return self._observe(-float(np.abs(self.pos).sum()))

    def _close(self):
        self.closed = True


@pytest.fixture
def toy():
    """The toy family registered for one test (as a user module would at import), then removed."""
    register_family("toy", ToyOptions, make=ToyEnv, ids=lambda: ["toy/line", "toy/ring"])
    yield
    registry.FAMILIES.pop("toy")


def _run(args: list[str], capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as e:
        main(args)
    out, err = capsys.readouterr()
    return e.value.code, out, err


# ----------------------------------------------------------------------------- a new family end to end


def test_a_family_registered_outside_the_library_collects_a_dataset(toy, tmp_path):
    opts = ToyOptions("toy/ring", agents=3, speed=0.25, start="random", episode_steps=6)
    result = collect(
        CollectConfig(env=opts, policy="random", episodes=3, workers=0, seed=4, out=tmp_path / "ds", progress=False)
    )
    assert result["episodes"] == 3 and result["steps"] == 18 and result["workers"][0]["steps"] == 18
    ds = open_dataset(tmp_path / "ds")
    assert ds.n_episodes == 3 and ds.spec.n_agents == 3 and ds.spec.env_id == "toy/ring"
    np.testing.assert_array_equal(ds.episode_seed, [collection_episode_seed(4, e) for e in range(3)])
    obs, actions = ds.read("obs"), ds.read("actions")
    assert obs.shape == (18, 3, 1) and actions.shape == (18, 3, 1)
    for e in range(3):  # the stored steps follow the toy's dynamics from its seeded start
        o, a = obs[6 * e : 6 * e + 6], actions[6 * e : 6 * e + 6]
        start = np.random.default_rng(collection_episode_seed(4, e)).uniform(-1, 1, (3, 1)).astype(np.float32)
        np.testing.assert_array_equal(o[0], start)
        np.testing.assert_array_equal(o[1:], o[:-1] + np.float32(0.25) * a[:-1])
    np.testing.assert_array_equal(ds.read("labels/position"), obs)
    # the manifest's options rebuild the same environment
    rebuilt = make_env(options_from_json(ds.meta["env_options"]))
    assert rebuilt.spec == ds.spec and isinstance(rebuilt, ToyEnv)


def test_a_registered_family_gets_its_options_on_the_command_line(toy, tmp_path, capsys):
    code, out, _ = _run(["collect", "toy/line", "--help"], capsys)
    assert code == 0 and "--speed" in out and "--start {zero,random}" in out and "--agent-obsk" not in out
    code, _, err = _run(
        [
            "collect",
            "toy/line",
            "--agents",
            "4",
            "--speed",
            "0.1",
            "--episode-steps",
            "3",
            "--policy",
            "zero",
            "--episodes",
            "2",
            "--workers",
            "0",
            "--out",
            str(tmp_path / "d"),
            "--no-progress",
        ],
        capsys,
    )
    assert code == 0, err
    ds = open_dataset(tmp_path / "d")
    assert ds.spec.n_agents == 4 and ds.meta["env_options"]["speed"] == 0.1 and ds.n_steps == 6
    code, _, err = _run(["collect", "toy/line", "--obs", "rgb"], capsys)
    assert code == 2 and err == "ma2cl: error: --obs is an option of drones/... environments, not of toy/line\n"
    assert "toy/line" in ma2cl.env_ids() and ma2cl.make_env("toy/ring", agents=5).spec.n_agents == 5


def test_a_registered_policy_is_a_policy_choice(toy, tmp_path):
    class Constant:
        def __init__(self, spec):
            self.spec = spec

        def reset(self, step, seed=None):
            self.value = 0.5 if seed is None else (seed % 3 - 1) / 2

        def act(self, step):
            return np.full((self.spec.n_agents, 1), self.value, np.float32)

        def describe(self):
            return {"name": "constant"}

    register_policy("constant", lambda spec, noise, deterministic: Constant(spec))
    try:
        collect(
            CollectConfig(
                env=ToyOptions(episode_steps=2),
                policy="constant",
                episodes=2,
                workers=0,
                out=tmp_path / "c",
                progress=False,
            )
        )
    finally:
        POLICIES.pop("constant")
    ds = open_dataset(tmp_path / "c")
    assert ds.meta["policy"] == {"name": "constant"}
    expected = [(collection_episode_seed(0, e) % 3 - 1) / 2 for e in range(2)]
    np.testing.assert_array_equal(ds.read("actions")[:, 0, 0], np.repeat(np.float32(expected), 2))


# ----------------------------------------------------------------------------- options of another family


@pytest.mark.parametrize(
    "args,line",
    [
        (
            ["collect", "mamujoco/HalfCheetah-2x3", "--agents", "3"],
            "--agents is an option of drones/... environments, not of mamujoco/HalfCheetah-2x3",
        ),
        (
            ["collect", "drones/flock", "--agent-obsk", "3"],
            "--agent-obsk is an option of mamujoco/... environments, not of drones/flock",
        ),
        (
            ["collect", "--episodes", "3", "drones/flock", "--no-agent-id"],
            "--no-agent-id is an option of mamujoco/... environments, not of drones/flock",
        ),
        (
            ["finetune", "mamujoco/HalfCheetah-6x1", "--agent-obsk", "1", "--obs=rgb"],
            "--obs is an option of drones/... environments, not of mamujoco/HalfCheetah-6x1",
        ),
        (
            ["collect", "--agent-obsk", "2"],  # no id: the default environment, drones/flock
            "--agent-obsk is an option of mamujoco/... environments, not of drones/flock",
        ),
        (["collect", "nowhere/x"], "unknown environment id 'nowhere/x'"),
    ],
)
def test_an_option_of_another_family_exits_2_with_one_line(args, line, capsys, tmp_path):
    code, out, err = _run([*args, "--out", str(tmp_path / "never")], capsys)
    assert code == 2 and err.count("\n") == 1 and err.startswith("ma2cl: error: " + line), err
    assert not (tmp_path / "never").exists()


def test_help_shows_the_options_of_the_ids_family(capsys):
    _, mamujoco, _ = _run(["collect", "mamujoco/HalfCheetah-2x3", "--help"], capsys)
    _, drones, _ = _run(["finetune", "drones/flock", "--help"], capsys)
    assert "--agent-obsk" in mamujoco and "--obs-norm" in mamujoco and "--agents" not in mamujoco
    assert "--agents" in drones and "--rgb-fourth" in drones and "--agent-obsk" not in drones


def test_documented_command_lines_parse_into_their_familys_options():
    from ma2cl.finetune.train import FinetuneConfig

    cfg = parse(
        CollectConfig,
        "drones/flock --obs rgb --act pid --agents 4 --episode-steps 0 --policy scripted --out d".split(),
        prog="ma2cl collect",
    )
    assert cfg.env == DronesOptions("drones/flock", obs="rgb", act="pid", agents=4) and cfg.policy == "scripted"
    cfg = parse(
        FinetuneConfig,
        "mamujoco/HalfCheetah-6x1 --agent-obsk 1 --no-agent-id --algo mat".split(),
        prog="ma2cl finetune",
    )
    assert cfg.env == MamujocoOptions("mamujoco/HalfCheetah-6x1", agent_obsk=1, agent_id=False)
    assert cfg.algo == "mat"
    # a flag value that looks like an id is not taken for the id
    cfg = parse(CollectConfig, ["--out", "mamujoco/data", "drones/leader_follower", "--agents", "3"], prog="c")
    assert cfg.env == DronesOptions("drones/leader_follower", agents=3) and cfg.out == Path("mamujoco/data")


# ----------------------------------------------------------------------------- saved configs


def _flat(env: str, **changes) -> dict:
    """The env field of a config.json written when one flat options class served every family."""
    flat = {**to_dict(DronesOptions()), **to_dict(MamujocoOptions()), "env": env}
    return {**flat, **changes}


def test_saved_flat_configs_load_as_the_familys_options(tmp_path):
    saved = to_dict(CollectConfig(policy="zero", episodes=7))
    saved["env"] = _flat("mamujoco/Hopper-3x1", agent_obsk=2, episode_steps=30)
    cfg = from_dict(CollectConfig, saved)
    assert cfg.env == MamujocoOptions("mamujoco/Hopper-3x1", agent_obsk=2, episode_steps=30)
    assert cfg.policy == "zero" and cfg.episodes == 7
    with pytest.raises(
        UserError,
        match=r"config: field 'env': field 'agents': agents is an option of drones/\.\.\. "
        r"environments, not of mamujoco/Hopper-3x1",
    ):
        from_dict(CollectConfig, {**saved, "env": _flat("mamujoco/Hopper-3x1", agents=7)})
    drones = DronesOptions("drones/leader_follower", agents=3)
    assert options_from_json(_flat("drones/leader_follower", agents=3)) == drones
    with pytest.raises(UserError, match="--obs 'depth': expected one of kin, rgb"):
        options_from_json(_flat("drones/flock", obs="depth"))
    # --config keeps the saved family's options; an id of another family on the command line switches
    path = tmp_path / "config.json"
    path.write_text(json.dumps(saved))
    again = parse(CollectConfig, ["--config", str(path), "--agent-obsk", "0"], prog="c")
    assert again.env == MamujocoOptions("mamujoco/Hopper-3x1", agent_obsk=0, episode_steps=30)
    other = parse(CollectConfig, ["--config", str(path), "drones/flock", "--agents", "3"], prog="c")
    assert other.env == DronesOptions("drones/flock", agents=3) and other.episodes == 7


# ----------------------------------------------------------------------------- ma2cl.make_env


def test_make_env_builds_by_id_and_checks_keywords_as_the_command_line_does():
    env = ma2cl.make_env("drones/flock", obs="kin", act="rpm", agents=4)
    assert isinstance(env, TeamEnv)
    assert (env.spec.n_agents, env.spec.obs_shape, env.spec.act_size, env.spec.options["act"]) == (4, (12,), 4, "rpm")
    env.close()
    ids = ma2cl.env_ids()
    assert {"drones/flock", "drones/leader_follower", "mamujoco/HalfCheetah-6x1"} <= set(ids)
    for kw, match in [
        (dict(agent_obsk=2), r"^agent_obsk is an option of mamujoco/\.\.\. environments, not of drones/flock$"),
        (dict(obs="depth"), r"^--obs 'depth': expected one of kin, rgb \(drones/flock\)$"),
        (dict(random_init="yes"), r"^--random-init 'yes': expected true or false"),
        (dict(agnets=4), r"^agnets: unknown option for drones/flock; its options are episode_steps, obs, act, agents"),
    ]:
        with pytest.raises(UserError, match=match):
            ma2cl.make_env("drones/flock", **kw)
    with pytest.raises(UserError, match="unknown environment id 'drone/flock'"):
        ma2cl.make_env("drone/flock")
    with pytest.raises(UserError, match="expected MamujocoOptions"):
        DronesOptions("mamujoco/HalfCheetah-6x1")


def test_import_ma2cl_stays_light():
    heavy = ("numpy", "tyro", "torch", "ma2cl.collect")
    code = f"import sys, ma2cl; print(sorted(m for m in {heavy} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# ----------------------------------------------------------------------------- TeamEnv guards


def test_team_env_guards_name_the_env(toy):
    env = ma2cl.make_env("toy/line", episode_steps=2)
    with pytest.raises(UserError, match=r"^toy/line: step\(\) called before reset\(\)$"):
        env.step(np.zeros((2, 1)))
    env.reset(0)
    env.step(np.zeros((2, 1)))
    assert env.step(np.zeros((2, 1))).truncated
    with pytest.raises(UserError, match=r"^toy/line: step\(\) called after the episode ended; call reset\(\) first$"):
        env.step(np.zeros((2, 1)))
    assert env.reset(1).obs.shape == (2, 1) and not env.step(np.zeros((2, 1))).truncated
    env.close()
    env.close()  # a second close does nothing
    assert env.closed
    for call in (lambda: env.step(np.zeros((2, 1))), lambda: env.reset(0), env.render):
        with pytest.raises(UserError, match=r"^toy/line: (step|reset|render)\(\) called after close\(\)$"):
            call()
    with pytest.raises(TypeError, match="abstract"):
        type("Incomplete", (TeamEnv,), {"_reset": lambda self, seed: None})()


# ----------------------------------------------------------------------------- behaviour policies


def test_every_behaviour_policy_implements_the_one_protocol():
    from ma2cl.collect.drones.policy import ScriptedPolicy
    from ma2cl.finetune.policy import TrainedPolicy, load_behaviour_policy

    for cls in (RandomPolicy, ZeroPolicy, ScriptedPolicy, TrainedPolicy):
        assert issubclass(cls, BehaviourPolicy), cls
        assert list(inspect.signature(cls.reset).parameters) == ["self", "step", "seed"], cls
    assert run_loader() is load_behaviour_policy  # found through the entry point, not imported by collect
    collect_sources = "".join(p.read_text() for p in (Path(ma2cl.__file__).parent / "collect").rglob("*.py"))
    assert "ma2cl.finetune" not in collect_sources


def test_a_run_directory_is_loaded_by_the_registered_run_loader(toy, tmp_path, monkeypatch):
    from ma2cl.collect import policies

    calls = []

    def loader(run_dir, spec, deterministic):
        calls.append((run_dir, spec.env_id, deterministic))
        return ZeroPolicy(spec)

    monkeypatch.setattr(policies, "run_loader", lambda: loader)
    (tmp_path / "run").mkdir()
    collect(
        CollectConfig(
            env=ToyOptions(episode_steps=2),
            policy=str(tmp_path / "run"),
            deterministic=True,
            episodes=1,
            workers=0,
            out=tmp_path / "ds",
            progress=False,
        )
    )
    # once to check the policy before collecting, once in the collecting process
    assert calls == [(tmp_path / "run", "toy/line", True)] * 2
    assert not open_dataset(tmp_path / "ds").read("actions").any()
    with pytest.raises(UserError, match="--policy nowhere: expected random, zero, scripted or the directory"):
        policies.make_policy("nowhere", ToyEnv(ToyOptions()).spec)
