"""Labels declare their agent axis (the probe and the LeRobot export read it), and MuJoCo joint labels
are the joints the agents' actuators drive."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from ma2cl.collect.mamujoco.env import make
from ma2cl.collect.mamujoco.options import MamujocoOptions
from ma2cl.collect.registry import make_env
from ma2cl.core.env import TeamSpec
from ma2cl.core.errors import UserError
from ma2cl.datasets.export_lerobot import label_feature_names, lerobot_features
from ma2cl.pretrain.probe import rows_of_targets, target_set
from ma2cl.pretrain.synthetic import state_spec


def layouts_of(spec: TeamSpec) -> dict:
    return {f"labels/{k}": (tuple(v), np.dtype(np.float32)) for k, v in spec.labels.items()}


def categories_by_label(spec: TeamSpec) -> dict[str, set[str]]:
    ts = target_set(spec)
    out: dict[str, set[str]] = {}
    for name, cat in zip(ts.names, ts.categories):
        out.setdefault(name.split("/")[0], set()).add(cat)
    return out


@pytest.fixture(scope="module")
def cheetah3():
    env = make(MamujocoOptions(env="mamujoco/HalfCheetah-3x2"))
    yield env
    env.close()


def test_three_agent_root_labels_are_team_level(cheetah3):
    spec = cheetah3.spec
    assert spec.n_agents == 3 and spec.labels["root_pos"] == (3,) and spec.labels["root_vel"] == (3,)
    cats = categories_by_label(spec)
    assert cats["root_pos"] == cats["root_vel"] == {"global"}
    assert cats["joint_pos"] == cats["joint_vel"] == {"own"} and cats["teammates_joint_state"] == {"teammates"}
    names = target_set(spec).names
    assert [n for n in names if n.startswith("root_pos/")] == ["root_pos/0", "root_pos/1", "root_pos/2"]
    features = lerobot_features(spec, layouts_of(spec))
    assert features["labels.root_pos"]["names"] is None and features["labels.root_vel"]["names"] is None
    assert features["labels.joint_pos"]["names"][:3] == [
        "agent_0_joint_pos_0",
        "agent_0_joint_pos_1",
        "agent_1_joint_pos_0",
    ]


def test_drone_labels_are_per_agent():
    env = make_env("drones/flock", agents=3)
    spec = env.spec
    env.close()
    cats = categories_by_label(spec)
    for name in ("position", "velocity", "attitude", "angular_velocity"):
        assert spec.agent_axis(name) == 0 and cats[name] == {"own"}
    assert cats["teammates_rel_position"] == {"teammates"}
    features = lerobot_features(spec, layouts_of(spec))
    assert features["labels.position"]["names"][3] == "agent_1_position_0"
    assert features["labels.teammates_rel_position"]["names"][6] == "agent_1_teammates_rel_position_0"


def test_spec_round_trips_the_axes_and_reads_manifests_without_them(cheetah3):
    spec = cheetah3.spec
    assert TeamSpec.from_json(spec.to_json()) == spec
    old = spec.to_json()
    del old["label_agent_axis"]
    # a manifest written before the field: the old shape rule, so [3] labels of 3 agents read per-agent
    assert TeamSpec.from_json(old).label_agent_axis == {
        "joint_pos": 0,
        "joint_vel": 0,
        "root_pos": 0,
        "root_vel": 0,
        "teammates_joint_state": 0,
    }


def test_every_label_must_declare_a_valid_axis():
    spec = state_spec(n_agents=3, labels={"position": (3, 2)}, label_agent_axis={"position": 0})
    with pytest.raises(UserError, match="label_agent_axis"):
        dataclasses.replace(spec, label_agent_axis={})
    with pytest.raises(UserError, match="label_agent_axis"):
        dataclasses.replace(spec, label_agent_axis={"position": 1})
    with pytest.raises(UserError, match="label_agent_axis"):
        dataclasses.replace(spec, label_agent_axis={"position": 0, "other": None})


class _OneLabel:
    """A dataset stand-in: one label [T, 2, N] whose agent axis is its second axis."""

    def __init__(self, values: np.ndarray):
        n = values.shape[2]
        self.values = values
        self.spec = state_spec(
            n_agents=n, labels={"x": values.shape[1:]}, label_agent_axis={"x": 1}, global_state_size=0
        )

    def read(self, field, episodes):
        return self.values if field == "labels/x" else np.zeros((len(self.values), 0), np.float32)


def test_an_agent_axis_other_than_the_first_is_read_along_it():
    values = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3)  # [T=2, 2, N=3]
    ds = _OneLabel(values)
    ts = target_set(ds.spec)
    assert ts.names == ["x/0", "x/1"] and ts.categories == ["own", "own"]
    rows = rows_of_targets(ds, np.array([0]), ts)
    np.testing.assert_array_equal(rows[1], values[0, :, 1])  # step 0, agent 1
    np.testing.assert_array_equal(rows[5], values[1, :, 2])  # step 1, agent 2
    names = label_feature_names("x", (2, 3), 1)
    assert names == ["agent_0_x_0", "agent_1_x_0", "agent_2_x_0", "agent_0_x_1", "agent_1_x_1", "agent_2_x_1"]


@pytest.mark.parametrize("env_id", ["mamujoco/Humanoid-9|8", "mamujoco/HalfCheetah-3x2"])
def test_joint_labels_are_the_joints_the_actuators_drive(env_id):
    env = make(MamujocoOptions(env=env_id))
    env.reset(seed=0)
    step = env.step(np.random.default_rng(1).uniform(-1, 1, size=(env.spec.n_agents, env.spec.act_size)))
    model, data = env._inner.model, env._data
    seen = []
    for i, part in enumerate(env.ma_env.agent_action_partitions):
        for j, node in enumerate(part):
            joint = int(model.actuator_trnid[int(node.act_ids), 0])
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            assert name == node.label
            assert step.labels["joint_pos"][i, j] == np.float32(data.qpos[model.jnt_qposadr[joint]]), name
            assert step.labels["joint_vel"][i, j] == np.float32(data.qvel[model.jnt_dofadr[joint]]), name
            seen.append(name)
    env.close()
    if env_id.startswith("mamujoco/Humanoid"):
        assert {"abdomen_y", "abdomen_z"} <= set(seen)
