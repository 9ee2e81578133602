"""``ma2cl study SPEC --out DIR``: run a study's jobs (collect, pretrain, finetune, probe), resumably.

Every job is the ordinary ``ma2cl`` command of its stage in a child process (``python -m ma2cl ...``) writing its
log to ``DIR/logs/<job id>.log``. A job that finished is recorded in ``DIR/.study/done/`` and skipped on the next
call; one that was interrupted (its output directory exists) is continued with ``--resume``, which every stage
but the (short) probe supports exactly; a probe is rerun. The jobs run in parallel on a local thread pool of
``--jobs`` slots (each slot waits on one child process), or with ``--ray ADDRESS`` as Ray tasks with the spec's
CPU/GPU requests (``local`` starts a Ray instance on this machine). A job whose dependency failed is not started;
the call ends with the failed ids and exit code 2.

    ma2cl study experiments/studies/cheetah6x1.toml --out runs/study --dry-run
    ma2cl study experiments/studies/cheetah6x1.toml --out runs/study --jobs 2
"""

from __future__ import annotations

import fnmatch
import heapq
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from ma2cl.core.errors import UserError
from ma2cl.core.jsonio import read_json, write_json
from ma2cl.study.spec import STAGES, Job, Study, load_study


@dataclass
class StudyConfig:
    """Run (or list) the jobs of a study spec: collections, pretraining jobs and fine-tuning runs."""

    spec: Annotated[Path, tyro.conf.Positional]
    """The study spec file (TOML or JSON; see study/spec.py and experiments/studies/)."""
    out: Path = Path("runs/study")
    """Study directory: every job's output, logs and the record of finished jobs."""
    dry_run: bool = False
    """Print one line per job (start, resume or done) and start nothing."""
    jobs: int | None = None
    """Jobs run at once on this machine (unset = its CPUs // the spec's cpus per run)."""
    ray: str | None = None
    """Run the jobs as Ray tasks on the cluster at this address ('auto' = the running one, 'local' = start one
    here). Needs the optional dependency ma2cl[ray]."""
    stages: tuple[str, ...] = STAGES
    """Stages to run (later stages need the outputs of earlier ones)."""
    only: tuple[str, ...] = ()
    """Run (or list) only the jobs whose ids match one of these shell patterns, and the jobs they need, e.g.
    'finetune/flock/mappo/*' or '*/scratch/*' (ids as --dry-run prints them); empty = every job."""
    report: bool = True
    """After running, aggregate the finished fine-tuning runs into DIR/report.md, report.json and figures
    (study/report.py: IQM with bootstrap intervals, probability of improvement over scratch, IQM curves)."""
    report_only: bool = False
    """Only (re)write the report from the runs already in --out; start nothing."""
    batch_seeds: bool = True
    """Run the seeds of one fine-tuning configuration as one batched process (ma2cl finetune --seeds; each seed's
    run directory is the same as a separate run's); --no-batch-seeds = one process per seed."""
    seeds_per_process: int = 0
    """With batched seeds, at most this many in one process (0 = all of a configuration's seeds): e.g. 5 where
    a batch's environments would not fit in memory (10 Flock seeds hold 200 PyBullet clients, about 6.4 GB)."""
    restore: Path | None = None
    """A study report (``report.json``, e.g. one committed under experiments/results/) whose fine-tuning runs are
    taken as finished here where this spec's job has the same id and arguments: their evaluations are written
    into the run directories (no checkpoints) and marked done, so that the report covers them and only the rest
    runs. The jobs they used are not restored: those that new runs need run again."""
    rerun_changed: bool = False
    """Run again the finished jobs whose arguments the spec has changed since, and every job that uses their
    outputs (their outputs are deleted first); without it such a study is refused."""


def done_marker(out: Path, job: Job) -> Path:
    return out / ".study" / "done" / (job.id.replace("/", "__") + ".json")


def portable_args(args: list[str] | tuple[str, ...], root: str) -> list[str]:
    """A job's arguments with the study directory written as ``{out}`` (however ``--out`` was spelled): only where
    an argument is that directory or a path under it (``runs/x2`` stays as it is for the study ``runs/x``)."""
    root = root.rstrip("/")
    return ["{out}" + a[len(root) :] if a == root or a.startswith(root + "/") else a for a in args]


def recorded_args(done: dict, job: Job, out: Path) -> list[str] | None:
    """The arguments a finished job ran with (portable), from its done marker: its ``args``, or for markers
    written before those were recorded, its command line less the flags the runner adds (None: not readable)."""
    if "args" in done:
        return list(done["args"])
    argv = list(done.get("argv", []))[1:]
    argv = argv[:-1] if argv[-1:] == ["--resume"] else argv
    if len(argv) < 2 or argv[-2] != "--out":
        return None
    written, argv, rel = argv[-1], argv[:-2], job.out.relative_to(out)
    if "--seeds" in argv:  # a batch of seeds: --out is the configuration's directory
        argv, rel = argv[: argv.index("--seeds")], rel.parent
    elif job.seed is not None and argv[-2:-1] == ["--seed"]:
        argv = argv[:-2]
    suffix = "/" + rel.as_posix()
    return portable_args(argv, written[: -len(suffix)]) if written.endswith(suffix) else None


def changed_jobs(study: Study, out: Path) -> dict[str, str]:
    """Jobs whose outputs the spec no longer describes: id -> why (a finished job's arguments differ from those it
    ran with, or a finished or interrupted job uses the output of such a job)."""
    why: dict[str, str] = {}
    for job in study.jobs:  # stage order: a job's dependencies come first unless the spec lists them later
        marker = done_marker(out, job)
        if not marker.is_file():
            continue
        ran, now = recorded_args(read_json(marker), job, out), portable_args(job.args, str(out))
        if ran is not None and ran != now:
            diff = next(
                (f"{a!r} -> {b!r}" for a, b in zip(ran, now) if a != b), f"{ran[len(now) :] or now[len(ran) :]}"
            )
            why[job.id] = f"its arguments changed ({diff})"
    grew = True
    while grew:  # and everything downstream of them, finished or interrupted (it would resume on the old output)
        grew = False
        for job in study.jobs:
            hit = [d for d in job.deps if d in why]
            if job.id not in why and hit and job_status(out, job) != "start":
                why[job.id], grew = f"it uses {hit[0]}", True
    return why


def rerun_changed(study: Study, out: Path, changed: dict[str, str], rerun: bool) -> None:
    """Refuse a study whose finished jobs the spec has changed, or (``rerun``) delete their outputs and done
    markers so that they run again."""
    if not changed:
        return
    if not rerun:
        listed = "; ".join(f"{j}: {w}" for j, w in list(changed.items())[:5]) + (" ..." if len(changed) > 5 else "")
        raise UserError(
            f"--out {out}: the outputs of {len(changed)} job(s) differ from the spec now: {listed}. Add "
            f"--rerun-changed to run them again (their outputs are deleted), or restore the spec"
        )
    by_id = {j.id: j for j in study.jobs}
    for job_id, why in changed.items():
        print(f"study: {job_id} runs again: {why}", flush=True)
        done_marker(out, by_id[job_id]).unlink(missing_ok=True)
        shutil.rmtree(by_id[job_id].out, ignore_errors=True)


def restore(study: Study, out: Path, report: Path) -> int:
    """Take ``report``'s run records (:func:`ma2cl.study.report.run_records`) as finished jobs of ``study`` in
    ``out`` (the jobs not started here whose id and arguments match); -> how many. Its normalisation references
    are kept in ``DIR/.study/restored.json`` for the datasets not collected here."""
    from ma2cl.core.runs import MACHINE, machine

    if not report.is_file():
        raise UserError(f"--restore {report}: not found (expected a study's report.json)")
    saved = read_json(report)
    if "runs" not in saved:
        raise UserError(f"--restore {report}: has no 'runs' (a report written before run records were kept)")
    if saved.get("study") != study.name:
        raise UserError(f"--restore {report}: is study {saved.get('study')!r}'s report, not {study.name!r}'s")
    by_id = {j.id: j for j in study.jobs}
    taken = differs = elsewhere = 0
    here = machine()["cpu_capability"]
    for rec in saved["runs"]:
        job = by_id.get(rec["id"])
        if job is None or job_status(out, job) != "start":
            continue
        if rec["args"] != portable_args(job.args, str(out)):
            differs += 1
            continue
        job.out.mkdir(parents=True, exist_ok=True)
        rows = [{"step": s, "eval/mean_return": r} for s, r in zip(rec["steps"], rec["returns"])]
        (job.out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        write_json(job.out / "restored.json", {"from": str(report), "id": job.id})
        machines = rec.get("machine", [])
        write_json(job.out / MACHINE, machines)
        elsewhere += any(m.get("cpu_capability") != here for m in machines)
        done = {k: rec[k] for k in ("id", "seconds", "argv", "args")}
        write_json(done_marker(out, job), {**done, "restored": str(report)})
        taken += 1
    write_json(out / ".study" / "restored.json", {"from": str(report), "references": saved.get("references", {})})
    print(
        f"study {study.name}: restored {taken} finished run(s) from {report}"
        + (f"; {differs} left to run (their arguments differ from the spec's)" if differs else ""),
        flush=True,
    )
    if elsewhere:
        print(
            f"study {study.name}: {elsewhere} restored run(s) ran on CPUs whose instruction set is not this machine's "
            f"({here}): a run made here is not bit-for-bit the one such a machine makes (each is still a seed "
            f"of the same configuration); RUN/machine.json names each run's machine",
            flush=True,
        )
    return taken


def job_status(out: Path, job: Job) -> str:
    """done (recorded as finished), resume (its output exists: interrupted) or start."""
    if done_marker(out, job).is_file():
        return "done"
    if job.out.is_dir() and any(job.out.iterdir()):
        return "resume"
    return "start"


@dataclass(frozen=True)
class Task:
    """What one child process runs: one job, or (``--batch-seeds``) the seeds of one fine-tuning configuration
    as one ``ma2cl finetune ... --seeds`` process, whose ``seed-<s>`` run directories are the jobs' own."""

    members: tuple[Job, ...]
    resume: bool

    @property
    def id(self) -> str:
        first = self.members[0]
        if len(self.members) == 1:
            return first.id
        return f"{first.id.rsplit('/', 1)[0]}/seeds-{'-'.join(str(j.seed) for j in self.members)}"

    @property
    def cpus(self) -> float:
        return self.members[0].cpus

    @property
    def gpus(self) -> float:
        return self.members[0].gpus

    def argv(self) -> list[str]:
        """The ``ma2cl`` command line (without the program name)."""
        if len(self.members) == 1:
            return self.members[0].argv(self.resume)
        first = self.members[0]
        seeds = [str(j.seed) for j in self.members]
        return [
            first.stage,
            *first.args,
            "--seeds",
            *seeds,
            "--out",
            str(first.out.parent),
            *(["--resume"] * self.resume),
        ]


def group_tasks(jobs: list[Job], out: Path, seeds_per_process: int = 0) -> list[Task]:
    """The jobs as tasks: fine-tuning runs that differ only in their seed (same arguments, same parent directory,
    all new or all interrupted) share one process, at most ``seeds_per_process`` of them (0 = all; 1 = a process
    per run)."""
    groups: dict[tuple, list[Job]] = {}
    for job in jobs:
        resume = job_status(out, job) == "resume"
        seeded = job.stage == "finetune" and job.seed is not None and job.out.name == f"seed-{job.seed}"
        key = (job.stage, job.args, job.out.parent, resume) if seeded else (job.id, resume)
        groups.setdefault(key, []).append(job)
    tasks = []
    for key, members in groups.items():
        size = seeds_per_process or len(members)
        tasks += [Task(tuple(members[i : i + size]), key[-1]) for i in range(0, len(members), size)]
    return tasks


def command_line(task: Task) -> list[str]:
    """The child process's command line: this interpreter running the ``ma2cl`` package."""
    return [sys.executable, "-m", "ma2cl", *task.argv()]


def child_env(job: Job | Task) -> dict[str, str]:
    """The child's environment: torch / OpenMP threads = the job's CPUs; no progress bars (logs are files)."""
    threads = str(max(1, int(job.cpus)))
    return {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}


def run_child(argv: list[str], log: str, env: dict[str, str]) -> tuple[int, float]:
    """Run one job's process with its output into ``log``; -> (exit code, seconds)."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {' '.join(argv[2:])}\n")
        f.flush()
        rc = subprocess.run(argv, stdout=f, stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL).returncode
    return rc, time.perf_counter() - t0


class LocalBackend:
    """A thread pool of ``slots`` threads, each waiting on one child process. Submitted tasks wait for a free slot
    in order of ``first`` (tasks that other jobs need go before the rest), then of submission: an upstream job that
    becomes ready late does not wait behind every fine-tuning run already submitted."""

    def __init__(self, slots: int):
        self.slots = slots
        self.pool = ThreadPoolExecutor(max_workers=slots)
        self.running: dict[Future, Task] = {}
        self.waiting: list[tuple[bool, int, Task, list[str], str]] = []  # a heap: (not first, submission, ...)
        self.submitted = 0

    def submit(self, job: Task, argv: list[str], log: str, first: bool = False) -> None:
        heapq.heappush(self.waiting, (not first, self.submitted, job, argv, log))
        self.submitted += 1
        self._start()

    def _start(self) -> None:
        while self.waiting and len(self.running) < self.slots:
            _, _, job, argv, log = heapq.heappop(self.waiting)
            self.running[self.pool.submit(run_child, argv, log, child_env(job))] = job

    def wait_one(self) -> tuple[Task, int, float]:
        """Block until one started task ends, then start the next waiting ones; -> (task, exit code, seconds)."""
        finished, _ = wait(self.running, return_when=FIRST_COMPLETED)
        future = next(iter(finished))
        task = self.running.pop(future)
        self._start()
        return task, *future.result()

    def close(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


class RayBackend:
    """One Ray task per job, with the job's CPU and GPU request; the task runs the job's child process on its node
    (the study directory must be a path every node sees)."""

    def __init__(self, address: str):
        from ma2cl.core.cluster import connect_ray

        self.ray, _ = connect_ray(address)
        self.remote = self.ray.remote(run_child)
        self.running: dict = {}

    def submit(self, job: Task, argv: list[str], log: str, first: bool = False) -> None:
        """``first`` is left to Ray's scheduler, which starts tasks as the cluster's resources allow."""
        ref = self.remote.options(num_cpus=job.cpus, num_gpus=job.gpus).remote(argv, log, child_env(job))
        self.running[ref] = job

    def wait_one(self) -> tuple[Task, int, float]:
        ready, _ = self.ray.wait(list(self.running), num_returns=1)
        return self.running.pop(ready[0]), *self.ray.get(ready[0])

    def close(self) -> None:
        for ref in self.running:
            self.ray.cancel(ref, force=True)


def selected_jobs(study: Study, patterns: tuple[str, ...]) -> set[str] | None:
    """Ids of the jobs ``--only`` runs: those matching one of ``patterns`` (fnmatch) and every job they need;
    None (every job) without patterns."""
    if not patterns:
        return None
    unmatched = [p for p in patterns if not any(fnmatch.fnmatchcase(j.id, p) for j in study.jobs)]
    if unmatched:
        raise UserError(
            f"--only {' '.join(unmatched)}: no job id of study {study.name} matches; expected shell patterns "
            f"over the ids --dry-run prints, e.g. 'finetune/*/scratch/*'"
        )
    deps = {j.id: j.deps for j in study.jobs}
    todo = [j.id for j in study.jobs if any(fnmatch.fnmatchcase(j.id, p) for p in patterns)]
    selected: set[str] = set()
    while todo:
        job_id = todo.pop()
        if job_id not in selected:
            selected.add(job_id)
            todo += deps[job_id]
    return selected


def dry_run(study: Study, out: Path, seeds_per_process: int = 0, only: set[str] | None = None) -> None:
    """One line per process the study would start (a job, or a configuration's seeds): its status and command;
    with ``only``, the jobs with those ids."""
    changed = changed_jobs(study, out)
    jobs = [j for j in study.jobs if only is None or j.id in only]
    pending = [j for j in jobs if job_status(out, j) != "done"]
    for job in (j for j in jobs if job_status(out, j) == "done"):
        note = f" (changed: {changed[job.id]}; --rerun-changed runs it again)" if job.id in changed else ""
        print(f"{'done':<6} {job.id}{note}")
    for task in group_tasks(pending, out, seeds_per_process):
        print(f"{'resume' if task.resume else 'start':<6} {task.id}: ma2cl {' '.join(task.argv())}")
    counts = {s: sum(job_status(out, j) == s for j in jobs) for s in ("start", "resume", "done")}
    of = f" of {len(study.jobs)}" if len(jobs) < len(study.jobs) else ""
    print(
        f"study {study.name}: {len(jobs)}{of} jobs ({', '.join(f'{v} to {k}' for k, v in counts.items())}) in "
        f"{len(group_tasks(pending, out, seeds_per_process))} processes"
    )


@contextmanager
def study_lock(out: Path) -> Iterator[None]:
    """Hold ``DIR/.study/lock`` while a study runs: a second ``ma2cl study`` on the same directory would start
    the same unfinished jobs again (two processes writing one run), so it is refused. The lock is the kernel's
    (flock): it goes with the process, however that ends."""
    import fcntl

    path = out / ".study" / "lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise UserError(
                f"--out {out}: another ma2cl study is running on this directory (pid {holder}); "
                f"wait for it to end, or stop it and rerun (finished jobs are kept)"
            ) from None
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        try:
            yield
        finally:
            f.truncate(0)
            fcntl.flock(f, fcntl.LOCK_UN)


def record(out: Path, study: Study) -> None:
    """``DIR/study.json``: the spec file's text and every job's resolved command (what the study ran)."""
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "study.json"
    text = study.source.read_text()
    if saved.is_file() and read_json(saved).get("name") not in (None, study.name):
        raise UserError(f"--out {out}: holds study {read_json(saved)['name']!r}, not {study.name!r}; choose another")
    jobs = [{"id": j.id, "argv": ["ma2cl", *j.argv()], "deps": list(j.deps)} for j in study.jobs]
    write_json(saved, {"name": study.name, "spec_file": str(study.source), "spec": text, **study.meta, "jobs": jobs})


class Progress:
    """Records each task that ends (the done markers of its jobs) and prints one line for it."""

    def __init__(self, out: Path, total: int):
        self.out, self.total, self.finished = out, total, 0
        self.failed: list[str] = []

    def report(self, task: Task, rc: int, seconds: float) -> None:
        """``seconds``: the process's wall time. A job's done marker keeps the larger of that and its run's
        training time summed over the starts it was resumed through (``perf/wall_s``): the cost of a run whose
        earlier starts were stopped, not only of the start that finished it."""
        from ma2cl.core.runs import trained_seconds

        self.finished += len(task.members)
        if rc == 0:
            seconds = max([seconds, *(trained_seconds(job.out) for job in task.members)])
        for job in task.members:
            if rc == 0:
                args = portable_args(job.args, str(self.out))
                done = {"id": job.id, "seconds": round(seconds, 1), "argv": task.argv(), "args": args}
                write_json(done_marker(self.out, job), done)
            else:
                self.failed.append(job.id)
        state = "done" if rc == 0 else f"FAILED (exit {rc}; log {self.out / 'logs' / (task.id + '.log')})"
        print(f"study: [{self.finished}/{self.total}] {task.id} {state} in {seconds:.0f} s", flush=True)


def schedule(
    study: Study,
    out: Path,
    backend,
    stages: tuple[str, ...],
    seeds_per_process: int = 0,
    only: set[str] | None = None,
) -> list[str]:
    """Start every unfinished job of ``stages`` (and, given ``only``, among those ids) as soon as the jobs it
    refers to are done (the ready ones grouped into tasks: :func:`group_tasks`); -> ids of the jobs that failed
    or could not start."""
    todo = {
        j.id: j
        for j in study.jobs
        if j.stage in stages and (only is None or j.id in only) and job_status(out, j) != "done"
    }
    progress = Progress(out, len(todo))
    needed = {d for j in study.jobs for d in j.deps}  # jobs that others wait on start first
    blocked: list[str] = []
    try:
        while todo or backend.running:
            ready = []
            for job in list(todo.values()):
                bad = [d for d in job.deps if d in progress.failed or d in blocked]
                if bad:
                    print(f"study: {job.id} not started: {', '.join(bad)} did not finish", flush=True)
                    blocked.append(todo.pop(job.id).id)
                elif all(_is_done(out, study, d) for d in job.deps):
                    ready.append(todo.pop(job.id))
            for task in group_tasks(ready, out, seeds_per_process):
                log = str(out / "logs" / (task.id + ".log"))
                backend.submit(task, command_line(task), log, first=any(j.id in needed for j in task.members))
            if not backend.running:  # what is left waits on jobs outside --stages that have not run
                for job in todo.values():
                    print(f"study: {job.id} not started: needs {', '.join(job.deps)} (not in --stages)", flush=True)
                blocked += list(todo)
                break
            progress.report(*backend.wait_one())
    finally:
        backend.close()
    return progress.failed + blocked


def run_study(cfg: StudyConfig) -> Path:
    """Run every job of the spec that has not finished; returns the study directory."""
    unknown = [s for s in cfg.stages if s not in STAGES]
    if unknown:
        raise UserError(f"--stages {' '.join(unknown)}: expected some of {', '.join(STAGES)}")
    if cfg.seeds_per_process < 0:
        raise UserError(f"--seeds-per-process {cfg.seeds_per_process}: expected 0 (all of a configuration's) or more")
    per_process = cfg.seeds_per_process if cfg.batch_seeds else 1
    out = Path(cfg.out)
    study = load_study(cfg.spec, out)
    only = selected_jobs(study, cfg.only)
    if cfg.jobs is not None and cfg.jobs < 1:
        raise UserError(f"--jobs {cfg.jobs}: expected 1 or more")
    if cfg.restore is not None and cfg.dry_run:
        raise UserError("--restore with --dry-run: --dry-run writes nothing; restore with --report-only first")
    if cfg.dry_run:
        dry_run(study, out, per_process, only)
        return out
    if cfg.restore is not None:
        with study_lock(out):
            restore(study, out, cfg.restore)
    if cfg.report_only:
        from ma2cl.study.report import write_report

        write_report(study, out)
        return out
    with study_lock(out):
        rerun_changed(study, out, changed_jobs(study, out), cfg.rerun_changed)
        record(out, study)
        backend = RayBackend(cfg.ray) if cfg.ray else LocalBackend(cfg.jobs or default_slots(study))
        t0 = time.perf_counter()
        failed = schedule(study, out, backend, tuple(cfg.stages), per_process, only)
    finished = sum(job_status(out, j) == "done" for j in study.jobs)
    print(
        f"study {study.name}: {finished}/{len(study.jobs)} jobs done in {time.perf_counter() - t0:.0f} s; "
        f"outputs in {out}, logs in {out / 'logs'}",
        flush=True,
    )
    if cfg.report and any(j.stage == "finetune" and job_status(out, j) == "done" for j in study.jobs):
        from ma2cl.study.report import write_report

        write_report(study, out)
    if failed:
        more = " ..." if len(failed) > 5 else ""
        raise UserError(
            f"study {study.name}: {len(failed)} job(s) did not finish: {', '.join(failed[:5])}{more}; "
            f"fix and rerun the same command to continue"
        )
    return out


def _is_done(out: Path, study: Study, job_id: str) -> bool:
    job = next(j for j in study.jobs if j.id == job_id)
    return job_status(out, job) == "done"


def default_slots(study: Study) -> int:
    """Jobs at once on this machine: its CPUs // the spec's CPUs per run (at least 1)."""
    cpus = float(study.meta.get("cpus", 1.0)) or 1.0
    return max(1, int((os.cpu_count() or 1) // cpus))
