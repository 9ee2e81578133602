"""``ma2cl study``: spec validation, the committed specs' dry runs, a tiny study run end to end (local pool and a
local Ray instance give the same results), skipping finished jobs, resuming interrupted ones, failures."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from safetensors.torch import load_file

from ma2cl.core.cli import main
from ma2cl.core.config import load_json
from ma2cl.core.errors import UserError
from ma2cl.core.runs import read_metrics
from ma2cl.datasets.reader import open_dataset
from ma2cl.finetune.train import FinetuneConfig
from ma2cl.study.runner import (
    StudyConfig,
    changed_jobs,
    done_marker,
    group_tasks,
    job_status,
    portable_args,
    recorded_args,
    run_study,
    selected_jobs,
    study_lock,
)
from ma2cl.study.spec import load_study

pytestmark = pytest.mark.xdist_group("study")  # one worker runs the tiny study once (make test: --dist loadgroup)

ROOT = Path(__file__).resolve().parents[1]
STUDIES = sorted((ROOT / "experiments" / "studies").glob("*.toml"))
_ROWS = [line.split("|") for line in (ROOT / "docs" / "study.md").read_text().splitlines()]
DOCUMENTED_JOBS = {r[1].strip(): r[-2].strip() for r in _ROWS if len(r) > 3 and r[1].strip().endswith(".toml`")}
"""docs/study.md's table of committed specs: `name.toml` -> its jobs column."""

TINY_ENV = ["--obs", "kin", "--act", "pid", "--agents", "2", "--episode-steps", "8"]
TINY_FT = [
    *TINY_ENV,
    *("--steps", "32", "--envs", "2", "--rollout", "8", "--epochs", "1", "--minibatches", "2"),
    *("--eval-every", "0", "--eval-episodes", "1", "--workers", "0", "--no-tensorboard", "--no-progress"),
    *("--hidden", "16", "--embed-dim", "16"),
]


PROBE = ["{pretrain.ma2cl-mappo}", "--data", "{collect.random}", "--baseline", "raw", "--alphas", "0.1", "1"]


def toml_list(args: list[str]) -> str:
    return "[" + ", ".join(f'"{a}"' for a in args) + "]"


def tiny_spec(tmp: Path, variants: str, collect_args: list[str] | None = None, seeds: str = "[0]") -> Path:
    collect = collect_args or ["drones/flock", *TINY_ENV, "--policy", "random", "--episodes", "10", "--workers", "0"]
    pre = ["{collect.random}", "--objective", "ma2cl", "--encoder", "mlp", "--steps", "3", "--batch", "8"]
    spec = tmp / "tiny.toml"
    spec.write_text(
        f'[study]\nname = "tiny"\nseeds = {seeds}\n\n'
        f"[collect.random]\nargs = {toml_list([*collect, '--no-progress'])}\n\n"
        f"[pretrain.ma2cl-mappo]\nargs = {toml_list([*pre, '--embed-dim', '16', '--no-progress'])}\n\n"
        f"[probe.random-data]\nargs = {toml_list(PROBE)}\n\n"
        f'[finetune]\nenvs = ["drones/flock"]\nalgos = ["mappo"]\nargs = {toml_list(TINY_FT)}\n\n'
        f"[finetune.variants]\n{variants}\n"
    )
    return spec


FROZEN = 'scratch = []\nfrozen = ["--encoder", "{pretrain.ma2cl-{algo}}", "--encoder-mode", "frozen"]'


def write(tmp: Path, text: str) -> Path:
    p = tmp / "s.toml"
    p.write_text(text)
    return p


# ----------------------------------------------------------------------------- the spec


def test_grid_expands_env_algo_variant_seed_with_references(tmp_path):
    spec = write(
        tmp_path,
        '[study]\nseeds = [3, 4]\n[collect.d]\nargs = ["drones/flock"]\n'
        '[pretrain.p]\nargs = ["{collect.d}", "--val-every", "{seed}"]\nper_seed = true\n'
        '[finetune]\nenvs = ["drones/flock", "mamujoco/Ant-4x2"]\nalgos = ["mappo", "mat"]\n'
        'algo_args = {mat = ["--clip", "0.2"]}\n'
        "[finetune.variants]\nscratch = []\n"
        'pre = {args = ["--encoder", "{pretrain.p}"], algos = ["mappo"], envs = ["drones/flock"]}\n',
    )
    study = load_study(spec, tmp_path / "out")
    ids = [j.id for j in study.jobs]
    assert ids[:3] == ["collect/d", "pretrain/p/seed-3", "pretrain/p/seed-4"]
    ft = study.stage("finetune")
    assert len(ft) == 2 * 2 * 2 + 2  # scratch on every env x algo x seed, pre on flock/mappo only
    pre = [j for j in ft if "/pre/" in j.id]
    assert [j.id for j in pre] == ["finetune/flock/mappo/pre/seed-3", "finetune/flock/mappo/pre/seed-4"]
    for j in pre:  # each seed's run uses the pretraining job of its own seed
        assert j.deps == (f"pretrain/p/seed-{j.seed}",)
        assert str(tmp_path / "out" / "pretrain" / "p" / f"seed-{j.seed}") in j.args
    mat = next(j for j in ft if "/mat/" in j.id)
    assert mat.args[mat.args.index("--clip") + 1] == "0.2"
    assert study.stage("pretrain")[0].args[-1] == "3"  # {seed} replaced
    assert len(set(ids)) == len(ids) and len({j.out for j in study.jobs}) == len(ids)


def test_a_variant_may_have_its_own_seeds(tmp_path):
    spec = write(
        tmp_path,
        '[study]\nseeds = [0, 1]\n[finetune]\nenvs = ["drones/flock"]\n'
        '[finetune.variants]\nscratch = {args = [], seeds = [0, 1, 2]}\naux = ["--aux", "ma2cl"]\n',
    )
    ft = load_study(spec, tmp_path / "out").stage("finetune")
    assert [j.id.split("/", 3)[-1] for j in ft] == [
        "scratch/seed-0",
        "scratch/seed-1",
        "scratch/seed-2",
        "aux/seed-0",
        "aux/seed-1",
    ]
    assert ft[2].seed == 2 and ft[2].out.name == "seed-2"
    bad = write(tmp_path, '[finetune]\nenvs = ["drones/flock"]\n[finetune.variants]\na = {args = [], seeds = [1, 1]}\n')
    with pytest.raises(UserError, match=r"\[finetune.variants.a\]: seeds: \[1, 1\] repeats a seed"):
        load_study(bad, tmp_path / "out")


def test_seeds_per_process_splits_a_configurations_seeds_in_order(tmp_path):
    spec = write(
        tmp_path, '[study]\nseeds = [0, 1, 2, 3, 4]\n[finetune]\nenvs = ["drones/flock"]\n[finetune.variants]\na = []\n'
    )
    jobs = load_study(spec, tmp_path / "s").jobs
    chunks = {n: [[j.seed for j in t.members] for t in group_tasks(jobs, tmp_path / "s", n)] for n in (0, 1, 2, 5, 9)}
    assert chunks == {
        0: [[0, 1, 2, 3, 4]],
        1: [[0], [1], [2], [3], [4]],
        2: [[0, 1], [2, 3], [4]],
        5: [[0, 1, 2, 3, 4]],
        9: [[0, 1, 2, 3, 4]],
    }
    argv = [t.argv() for t in group_tasks(jobs, tmp_path / "s", 2)]
    assert [a[a.index("--seeds") + 1 : a.index("--out")] for a in argv[:2]] == [["0", "1"], ["2", "3"]]
    assert "--seeds" not in argv[2] and argv[2][argv[2].index("--seed") + 1] == "4"  # one seed: a plain run
    with pytest.raises(UserError, match=r"--seeds-per-process -1: expected 0 \(all of a configuration's\) or more"):
        run_study(StudyConfig(spec=spec, out=tmp_path / "s", seeds_per_process=-1, dry_run=True))


@pytest.mark.parametrize(
    "text, message",
    [
        ("[study]\nseeds = []\n", "seeds: expected a non-empty list"),
        ("[study]\nname = 'x'\nbudget = 3\n", "unknown key(s) budget"),
        ('[collect.d]\nargs = "drones/flock"\n', "expected a list of strings"),
        ('[collect.d]\nargs = ["drones/flock", "--out", "x"]\n', "--out: set by the study runner"),
        (
            '[collect.d]\nargs = ["x"]\nper_seed = true\n[pretrain.p]\nargs = ["--seed=1"]\nper_seed = true\n',
            "--seed=1: set",
        ),
        ('[pretrain.p]\nargs = ["{collect.nope}"]\n', "{collect.nope}: no [collect.nope] in the spec"),
        ('[finetune]\nenvs = ["drones/flock"]\n[finetune.variants]\na = ["{algoo}"]\n', "unknown variable {algoo}"),
        ('[finetune]\nenvs = ["drones/flock"]\n', "expected a table of at least one variant"),
        ("[finetune\n", "not a valid TOML file"),
        ("[study]\nname = 'x'\n", "no jobs"),
        ('[collect.a]\nargs = ["{train.b}"]\n[train.b]\nargs = ["{collect.a}"]\n', "circular references"),
    ],
)
def test_bad_specs_name_the_file_and_key(tmp_path, text, message):
    spec = write(tmp_path, text)
    with pytest.raises(UserError) as e:
        load_study(spec, tmp_path / "out")
    assert message in str(e.value) and str(spec) in str(e.value)


def test_per_seed_pretraining_needs_a_seeded_user(tmp_path):
    spec = write(
        tmp_path,
        '[collect.d]\nargs = ["drones/flock"]\n[pretrain.p]\nargs = ["{collect.d}"]\nper_seed = true\n'
        '[pretrain.q]\nargs = ["{pretrain.p}"]\n',
    )
    with pytest.raises(UserError, match="per seed"):
        load_study(spec, tmp_path / "out")


@pytest.mark.parametrize("spec", STUDIES, ids=[p.stem for p in STUDIES])
def test_committed_studies_dry_run(spec, tmp_path, capsys):
    """Every committed study parses, and --dry-run lists one line per job (all to start in a fresh directory)."""
    assert STUDIES, "experiments/studies/ holds no study spec"
    main_code = _cli(["study", str(spec), "--out", str(tmp_path / "s"), "--dry-run"])
    lines = capsys.readouterr().out.splitlines()
    study = load_study(spec, tmp_path / "s")
    tasks = group_tasks(study.jobs, tmp_path / "s")
    assert main_code == 0
    assert len(lines) == len(tasks) + 1 and sum(len(t.members) for t in tasks) == len(study.jobs)
    assert all(line.startswith("start ") for line in lines[:-1])
    assert lines[-1].startswith(f"study {study.name}: {len(study.jobs)} jobs")
    # every fine-tuning configuration's seeds are one --seeds process writing the seeds' own run directories
    for task in tasks:
        if task.members[0].id.startswith("finetune/"):  # the grid (a [train.NAME] job is one run)
            config = [
                j.seed
                for j in study.jobs
                if j.id.startswith("finetune/") and j.out.parent == task.members[0].out.parent
            ]
            assert [j.seed for j in task.members] == config and set(study.meta["seeds"]) <= set(config)
            argv = task.argv()
            assert argv[argv.index("--out") + 1] == str(task.members[0].out.parent)
    assert not (tmp_path / "s").exists()  # a dry run writes nothing
    # docs/study.md's table of committed specs names this spec with its job count
    assert DOCUMENTED_JOBS.get(f"`{spec.name}`") == str(len(study.jobs)), f"docs/study.md's table: {spec.name}"


def _cli(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as e:
        main(argv)
    return int(e.value.code or 0)


# ----------------------------------------------------------------------------- running


@pytest.fixture(scope="module")
def local_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    spec = tiny_spec(tmp, FROZEN, seeds="[0, 1]")  # each variant's two seeds run as one --seeds process
    out = run_study(StudyConfig(spec=spec, out=tmp / "local", jobs=2))
    return spec, out


def test_tiny_study_runs_every_stage(local_study, capsys):
    spec, out = local_study
    study = load_study(spec, out)
    assert [job_status(out, j) for j in study.jobs] == ["done"] * 7
    probe = json.loads((out / "probe" / "random-data" / "probe.json").read_text())  # the [probe.NAME] job
    assert set(probe["encoders"]) == {"ma2cl-mappo", "raw"} and probe["data"] == str(out / "collect" / "random")
    assert (out / "probe" / "random-data" / "config.json").is_file()
    probe_job = next(j for j in study.jobs if j.stage == "probe")
    assert probe_job.deps == ("pretrain/ma2cl-mappo", "collect/random") and "--resume" not in probe_job.argv(True)
    for seed in (0, 1):
        run = out / "finetune" / "flock" / "mappo" / "scratch" / f"seed-{seed}"
        assert load_json(FinetuneConfig, run / "config.json").seed == seed
    frozen = out / "finetune" / "flock" / "mappo" / "frozen" / "seed-0"
    assert (frozen / "checkpoints" / "last" / "policy.safetensors").is_file()
    log = (out / "logs" / "finetune/flock/mappo/frozen/seeds-0-1.log").read_text()
    assert str(out / "pretrain" / "ma2cl-mappo") in log and "--seeds 0 1" in log
    # the report: each variant's final returns over its 2 seeds, and the comparison with scratch
    report = json.loads((out / "report.json").read_text())["cells"]["flock/mappo"]
    assert report["runs"] == {"scratch": 2, "frozen": 2}
    for variant in ("scratch", "frozen"):
        finals = [
            [r for r in read_metrics(out / "finetune/flock/mappo" / variant / f"seed-{s}") if "eval/mean_return" in r][
                -1
            ]["eval/mean_return"]
            for s in (0, 1)
        ]
        agg = report["final"][variant]
        assert agg["mean"] == pytest.approx(sum(finals) / 2) and min(finals) <= agg["iqm"] <= max(finals)
        overall = [
            [
                r["eval/mean_return"]
                for r in read_metrics(out / "finetune/flock/mappo" / variant / f"seed-{s}")
                if "eval/mean_return" in r
            ]
            for s in (0, 1)
        ]
        means = [sum(e) / len(e) for e in overall]
        assert report["mean_over_evals"][variant]["mean"] == pytest.approx(sum(means) / 2)
    assert 0.0 <= report["improvement_over_scratch"]["frozen"]["probability"] <= 1.0
    # the performance profile: at each threshold, the fraction of a variant's 2 final returns above it
    profile = report["profile"]["scratch"]
    finals = [
        [r for r in read_metrics(out / "finetune/flock/mappo/scratch" / f"seed-{s}") if "eval/mean_return" in r][-1][
            "eval/mean_return"
        ]
        for s in (0, 1)
    ]
    assert profile["fraction"] == [sum(f > t for f in finals) / 2 for t in profile["taus"]]
    assert (out / "report" / "profile-flock-mappo.png").is_file()
    assert "| frozen | 2 |" in (out / "report.md").read_text()
    # the frozen encoder is the pretrained one
    pre = load_file(out / "pretrain" / "ma2cl-mappo" / "checkpoints" / "last" / "encoder.safetensors")
    ft = load_file(frozen / "checkpoints" / "last" / "encoder.safetensors")
    assert pre.keys() == ft.keys() and all((pre[k] == ft[k]).all() for k in pre)
    # a second call starts nothing: every job is recorded as done
    run_study(StudyConfig(spec=spec, out=out))
    assert "0 job(s)" not in capsys.readouterr().out and all(job_status(out, j) == "done" for j in study.jobs)


def test_interrupted_job_is_resumed(local_study, capsys):
    spec, out = local_study
    study = load_study(spec, out)
    job = next(j for j in study.jobs if j.id.endswith("scratch/seed-0"))
    before = (job.out / "metrics.jsonl").read_text()
    done_marker(out, job).unlink()  # as if the study was stopped before the run was recorded
    assert job_status(out, job) == "resume"
    run_study(StudyConfig(spec=spec, out=out))
    assert job_status(out, job) == "done"
    log = (out / "logs" / (job.id + ".log")).read_text()
    commands = [line for line in log.splitlines() if line.startswith("$ ma2cl finetune")]
    assert len(commands) == 1 and commands[0].endswith("--resume")  # its first run was the seeds' batched process
    assert (job.out / "metrics.jsonl").read_text() == before  # nothing trained twice


def test_a_second_runner_on_the_same_directory_is_refused(local_study):
    spec, out = local_study
    with study_lock(out):  # as if another ma2cl study held the directory
        with pytest.raises(UserError, match=rf"--out {out}: another ma2cl study is running .*pid {os.getpid()}"):
            run_study(StudyConfig(spec=spec, out=out))
    run_study(StudyConfig(spec=spec, out=out))  # released: the same command runs (every job already done)


def test_a_changed_spec_reruns_only_on_request(tmp_path, capsys):
    """A finished job whose arguments the spec changed (and the jobs using its output, finished or interrupted) is
    refused, then run again with --rerun-changed; unchanged jobs are not."""
    spec = tiny_spec(tmp_path, FROZEN)
    out = tmp_path / "out"
    run_study(StudyConfig(spec=spec, out=out, stages=("collect", "pretrain")))
    spec.write_text(spec.read_text().replace('"--episodes", "10"', '"--episodes", "11"'))
    study = load_study(spec, out)
    partial = out / "probe" / "random-data"  # an interrupted job on the old outputs: it would resume on them
    partial.mkdir(parents=True)
    (partial / "probe.json").write_text("{}")
    with pytest.raises(
        UserError,
        match=r"the outputs of 3 job\(s\) differ from the spec now: collect/random: its arguments changed "
        r"\('10' -> '11'\); pretrain/ma2cl-mappo: it uses collect/random; probe/random-data: it uses",
    ):
        run_study(StudyConfig(spec=spec, out=out, stages=("collect", "pretrain")))
    run_study(StudyConfig(spec=spec, out=out, stages=("collect", "pretrain"), rerun_changed=True))
    assert "collect/random runs again" in capsys.readouterr().out and not partial.exists()
    assert open_dataset(out / "collect" / "random").n_episodes == 11
    assert all(job_status(out, j) == "done" for j in study.jobs if j.stage in ("collect", "pretrain"))
    assert changed_jobs(study, out) == {}


def test_recorded_arguments_of_older_markers_ignore_the_spelling_of_out(tmp_path):
    spec = tiny_spec(tmp_path, FROZEN, seeds="[0, 1]")
    study = load_study(spec, tmp_path / "out")
    job = next(j for j in study.jobs if j.id.endswith("frozen/seed-1"))
    # a batch of seeds written with another spelling of the same study directory, before "args" was recorded
    root = "../elsewhere/out"
    argv = [a.replace(str(tmp_path / "out"), root) for a in job.args]
    marker = {"argv": ["finetune", *argv, "--seeds", "0", "1", "--out", f"{root}/finetune/flock/mappo/frozen"]}
    assert recorded_args(marker, job, tmp_path / "out") == portable_args(job.args, str(tmp_path / "out"))
    assert "{out}/pretrain/ma2cl-mappo" in recorded_args(marker, job, tmp_path / "out")


def test_portable_arguments_rewrite_only_paths_under_the_study_directory():
    args = ["runs/x", "runs/x/collect/random", "runs/x2/collect/random", "other/runs/x/data", "--steps", "10"]
    assert portable_args(args, "runs/x") == [
        "{out}",
        "{out}/collect/random",
        "runs/x2/collect/random",
        "other/runs/x/data",
        "--steps",
        "10",
    ]


def test_failed_job_blocks_its_dependents(tmp_path, capsys):
    spec = tiny_spec(tmp_path, FROZEN, collect_args=["drones/flock", "--agents", "0", "--workers", "0"])
    with pytest.raises(UserError, match="did not finish: collect/random"):
        run_study(StudyConfig(spec=spec, out=tmp_path / "out", stages=("collect", "pretrain")))
    out = capsys.readouterr().out
    assert "collect/random FAILED" in out and "pretrain/ma2cl-mappo not started" in out
    assert "--agents" in (tmp_path / "out" / "logs" / "collect" / "random.log").read_text()


def test_only_runs_the_matching_jobs_and_what_they_need(tmp_path, capsys):
    spec = tiny_spec(tmp_path, FROZEN)
    out = tmp_path / "out"
    study = load_study(spec, out)
    frozen = selected_jobs(study, ("finetune/*/frozen/*",))
    assert frozen == {"finetune/flock/mappo/frozen/seed-0", "pretrain/ma2cl-mappo", "collect/random"}
    assert selected_jobs(study, ("*/scratch/*", "probe/*")) == {
        "finetune/flock/mappo/scratch/seed-0",
        "probe/random-data",
        "pretrain/ma2cl-mappo",
        "collect/random",
    }
    with pytest.raises(UserError, match=r"--only finetune/\*/aux/\*: no job id of study tiny matches"):
        run_study(StudyConfig(spec=spec, out=out, only=("finetune/*/scratch/*", "finetune/*/aux/*"), dry_run=True))
    run_study(StudyConfig(spec=spec, out=out, only=("collect/*",)))
    assert [j.id for j in study.jobs if job_status(out, j) == "done"] == ["collect/random"]
    capsys.readouterr()
    run_study(StudyConfig(spec=spec, out=out, only=("finetune/*/frozen/*",), dry_run=True))
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[:2] for line in lines[:-1]] == [
        ["done", "collect/random"],
        ["start", "pretrain/ma2cl-mappo:"],
        ["start", "finetune/flock/mappo/frozen/seed-0:"],
    ]
    assert lines[-1].startswith("study tiny: 3 of 5 jobs (2 to start, 0 to resume, 1 to done)")


def test_ray_backend_gives_the_local_results(local_study, tmp_path):
    """The same study as Ray tasks on a local Ray instance: the same trained weights as the local pool's."""
    ray = pytest.importorskip("ray")
    spec, local = local_study
    for part in ("collect", "pretrain", ".study"):  # the fine-tuning stage is compared; it starts from the same data
        shutil.copytree(local / part, tmp_path / "ray" / part)
    for marker in (tmp_path / "ray" / ".study" / "done").glob("finetune__*"):
        marker.unlink()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = run_study(StudyConfig(spec=spec, out=tmp_path / "ray", ray="auto", stages=("finetune",)))
    finally:
        ray.shutdown()
    for variant in ("scratch", "frozen"):
        for seed in (0, 1):
            rel = (
                Path("finetune/flock/mappo") / variant / f"seed-{seed}" / "checkpoints" / "last" / "policy.safetensors"
            )
            a, b = load_file(local / rel), load_file(out / rel)
            assert a.keys() == b.keys() and all(bool((a[k] == b[k]).all()) for k in a)


def test_the_1m_study_reuses_the_small_studys_upstream_jobs(tmp_path):
    """cheetah6x1-1m.toml extends cheetah6x1-small.toml (so a copy of that study's directory is reused as it is):
    its jobs outside the grid are the six of cheetah6x1-small's that its variants and normalisation refer to,
    directly or through each other, with the same ids and arguments."""
    specs = ROOT / "experiments" / "studies"
    big, small = (load_study(specs / f"{name}.toml", tmp_path / "s") for name in ("cheetah6x1-1m", "cheetah6x1-small"))
    upstream = sorted(j.id for j in big.jobs if not j.id.startswith("finetune/"))
    assert upstream == [
        "collect/expert",
        "collect/medium",
        "collect/random",
        "pretrain/ma2cl-medium-mappo",
        "pretrain/major-medium-mappo",
        "train/expert",
    ]
    by_id = {j.id: j for j in small.jobs}
    assert all(by_id[j.id].args == j.args for j in big.jobs if j.id in upstream)


def extends_base(tmp: Path) -> Path:
    base = tmp / "base.toml"
    base.write_text(
        '[study]\nname = "base"\n[train.expert]\nargs = ["drones/flock", "--steps", "64"]\n'
        '[collect.medium]\nargs = ["drones/flock", "--policy", "{train.expert}/checkpoints/last"]\n'
        '[collect.random]\nargs = ["drones/flock", "--policy", "random"]\n'
        '[collect.unused]\nargs = ["drones/flock", "--policy", "random", "--episodes", "3"]\n'
        '[pretrain.ma2cl-medium-mappo]\nargs = ["{collect.medium}", "--steps", "5"]\n'
        '[pretrain.ma2cl-medium-mat]\nargs = ["{collect.medium}", "--steps", "7"]\n'
        '[finetune]\nenvs = ["drones/flock"]\n[finetune.variants]\nbase-only = []\n'
    )
    return base


def test_extends_takes_the_base_jobs_a_spec_refers_to(tmp_path):
    """``extends``: the base's jobs that the spec's references name (through ``{algo}``, and through each other),
    with the base's arguments; not the base's other jobs nor its grid; a job the spec defines itself is its own."""
    extends_base(tmp_path)
    spec = write(
        tmp_path,
        '[study]\nname = "child"\nextends = "base.toml"\n[collect.random]\nargs = ["drones/flock", "--episodes", "9"]\n'
        '[finetune]\nenvs = ["drones/flock"]\nalgos = ["mappo"]\n'
        'normalise = {"drones/flock" = ["{collect.random}", "{collect.medium}"]}\n'
        '[finetune.variants]\nft = {args = ["--encoder", "{pretrain.ma2cl-medium-{algo}}"]}\n',
    )
    study = load_study(spec, tmp_path / "out")
    jobs = {j.id: j for j in study.jobs}
    assert sorted(jobs) == [
        "collect/medium",
        "collect/random",
        "finetune/flock/mappo/ft/seed-0",
        "pretrain/ma2cl-medium-mappo",
        "train/expert",
    ]
    assert jobs["collect/random"].args == ("drones/flock", "--episodes", "9")
    assert jobs["pretrain/ma2cl-medium-mappo"].args == (str(tmp_path / "out" / "collect" / "medium"), "--steps", "5")
    assert jobs["collect/medium"].deps == ("train/expert",) and study.name == "child"


def test_extends_errors_name_the_file_and_what_was_expected(tmp_path):
    extends_base(tmp_path)
    grid = '[finetune]\nenvs = ["drones/flock"]\n[finetune.variants]\ns = []\n'
    for extends, message in [
        ('"missing.toml"', r"s.toml: \[study\]: extends: .*missing.toml: no such spec file"),
        ("3", r"s.toml: \[study\]: extends: expected the path of another spec file, got 3"),
        ('"s.toml"', r"s.toml: \[study\]: extends: s.toml: circular \(s.toml\)"),
    ]:
        with pytest.raises(UserError, match=message):
            load_study(write(tmp_path, f"[study]\nextends = {extends}\n{grid}"), tmp_path / "out")
    (tmp_path / "base.toml").write_text('[collect.x]\nargs = "not a list"\n')
    with pytest.raises(UserError, match=r"base.toml: \[collect.x\]: expected a list of strings"):
        load_study(write(tmp_path, f'[study]\nextends = "base.toml"\n{grid}'), tmp_path / "out")


def test_walltime_benchmark_reduces_only_the_finetuning_budget():
    """bench/study_walltime.py runs a committed spec at another --steps; --eval-every must divide it."""
    from ma2cl.bench.study_walltime import reduced_spec
    from ma2cl.study.spec import spec_data

    spec = ROOT / "experiments" / "studies" / "cheetah6x1-small.toml"
    full, small = spec_data(spec), reduced_spec(spec, 40000)
    args = small["finetune"]["args"]
    assert args[args.index("--steps") + 1] == "40000"
    assert [a for a in args if a != "40000"] == [a for a in full["finetune"]["args"] if a != "200000"]
    assert {k: v for k, v in small.items() if k != "finetune"} == {k: v for k, v in full.items() if k != "finetune"}
    with pytest.raises(UserError, match="--steps 30000: expected a positive multiple of the spec's --eval-every"):
        reduced_spec(spec, 30000)


def test_normalised_scores_name_two_datasets_per_environment(tmp_path):
    head = '[collect.r]\nargs = ["x"]\n[collect.e]\nargs = ["x"]\n[finetune]\nenvs = ["drones/flock"]\n'
    spec = write(
        tmp_path, head + 'normalise = {"drones/flock" = ["{collect.r}", "{collect.e}"]}\n[finetune.variants]\ns = []\n'
    )
    study = load_study(spec, tmp_path / "out")
    assert study.normalise == {"flock": (tmp_path / "out" / "collect" / "r", tmp_path / "out" / "collect" / "e")}
    for bad, message in [
        ('["{collect.r}"]', "expected \\[low dataset, high dataset\\]"),
        ('["{collect.r}", "data/expert"]', r".*'data/expert'\]: expected references to datasets"),
    ]:
        spec = write(tmp_path, head + f'normalise = {{"drones/flock" = {bad}}}\n[finetune.variants]\ns = []\n')
        with pytest.raises(UserError, match=r"\[finetune.normalise\]: drones/flock: " + message):
            load_study(spec, tmp_path / "out")


def test_a_restored_report_keeps_its_normalisation_references(tmp_path, capsys):
    from ma2cl.study.report import reference_returns

    head = '[collect.r]\nargs = ["x"]\n[collect.e]\nargs = ["x"]\n[finetune]\nenvs = ["drones/flock"]\n'
    spec = write(
        tmp_path, head + 'normalise = {"drones/flock" = ["{collect.r}", "{collect.e}"]}\n[finetune.variants]\ns = []\n'
    )
    out = tmp_path / "out"
    study = load_study(spec, out)
    assert reference_returns(study, "flock", out) is None and "collect/r not collected yet" in capsys.readouterr().out
    (out / ".study").mkdir(parents=True)
    (out / ".study" / "restored.json").write_text(json.dumps({"references": {"flock": [-300.0, 100.0]}}))
    assert reference_returns(study, "flock", out) == (-300.0, 100.0)  # the datasets are not here: the report's
    assert reference_returns(study, "flock") is None


def test_references_wait_until_their_collection_has_every_episode(tmp_path, capsys):
    from ma2cl.collect.collector import CollectConfig, collect
    from ma2cl.collect.registry import DronesOptions
    from ma2cl.study.report import reference_returns

    env = DronesOptions(env="drones/flock", obs="kin", act="pid", agents=2, episode_steps=8)
    head = '[collect.r]\nargs = ["x"]\n[collect.e]\nargs = ["x"]\n[finetune]\nenvs = ["drones/flock"]\n'
    spec = write(
        tmp_path, head + 'normalise = {"drones/flock" = ["{collect.r}", "{collect.e}"]}\n[finetune.variants]\ns = []\n'
    )
    out = tmp_path / "out"
    study = load_study(spec, out)
    for name, seed in (("r", 0), ("e", 1)):
        collect(CollectConfig(env=env, out=out / "collect" / name, episodes=2, workers=0, seed=seed, progress=False))
    low, high = (open_dataset(out / "collect" / n).behaviour()["mean_return"] for n in ("r", "e"))
    assert reference_returns(study, "flock", out) == (low, high)
    manifest = out / "collect" / "e" / "manifest.json"  # as a collection of 4 episodes stopped after 2 leaves it
    data = json.loads(manifest.read_text())
    data["meta"]["collector"]["episodes"] = 4
    manifest.write_text(json.dumps(data))
    capsys.readouterr()
    assert reference_returns(study, "flock", out) is None
    assert f"{out / 'collect' / 'e'} holds 2 of its 4 episodes" in capsys.readouterr().out


def test_normalised_report_is_the_affine_map_of_the_returns(local_study):
    from ma2cl.study.report import _cells, cell_report

    spec, out = local_study
    variants = next(iter(_cells(load_study(spec, out), out).values()))
    raw, norm = cell_report(variants), cell_report(variants, reference=(-300.0, 100.0))
    assert "normalised" not in raw and raw["profile_of"] == "final return"
    assert norm["profile_of"] == "normalised final return" and norm["final"] == raw["final"]
    for v, agg in raw["final"].items():  # the IQM commutes with an increasing affine map
        assert norm["normalised"]["final"][v]["iqm"] == pytest.approx((agg["iqm"] + 300.0) / 400.0)
    assert norm["profile"]["scratch"]["fraction"] == raw["profile"]["scratch"]["fraction"]  # same order of runs


def test_compare_names_pairs_of_the_grids_variants(tmp_path):
    head = '[finetune]\nenvs = ["drones/flock"]\n'
    tail = "[finetune.variants]\nscratch = []\nfrozen = []\nuntrained = []\n"
    spec = write(tmp_path, head + 'compare = [["frozen", "untrained"], ["untrained", "scratch"]]\n' + tail)
    assert load_study(spec, tmp_path / "out").compare == [("frozen", "untrained"), ("untrained", "scratch")]
    for bad, message in [
        ('[["frozen", "nope"]]', "'nope': not a variant of \\[finetune.variants\\] \\(scratch, frozen, untrained\\)"),
        ('[["frozen", "frozen"]]', "expected a pair of two different variant names"),
        ('[["frozen"]]', "expected a pair of two different variant names"),
        ('"frozen"', "expected a list of \\[variant, variant\\] pairs"),
    ]:
        spec = write(tmp_path, head + f"compare = {bad}\n" + tail)
        with pytest.raises(UserError, match=r"\[finetune.compare\]: .*" + message):
            load_study(spec, tmp_path / "out")


def test_compared_pairs_are_the_probability_of_one_variant_over_another(local_study):
    from ma2cl.study.report import _cells, cell_report, cell_tables

    spec, out = local_study
    variants = next(iter(_cells(load_study(spec, out), out).values()))
    rep = cell_report(variants, compare=[("frozen", "scratch"), ("scratch", "frozen"), ("frozen", "absent")])
    assert list(rep["improvement"]) == ["frozen > scratch", "scratch > frozen"]  # a pair that did not run is left out
    forward, backward = rep["improvement"]["frozen > scratch"], rep["improvement"]["scratch > frozen"]
    assert forward["final"] == rep["improvement_over_scratch"]["frozen"]  # the same comparison, the same bootstrap
    assert forward["mean_over_evals"] == rep["improvement_over_scratch_mean_over_evals"]["frozen"]
    for key in ("final", "mean_over_evals"):  # ties count one half: P(A > B) + P(B > A) = 1
        assert forward[key]["probability"] + backward[key]["probability"] == pytest.approx(1.0)
    p = forward["final"]
    row = f"| frozen > scratch | {p['probability']:.2f} [{p['ci'][0]:.2f}, {p['ci'][1]:.2f}] |"
    assert any(line.startswith(row) for line in cell_tables({"flock/mappo": rep}))
    assert "improvement" not in cell_report(variants)


def test_report_leaves_out_runs_not_finished(local_study, capsys):
    from ma2cl.study.report import _cells

    spec, out = local_study
    study = load_study(spec, out)
    job = next(j for j in study.jobs if j.id.endswith("frozen/seed-1"))
    marker = done_marker(out, job)
    saved = marker.read_text()
    marker.unlink()  # as if the run were still going (its metrics are on disk)
    try:
        cells = _cells(study, out)
    finally:
        marker.write_text(saved)
    assert [j.id for j in cells[("flock", "mappo")]["frozen"]] == [job.id.replace("seed-1", "seed-0")]
    assert "leaves out 1 run(s) not finished yet" in capsys.readouterr().out


def test_figures_of_many_variants_are_panels_each_with_scratch():
    from ma2cl.study.report import panels

    assert panels(["scratch", "a", "b", "c"]) == [["scratch", "a", "b", "c"]]  # all fit in one
    many = ["a", "scratch", "b", "c", "d", "e"]
    assert panels(many) == [["scratch", "a", "b", "c"], ["scratch", "d", "e"]]
    assert panels(["a", "b", "c", "d", "e"]) == [["a", "b", "c"], ["d", "e"]]  # no scratch in the study


def test_compute_counts_processes_and_those_reused_from_another_directory(tmp_path):
    """compute(): one process per distinct command (a batch of seeds shares one), and apart the jobs whose --out
    is outside the study (a copied study's done markers): those did not run here."""
    from ma2cl.study.report import compute

    done = tmp_path / "s" / ".study" / "done"
    done.mkdir(parents=True)
    batch = ["finetune", "x", "--seeds", "0", "1", "--out", str(tmp_path / "s" / "finetune" / "a")]
    markers = {
        "finetune__a__seed-0": (batch, 3600.0),
        "finetune__a__seed-1": (batch, 3600.0),
        "collect__r": (["collect", "x", "--out", str(tmp_path / "other" / "collect" / "r")], 1800.0),
    }
    for name, (argv, seconds) in markers.items():
        (done / f"{name}.json").write_text(json.dumps({"id": name, "seconds": seconds, "argv": argv}))
    assert compute(tmp_path / "s") == {
        "processes": 2,
        "reused_processes": 1,
        "restored_processes": 0,
        "process_hours": 1.5,
        "reused_process_hours": 0.5,
        "restored_process_hours": 0.0,
    }


def test_a_resumed_runs_done_marker_counts_its_training_time_over_every_start(tmp_path, capsys):
    """A job's done marker holds the larger of the finishing process's seconds and its run's perf/wall_s (the
    training time summed over the starts it was resumed through): a batch whose finishing start took 3 s after
    earlier starts trained 500 s counts 500 s; a run without perf/wall_s keeps the process's."""
    from ma2cl.study.runner import Progress, Task

    out = tmp_path / "s"
    study = load_study(tiny_spec(tmp_path, FROZEN, seeds="[0, 1]"), out)
    scratch = tuple(j for j in study.jobs if "/scratch/" in j.id)
    frozen = tuple(j for j in study.jobs if "/frozen/" in j.id)
    for job, wall in zip(scratch, (480.0, 500.0)):
        job.out.mkdir(parents=True)
        rows = [
            {"step": 16, "perf/wall_s": wall / 2},
            {"step": 16, "eval/mean_return": 1.0},
            {"step": 32, "perf/wall_s": wall},
        ]
        (job.out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    progress = Progress(out, len(scratch) + len(frozen))
    progress.report(Task(scratch, resume=True), 0, 3.0)
    progress.report(Task(frozen, resume=False), 0, 7.0)
    seconds = {j.id: json.loads(done_marker(out, j).read_text())["seconds"] for j in scratch + frozen}
    assert seconds == {**{j.id: 500.0 for j in scratch}, **{j.id: 7.0 for j in frozen}}
    assert "seeds-0-1 done in 500 s" in capsys.readouterr().out


def test_results_page_blocks_come_from_the_study_report(local_study, tmp_path):
    """experiments/make_results.py writes a study's block (command, compute, tables, figures) into the page and
    rewrites only that block on a second run; the report counts a batch of seeds as one process."""
    import importlib.util

    from ma2cl.study.report import compute

    spec_, out = local_study  # (shared: other tests may have resumed some of its jobs since)
    markers = {tuple(json.loads(m.read_text())["argv"]) for m in (out / ".study" / "done").glob("*.json")}
    jobs = len(list((out / ".study" / "done").glob("*.json")))
    assert compute(out)["processes"] == len(markers) < jobs  # a batch of seeds is one process
    assert compute(out)["process_hours"] > 0
    report = json.loads((out / "report.json").read_text())
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "experiments" / "make_results.py")
    make_results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_results)
    (tmp_path / "docs").mkdir()
    page = tmp_path / "docs" / "results.md"
    page.write_text("# Results\n\nThe answer, by hand.\n")
    argv = ["--study", str(out), "--page", str(page), "--results", str(tmp_path / "results")]
    make_results.main(argv)
    first = page.read_text()
    assert first.startswith("# Results\n\nThe answer, by hand.\n\n<!-- study:tiny -->\n")
    assert "### flock/mappo" in first and "| frozen | 2 |" in first and "<!-- /study:tiny -->\n" in first
    # the probe job's block follows: its command, table and figure
    probe = first.split("<!-- study:tiny/probe:random-data -->\n", 1)[1]
    probe, separated = probe.split("<!-- /study:tiny/probe:random-data -->\n", 1)
    assert "ma2cl probe " in probe
    # then the comparisons of every report in --results, this study's among them
    assert separated.startswith("\n<!-- results:separated -->\n") and "\n| tiny | flock/mappo | " in separated
    assert "| ma2cl-mappo |" in probe and "| raw |" in probe
    figures = sorted(p.name for p in (tmp_path / "docs" / "img").iterdir())
    assert figures == [
        "study-tiny-curves-flock-mappo.png",
        "study-tiny-improvement-flock-mappo.png",
        "study-tiny-probe-random-data.png",
        "study-tiny-profile-flock-mappo.png",
    ]
    assert all(f"(img/{f})" in first for f in figures)
    assert json.loads((tmp_path / "results" / "study-tiny-report.json").read_text()) == report
    probe_json = (tmp_path / "results" / "study-tiny-probe-random-data.json").read_text()
    assert json.loads(probe_json) == json.loads((out / "probe" / "random-data" / "probe.json").read_text())
    page.write_text(
        first.replace("<!-- /study:tiny -->", "<!-- /study:tiny -->\n\nMore by hand.").replace(
            "| frozen | 2 |", "| stale |"
        )
    )
    make_results.main(argv)
    second = page.read_text()
    assert second == first.replace("<!-- /study:tiny -->", "<!-- /study:tiny -->\n\nMore by hand.")


def test_a_report_restores_its_runs_on_another_machine(local_study, tmp_path, capsys):
    """The report's run records rebuild the same report in an empty directory (no run, no dataset), and a spec
    that adds a variant runs only that variant's jobs beside the restored runs."""
    spec, out = local_study
    saved = json.loads((out / "report.json").read_text())
    assert {r["id"] for r in saved["runs"]} == {
        f"finetune/flock/mappo/{v}/seed-{s}" for v in ("scratch", "frozen") for s in (0, 1)
    }
    copy = tmp_path / "copy"
    run_study(StudyConfig(spec=spec, out=copy, restore=out / "report.json", report_only=True))
    again = json.loads((copy / "report.json").read_text())
    assert again["cells"] == saved["cells"] and again["runs"] == saved["runs"]
    processes = {tuple(r["argv"]) for r in saved["runs"]}  # a variant's two seeds ran as one process
    assert again["compute"]["processes"] == again["compute"]["restored_processes"] == len(processes) < 4
    said = capsys.readouterr().out
    assert not (copy / "collect").exists() and "restored 4 finished run(s)" in said and "instruction set" not in said
    run = copy / "finetune" / "flock" / "mappo" / "scratch" / "seed-0"
    record = next(r for r in saved["runs"] if r["id"] == "finetune/flock/mappo/scratch/seed-0")
    assert json.loads((run / "machine.json").read_text()) == record["machine"] != []
    # runs made on a CPU of another instruction set are said to be so
    other = json.loads(json.dumps(saved))
    other["runs"][0]["machine"][0]["cpu_capability"] = "NOT-" + other["runs"][0]["machine"][0]["cpu_capability"]
    (tmp_path / "other.json").write_text(json.dumps(other))
    run_study(StudyConfig(spec=spec, out=tmp_path / "copy2", restore=tmp_path / "other.json", report_only=True))
    assert "1 restored run(s) ran on CPUs whose instruction set is not this machine's" in capsys.readouterr().out
    # one more variant: it runs (with the jobs it needs), the restored runs do not
    grown = tiny_spec(tmp_path, FROZEN + '\nslow = ["--encoder-lr-scale", "0.5"]', seeds="[0, 1]")
    run_study(StudyConfig(spec=grown, out=tmp_path / "grown", restore=out / "report.json", jobs=2))
    report = json.loads((tmp_path / "grown" / "report.json").read_text())
    assert report["cells"]["flock/mappo"]["runs"] == {"scratch": 2, "frozen": 2, "slow": 2}
    assert report["cells"]["flock/mappo"]["final"]["scratch"] == saved["cells"]["flock/mappo"]["final"]["scratch"]
    logs = {p.relative_to(tmp_path / "grown" / "logs").as_posix() for p in (tmp_path / "grown" / "logs").rglob("*.log")}
    assert "finetune/flock/mappo/slow/seeds-0-1.log" in logs and not any("scratch" in p for p in logs)
    # a record whose arguments differ from the spec's is left to run
    (tmp_path / "other").mkdir()
    changed = tiny_spec(tmp_path / "other", FROZEN, seeds="[0, 1]")
    changed.write_text(changed.read_text().replace('"--hidden", "16"', '"--hidden", "8"'))
    capsys.readouterr()
    run_study(StudyConfig(spec=changed, out=tmp_path / "changed", restore=out / "report.json", report_only=True))
    said = capsys.readouterr().out
    assert "restored 0 finished run(s)" in said and "4 left to run (their arguments differ from the spec's)" in said


def test_restore_refuses_what_is_not_this_studys_report(local_study, tmp_path):
    spec, out = local_study
    for text, message in [
        (None, "not found"),
        ('{"study": "tiny", "cells": {}}', "has no 'runs'"),
        ('{"study": "other", "cells": {}, "runs": []}', "is study 'other''s report, not 'tiny''s"),
    ]:
        path = tmp_path / "report.json"
        path.unlink(missing_ok=True)
        if text is not None:
            path.write_text(text)
        with pytest.raises(UserError, match=r"--restore .*report.json: " + message):
            run_study(StudyConfig(spec=spec, out=tmp_path / "x", restore=path, report_only=True))
    with pytest.raises(UserError, match="--restore with --dry-run"):
        run_study(StudyConfig(spec=spec, out=tmp_path / "x", restore=out / "report.json", dry_run=True))


def test_results_page_names_the_processes_reused_and_restored():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_results", ROOT / "experiments" / "make_results.py")
    make_results = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_results)
    assert make_results.reused_note({"processes": 3, "reused_processes": 0, "restored_processes": 0}) == ""
    both = {"reused_processes": 1, "reused_process_hours": 0.5, "restored_processes": 2, "restored_process_hours": 1.25}
    assert make_results.reused_note(both) == (
        ", of which 1 processes (0.50 h) were another study's jobs, reused and 2 processes (1.25 h) were restored "
        "from a report"
    )


def test_separated_tables_list_the_comparisons_whose_interval_excludes_one_half():
    """A variant whose returns all lie above scratch's is listed above 0.5, one whose returns all lie below is listed
    below, one drawn like scratch is counted and not listed; a compare pair counts on both measures."""
    import numpy as np

    from ma2cl.core.stats import aggregate, probability_of_improvement
    from ma2cl.study.report import separated_tables

    rng = np.random.default_rng(0)
    finals = {"scratch": rng.normal(0, 1, (10, 1))}
    finals |= {"above": finals["scratch"] + 10, "level": rng.normal(0, 1, (10, 1)), "below": finals["scratch"] - 10}
    overall = {v: x / 2 for v, x in finals.items()}  # another measure, the same order of runs

    def against(scores: dict, b: str) -> dict:
        return {v: probability_of_improvement(x, scores[b]) for v, x in scores.items() if v != b}

    rep = {
        "runs": {v: 10 for v in finals},
        "final_step": {v: 1000 for v in finals},
        "final": aggregate(finals),
        "mean_over_evals": aggregate(overall),
        "improvement_over_scratch": against(finals, "scratch"),
        "improvement_over_scratch_mean_over_evals": against(overall, "scratch"),
        "improvement": {
            "below > level": {
                "final": against(finals, "level")["below"],
                "mean_over_evals": against(overall, "level")["below"],
            }
        },
    }
    lines = separated_tables({"s": {"cells": {"task/mappo": rep}}})
    assert "| s | task/mappo | 1,000 | 8 | 2 | 4 |" in lines  # 3 variants and 1 pair, on 2 measures each
    assert "| all | | | 16 | 4 | 8 |" in separated_tables({"s": {"cells": {"a/mappo": rep, "b/mat": rep}}})
    listed = [line.split(" | ")[3:6] for line in lines if line.startswith("| s | task/mappo | 1,000 | ")][1:]
    assert listed == [
        ["above", "scratch", "10 / 10"],
        ["below", "scratch", "10 / 10"],
        ["above", "scratch", "10 / 10"],
        ["below", "scratch", "10 / 10"],
        ["below", "level", "10 / 10"],
        ["below", "level", "10 / 10"],
    ]
    half = f"{overall['above'].mean():.1f}"  # the mean over evaluations' rows show that measure's IQMs
    assert any("| mean over evaluations | " in line and f"| {half} / " in line for line in lines)
    assert not any("| level | scratch |" in line for line in lines)


def test_local_backend_starts_the_jobs_others_need_first(tmp_path):
    """With one slot busy, a task submitted later with ``first`` (a job other jobs wait on) starts before one
    submitted earlier without it; tasks of the same kind start in submission order."""
    import sys

    from ma2cl.study.runner import LocalBackend, Task

    spec = write(tmp_path, '[finetune]\nenvs = ["drones/flock"]\n[finetune.variants]\nscratch = []\n')
    job = load_study(spec, tmp_path / "out").jobs[0]
    order = tmp_path / "order"

    def argv(name: str) -> list[str]:
        return [sys.executable, "-c", f"import time; open({str(order)!r}, 'a').write('{name} '); time.sleep(0.2)"]

    backend = LocalBackend(1)
    for name, first in [("busy", False), ("late", False), ("later", False), ("upstream", True)]:
        backend.submit(Task((job,), False), argv(name), str(tmp_path / f"{name}.log"), first=first)
    assert len(backend.running) == 1
    for _ in range(4):
        assert backend.wait_one()[1] == 0
    backend.close()
    assert order.read_text().split() == ["busy", "upstream", "late", "later"]
