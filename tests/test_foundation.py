"""The foundation: package layout, setup facts, command line, configs and run directories."""

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch

from ma2cl.core import config as cfgmod
from ma2cl.core.errors import UserError
from ma2cl.core.runs import Checkpoint, RunDir, load_checkpoint, resolve_checkpoint, save_checkpoint
from ma2cl.core.seeding import seed_everything

ROOT = Path(__file__).resolve().parents[1]
MA2CL = [str(Path(sys.executable).with_name("ma2cl"))]


def _datasets_file(cwd: Path, extra_path: str | None = None) -> str:
    code = "import datasets, sys; print(datasets.__file__)"
    if extra_path:  # a notebook kernel started at the root puts the root on sys.path
        code = f"import sys; sys.path.insert(0, {extra_path!r}); " + code
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, check=True)
    return out.stdout.strip()


@pytest.mark.parametrize("where", ["root", "tests", "notebook"])
def test_our_datasets_folder_never_shadows_hugging_face(where):
    cwd = ROOT / "tests" if where == "tests" else ROOT
    f = _datasets_file(cwd, str(ROOT) if where == "notebook" else None)
    assert "site-packages" in f and not f.startswith(str(ROOT / "datasets")), f


def test_datasets_under_pytest_is_hugging_face():
    import datasets

    assert hasattr(datasets, "load_dataset") and "site-packages" in datasets.__file__
    import ma2cl.datasets

    assert Path(list(ma2cl.datasets.__path__)[0]) == ROOT / "datasets"


def test_pybullet_is_built_with_numpy():
    import pybullet

    assert pybullet.isNumpyEnabled() == 1


def _cli(*args, check=False):
    return subprocess.run(MA2CL + list(args), capture_output=True, text=True, cwd=ROOT, check=check)


def _main(argv, capsys) -> tuple[int, str, str]:
    """Run the command line in-process: (exit code, stdout, stderr)."""
    from ma2cl.core.cli import main

    with pytest.raises(SystemExit) as e:
        main(list(argv))
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_cli_help_and_every_subcommand_help(capsys):
    from ma2cl.core.cli import BENCHES, JOBS

    code, out, _ = _main(["--help"], capsys)
    assert code == 0 and all(name in out for name in JOBS)
    for argv in [[name, "--help"] for name in JOBS] + [["bench", name, "--help"] for name in BENCHES]:
        code, out, err = _main(argv, capsys)
        assert code == 0, (argv, err[-2000:])
        assert "--" in out and "default" in out, argv  # tyro's option list with defaults


def test_cli_user_errors_are_one_line_exit_2():
    r = _cli("no-such-command")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "no-such-command" in r.stderr
    r = _cli("bench", "no-such-bench")
    assert r.returncode == 2 and "no-such-bench" in r.stderr


@dataclass
class _Inner:
    width: int = 3
    """a width"""


@dataclass
class _Job:
    name: str = "a"
    """a name"""
    flag: bool = True
    """a flag"""
    inner: _Inner = field(default_factory=_Inner)
    """nested"""
    sizes: tuple[int, ...] = (1, 2)
    """sizes"""


def test_config_roundtrip_and_overrides(tmp_path):
    cfg = cfgmod.parse(_Job, ["--name", "b", "--no-flag", "--inner.width", "7"], prog="t")
    assert cfg == _Job(name="b", flag=False, inner=_Inner(7))
    f = tmp_path / "config.json"
    cfgmod.save_json(cfg, f)
    assert cfgmod.load_json(_Job, f) == cfg
    again = cfgmod.parse(_Job, ["--config", str(f), "--flag"], prog="t")
    assert again == _Job(name="b", flag=True, inner=_Inner(7))


def test_config_errors_name_file_and_field(tmp_path):
    f = tmp_path / "config.json"
    f.write_text(json.dumps({"name": "x", "colour": 1}))
    with pytest.raises(UserError, match=r"config.json.*colour"):
        cfgmod.load_json(_Job, f)
    with pytest.raises(UserError, match="not found"):
        cfgmod.load_json(_Job, tmp_path / "missing.json")


# ---------------------------------------------------------------------------------- resume


def _train(run: Path, steps: int, resume: bool, stop_at: int | None = None) -> tuple[list[float], float]:
    """Train a tiny regression model with AdamW + a LambdaLR schedule, checkpointing each step."""
    rng = seed_everything(0)
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (1 + s))
    run_dir = RunDir(run, _Job(), resume=resume, tensorboard=False)
    ckpt = Checkpoint(0, {"model": model}, {"model": opt}, {"model": sched}, {})
    start = 0
    if resume:
        start = load_checkpoint(resolve_checkpoint(run), ckpt, rng)["step"]
    losses = []
    for step in range(start, stop_at or steps):
        x = torch.randn(16, 4)
        noise = torch.as_tensor(rng.normal(size=(16, 1)), dtype=torch.float32)
        loss = ((model(x) - x.sum(1, keepdim=True) - 0.1 * noise) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
        run_dir.log(step + 1, loss=loss.item())
        ckpt.step = step + 1
        save_checkpoint(run, ckpt, rng, keep=2)
    run_dir.close()
    return losses, float(torch.rand(()).item() + rng.random())


def test_resume_reproduces_an_uninterrupted_run(tmp_path):
    full, next_random = _train(tmp_path / "a", 8, resume=False)
    first, _ = _train(tmp_path / "b", 8, resume=False, stop_at=5)
    rest, next_random_resumed = _train(tmp_path / "b", 8, resume=True)
    assert first + rest == full  # bit-identical losses
    assert next_random_resumed == next_random
    kept = sorted(p.name for p in (tmp_path / "b" / "checkpoints").iterdir())
    assert kept == ["000000007", "000000008", "last"]
    assert not any(p.suffix == ".pt" or p.suffix == ".pkl" for p in (tmp_path / "b").rglob("*"))


def test_run_dir_refuses_to_overwrite_and_resume_needs_a_run(tmp_path):
    RunDir(tmp_path / "r", _Job(), tensorboard=False).close()
    with pytest.raises(UserError, match="--resume"):
        RunDir(tmp_path / "r", _Job(), tensorboard=False)
    with pytest.raises(UserError, match="nothing to resume"):
        RunDir(tmp_path / "new", _Job(), resume=True, tensorboard=False)
    with pytest.raises(UserError, match="differs"):
        RunDir(tmp_path / "r", _Job(name="other"), resume=True, tensorboard=False)


def test_a_run_records_the_machine_of_each_start(tmp_path):
    RunDir(tmp_path / "r", _Job(), tensorboard=False).close()
    RunDir(tmp_path / "r", _Job(), resume=True, tensorboard=False).close()
    starts = json.loads((tmp_path / "r" / "machine.json").read_text())
    assert len(starts) == 2 and starts[0] == starts[1]  # a resume appends its own start
    assert starts[0]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert starts[0]["torch"] == torch.__version__ and starts[0]["python"] == ".".join(map(str, sys.version_info[:3]))


@pytest.mark.parametrize("damage", ["garbled", "truncated", "empty", "not_safetensors"])
def test_a_damaged_safetensors_file_is_a_one_line_error_naming_it(tmp_path, damage):
    from safetensors.torch import save_file

    from ma2cl.core.runs import load_module

    model = torch.nn.Linear(3, 2)
    f = tmp_path / "policy.safetensors"
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(f))
    data = f.read_bytes()
    f.write_bytes(
        {
            "garbled": data[:8] + b"\xff" * 24 + data[32:],
            "truncated": data[: len(data) - 9],
            "empty": b"",
            "not_safetensors": b'{"a": 1}',
        }[damage]
    )
    with pytest.raises(UserError, match=r"policy\.safetensors: not a valid safetensors file") as e:
        load_module(tmp_path, "policy", torch.nn.Linear(3, 2))
    assert "\n" not in str(e.value)


def test_metrics_never_hold_bare_nan(tmp_path):
    run = RunDir(tmp_path / "r", _Job(), tensorboard=False)
    run.log(1, loss=float("nan"), grad=float("inf"), lr=1e-3, note="x")
    run.close()
    text = (tmp_path / "r" / "metrics.jsonl").read_text()
    assert "NaN" not in text and "Infinity" not in text
    (row,) = [json.loads(line) for line in text.splitlines()]
    assert row == {"step": 1, "loss": None, "grad": None, "lr": 1e-3, "note": "x"}


def test_a_run_is_never_written_into_a_dataset_directory(tmp_path):
    from ma2cl.core.runs import DATASET_MANIFEST
    from ma2cl.datasets.format import MANIFEST
    from ma2cl.datasets.synthetic import synthetic_episodes, synthetic_spec
    from ma2cl.datasets.writer import write_dataset

    assert DATASET_MANIFEST == MANIFEST
    spec = synthetic_spec("state")
    write_dataset(tmp_path / "ds", spec, synthetic_episodes(spec, [5]))
    before = sorted(p.name for p in (tmp_path / "ds").iterdir())
    for resume in (False, True):
        with pytest.raises(UserError, match=r"--out .*ds: is a dataset directory"):
            RunDir(tmp_path / "ds", _Job(), resume=resume, tensorboard=False)
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == before


def test_resume_drops_later_tensorboard_events_as_it_drops_metric_rows(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = RunDir(tmp_path / "r", _Job(), tensorboard=True)
    for step in range(1, 6):
        run.log(step, loss=float(step))
    run.close()
    run = RunDir(tmp_path / "r", _Job(), resume=True, tensorboard=True)
    run.truncate_metrics(3)  # resumed from the checkpoint of step 3
    run.log(4, loss=40.0)
    run.close()
    acc = EventAccumulator(str(tmp_path / "r" / "tb"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("loss")] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0)]
    rows = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["loss"]) for r in rows] == [(1, 1.0), (2, 2.0), (3, 3.0), (4, 40.0)]
