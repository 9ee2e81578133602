"""Probes that isolate teammate information: ``teammates_beyond_own`` and the held-out-agent probe."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ma2cl.datasets.format import Episode
from ma2cl.datasets.writer import write_dataset
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.probe import ProbeConfig, is_team_encoder, probe
from ma2cl.pretrain.synthetic import drone_like_spec

torch.set_num_threads(1)
N = 3


def team_episodes(spec, n_episodes: int, length: int, shared: float, seed: int) -> list[Episode]:
    """Every agent's position and velocity = sqrt(shared) * team signal + sqrt(1 - shared) * its own signal
    (unit variance, AR(1) in time); obs_i = [position_i, velocity_i] + 0.2 noise. With 0 < shared < 1 the
    teammates' states are partly, not fully, predictable from the agent's own."""
    rng = np.random.default_rng(seed)
    others = np.array([[j for j in range(N) if j != i] for i in range(N)])
    out = []
    for e in range(n_episodes):
        z = np.empty((length, N + 1, 6))  # slot N is the team signal
        z[0] = rng.normal(size=(N + 1, 6))
        for t in range(1, length):
            z[t] = 0.8 * z[t - 1] + 0.6 * rng.normal(size=(N + 1, 6))
        state = np.sqrt(shared) * z[:, N:] + np.sqrt(1 - shared) * z[:, :N]  # [T, N, 6]
        obs = (state + 0.2 * rng.normal(size=state.shape)).astype(np.float32)
        pos = state[..., :3].astype(np.float32)
        labels = {
            "position": pos,
            "velocity": state[..., 3:].astype(np.float32),
            "teammates_rel_position": (pos[:, others] - pos[:, :, None]).astype(np.float32),
        }
        trunc = np.zeros(length, bool)
        trunc[-1] = True
        out.append(
            Episode(
                obs=obs,
                actions=rng.uniform(-1, 1, size=(length, N, spec.act_size)).astype(np.float32),
                reward=np.zeros(length, np.float32),
                terminated=np.zeros(length, bool),
                truncated=trunc,
                global_state=pos.reshape(length, -1),
                labels=labels,
                final_obs=obs[-1],
                seed=seed * 1000 + e,
            )
        )
    return out


def write_team(root, shared: float):
    spec = drone_like_spec(n_agents=N)
    path = root / f"team-{shared}"
    write_dataset(path, spec, team_episodes(spec, 40, 50, shared, seed=int(shared * 10) + 1))
    return path, spec


@pytest.fixture(scope="module")
def correlated(tmp_path_factory):
    return write_team(tmp_path_factory.mktemp("probe_team"), 0.5)


def own_projection(obs: torch.Tensor) -> torch.Tensor:
    """A fixed random projection of each agent's own observation: no teammate information."""
    proj = torch.from_numpy(np.random.default_rng(3).normal(size=(6, 16))).float()
    return obs.float() @ proj


def own_and_teammates(obs: torch.Tensor) -> torch.Tensor:
    """Each agent's own observation with its teammates' raw observations appended."""
    rows = [torch.cat([obs[:, i], *(obs[:, j] for j in range(N) if j != i)], dim=-1) for i in range(N)]
    return torch.stack(rows, dim=1).float()


def test_teammates_beyond_own(correlated):
    path, _spec = correlated
    extra = {"projection": own_projection, "with_teammates": own_and_teammates}
    report = probe(ProbeConfig(data=path, baseline=("raw",), device="cpu"), extra=extra)
    encs = report["encoders"]
    own_only = np.mean(list(report["teammates_own_only"].values()))
    assert 0.1 < own_only < 0.6  # teammates partly predictable from the own state
    assert abs(encs["projection"]["categories"]["teammates_beyond_own"]) < 0.05
    assert abs(encs["raw"]["categories"]["teammates_beyond_own"]) < 0.05
    assert encs["with_teammates"]["categories"]["teammates_beyond_own"] > 0.3
    tgt = encs["with_teammates"]["targets"]
    beyond = [tgt[n]["r2_beyond_own"] for n in report["teammates_own_only"]]
    assert np.mean(beyond) == pytest.approx(encs["with_teammates"]["categories"]["teammates_beyond_own"])
    # the derived category does not enter the mean over categories
    cats = encs["with_teammates"]["categories"]
    assert encs["with_teammates"]["mean"] == pytest.approx(np.mean([cats[c] for c in ("own", "teammates", "global")]))
    assert "r2_beyond_own" not in tgt["position/0"]


@pytest.mark.parametrize("shared", [0.0, 0.8])
def test_held_out_agent(tmp_path, shared):
    path, spec = write_team(tmp_path, shared)
    torch.manual_seed(0)
    enc = build_encoder(EncoderConfig(kind="mat"), spec).eval()
    mlp = build_encoder(EncoderConfig(kind="mlp"), spec).eval()
    assert is_team_encoder(enc) and not is_team_encoder(mlp)
    report = probe(ProbeConfig(data=path, baseline=("raw",), device="cpu"), extra={"mat": enc, "mlp": mlp})
    held = report["encoders"]["mat"]["held_out_agent"]
    assert "held_out_agent" not in report["encoders"]["mlp"] and "held_out_agent" not in report["encoders"]["raw"]
    if shared == 0.0:
        assert abs(held) < 0.05  # independent agents: the others say nothing about agent j
    else:
        assert held > 0.2
    tgt = report["encoders"]["mat"]["targets"]
    own = [n for n in tgt if n.startswith(("position/", "velocity/"))]
    assert held == pytest.approx(np.mean([tgt[n]["r2_held_out"] for n in own]))
    assert "r2_held_out" not in tgt["teammates_rel_position/0"]
