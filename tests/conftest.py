import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def team_data(tmp_path_factory):
    """A pretraining dataset whose agents are identifiable by a fixed signature: 30 episodes x 40 steps,
    4 agents, obs 6 (shared by the pretraining tests)."""
    from ma2cl.datasets.writer import write_dataset
    from ma2cl.pretrain.synthetic import drone_like_spec, linear_team_episodes

    path = tmp_path_factory.mktemp("data") / "team"
    spec = drone_like_spec(n_agents=4)
    write_dataset(path, spec, linear_team_episodes(spec, 30, 40, noise=0.1, seed=0))
    return path


@pytest.fixture
def writer_pid():
    """``writer_pid(path)``: the pid of the process that has ``path`` open, from /proc (None if none has): the
    fault-injection tests kill the worker writing a given shard."""
    from pathlib import Path

    def find(path) -> int | None:
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and any(os.readlink(fd) == str(path) for fd in (d / "fd").iterdir()):
                    return int(d.name)
            except OSError:
                continue
        return None

    return find
