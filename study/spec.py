"""Study spec files: a grid of ``ma2cl`` jobs (collections, pretraining jobs, fine-tuning runs, probes) in TOML or
JSON.

A study is four stages of ordinary jobs (collect, pretrain, finetune, probe), each the command line of the
``ma2cl`` subcommand of that name::

    [study]
    name = "cheetah6x1"
    seeds = [0, 1, 2, 3, 4]     # the fine-tuning seeds (and of pretraining jobs with per_seed = true)
    cpus = 1                    # CPUs one run asks for (local pool size = the machine's CPUs // cpus; Ray request)
    gpus = 0                    # GPUs one run asks for (Ray)

    [collect.random]            # -> OUT/collect/random
    args = ["mamujoco/HalfCheetah-6x1", "--policy", "random", "--episodes", "100"]

    [pretrain.ma2cl-random-mappo]   # -> OUT/pretrain/ma2cl-random-mappo (per_seed: .../seed-<s>)
    args = ["{collect.random}", "--objective", "ma2cl", "--encoder", "mlp", "--steps", "5000"]
    per_seed = false

    [finetune]                  # env x algo x variant x seed -> OUT/finetune/<env>/<algo>/<variant>/seed-<s>
    envs = ["mamujoco/HalfCheetah-6x1"]
    algos = ["mappo"]
    args = ["--steps", "1000000"]         # every run
    algo_args = {mat = ["--clip", "0.2"]}  # runs of that algorithm
    env_args = {}                          # runs on that environment
    normalise = {"mamujoco/HalfCheetah-6x1" = ["{collect.random}", "{collect.expert}"]}  # score 0 and 1
    compare = [["ma2cl-frozen", "untrained-frozen"]]  # P(A > B) in the report, beside every P(> scratch)

    [finetune.variants]
    scratch = []
    ma2cl-frozen = {args = ["--encoder", "{pretrain.ma2cl-random-{algo}}", "--encoder-mode", "frozen"]}
    aux = {args = ["--aux", "ma2cl"], seeds = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]}  # more seeds than the study's

    [train.expert-mappo]        # one named fine-tuning run (e.g. the policy a data tier is collected with)
    args = ["mamujoco/HalfCheetah-6x1", "--algo", "mappo", "--steps", "2000000", "--log-dataset", "{out}/replay"]

    [probe.random-data]         # -> OUT/probe/random-data: linear probes of encoders on a dataset
    args = ["{pretrain.ma2cl-random-mappo}", "--data", "{collect.random}", "--baseline", "random"]

In arguments, ``{env}``, ``{algo}``, ``{variant}``, ``{seed}`` and ``{out}`` (the job's own output directory) are
replaced first, then ``{collect.NAME}``, ``{pretrain.NAME}`` and ``{train.NAME}`` by that job's output directory:
the reference is also the dependency, so jobs may appear in any order (circular references are refused). A job
starts as soon as the jobs it refers to are done. A variant given as a table may name ``algos`` / ``envs`` it
applies to and its own ``seeds`` (instead of the study's: e.g. more seeds for the variants a comparison hinges
on). The runner adds ``--out`` and, for the fine-tuning grid and ``per_seed`` jobs, ``--seed``; those flags are
refused in the spec.

A spec may build on another: ``extends = "cheetah6x1-small.toml"`` in ``[study]`` (a path relative to the spec)
takes the base's ``[collect.NAME]``, ``[pretrain.NAME]`` and ``[train.NAME]`` jobs that this spec refers to,
directly or through each other, with the base's arguments (so a copy of the base study's directory is reused as
it is; the default ``cpus`` / ``gpus`` of a job are this spec's); the base's other jobs, its ``[study]`` table and
its ``[finetune]`` grid are not taken, and a job this spec defines under the same name replaces the base's.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ma2cl.core.errors import UserError

STAGES = ("collect", "pretrain", "finetune", "probe")
"""The ``ma2cl`` commands a job runs."""
RESUMABLE = ("collect", "pretrain", "finetune")
"""Stages whose command continues an interrupted job with ``--resume`` (a probe is rerun whole: it is short)."""
REFERENCE = re.compile(r"\{(collect|pretrain|train)\.([A-Za-z0-9_-]+)\}")
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")
RUNNER_FLAGS = ("--out", "--resume")
"""Flags the runner sets itself (and ``--seed`` for per-seed jobs and the fine-tuning grid)."""


@dataclass(frozen=True)
class Job:
    """One run the study starts: ``ma2cl <command> <args> --out <out> [--seed S]``."""

    id: str
    """Unique, path-like: ``collect/random``, ``finetune/HalfCheetah-6x1/mappo/scratch/seed-0``."""
    stage: str
    """collect, pretrain or finetune (also the ``ma2cl`` subcommand)."""
    args: tuple[str, ...]
    """Arguments with every placeholder resolved (without ``--out`` / ``--seed``)."""
    out: Path
    seed: int | None
    """The ``--seed`` the runner adds (None: the spec's arguments decide)."""
    deps: tuple[str, ...] = ()
    """Ids of the jobs whose outputs the arguments name."""
    cpus: float = 1.0
    gpus: float = 0.0

    def argv(self, resume: bool = False) -> list[str]:
        """The ``ma2cl`` command line (without the program name)."""
        seed = ["--seed", str(self.seed)] if self.seed is not None else []
        resume = resume and self.stage in RESUMABLE
        return [self.stage, *self.args, *seed, "--out", str(self.out), *(["--resume"] if resume else [])]


@dataclass
class Study:
    """A parsed spec: its name and the jobs of every stage, in stage order."""

    name: str
    source: Path
    jobs: list[Job] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)
    """The ``[study]`` table (seeds, cpus, gpus, description, ...)."""
    normalise: dict[str, tuple[Path, Path]] = field(default_factory=dict)
    """``[finetune] normalise``: environment slug -> the datasets whose mean returns are its scores' 0 and 1."""
    compare: list[tuple[str, str]] = field(default_factory=list)
    """``[finetune] compare``: pairs of variants (A, B) whose probability P(A > B) the report gives, besides every
    variant's P(> scratch)."""

    def stage(self, name: str) -> list[Job]:
        return [j for j in self.jobs if j.stage == name]


def read_spec_file(path: Path) -> dict:
    """The spec file's table (TOML, or JSON for ``.json``); UserError naming the file on a syntax error."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: study spec not found (expected a TOML or JSON file)")
    try:
        if path.suffix == ".json":
            data = json.loads(path.read_text())
        else:
            data = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not a valid {'JSON' if path.suffix == '.json' else 'TOML'} file ({e})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a table at the top level")
    return data


class SpecReader:
    """Validates a spec's tables, naming the file and key of every problem."""

    def __init__(self, path: Path, data: dict):
        self.path, self.data = Path(path), data

    def fail(self, where: str, what: str) -> UserError:
        return UserError(f"{self.path}: [{where}]: {what}")

    def table(self, where: str, value: Any, allowed: tuple[str, ...]) -> dict:
        if not isinstance(value, dict):
            raise self.fail(where, f"expected a table, got {type(value).__name__}")
        unknown = sorted(set(value) - set(allowed))
        if unknown:
            raise self.fail(where, f"unknown key(s) {', '.join(unknown)}; expected {', '.join(allowed)}")
        return value

    def strings(self, where: str, value: Any, runner_flags: bool = True, seeded: bool = False) -> list[str]:
        """A list of strings; with ``runner_flags``, none of the flags the runner sets (``seeded``: with --seed)."""
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(where, f"expected a list of strings, got {value!r}")
        flags = (*RUNNER_FLAGS, "--seed") if seeded else RUNNER_FLAGS
        taken = [v for v in value if v.split("=")[0] in flags] if runner_flags else []
        if taken:
            raise self.fail(where, f"{', '.join(taken)}: set by the study runner, leave it out")
        return list(value)

    def name(self, where: str, name: str) -> str:
        if not NAME.match(name):
            raise self.fail(where, f"name {name!r}: expected letters, digits, '-' or '_'")
        return name

    def seeds(self, study: dict, where: str = "study") -> list[int]:
        seeds = study.get("seeds", [0])
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
            raise self.fail(where, f"seeds: expected a non-empty list of integers >= 0, got {seeds!r}")
        if len(set(seeds)) != len(seeds):
            raise self.fail(where, f"seeds: {seeds} repeats a seed")
        return seeds

    def number(self, where: str, key: str, value: Any, default: float) -> float:
        value = default if value is None else value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
            raise self.fail(where, f"{key}: expected a number >= 0, got {value!r}")
        return float(value)


def env_slug(env_id: str) -> str:
    """``mamujoco/HalfCheetah-6x1`` -> ``HalfCheetah-6x1`` (the run directory level of the environment)."""
    return env_id.split("/", 1)[-1].replace("/", "-")


NAMED_KINDS = {"collect": "collect", "pretrain": "pretrain", "train": "finetune", "probe": "probe"}
"""Tables of named jobs -> their ``ma2cl`` command (``[train.NAME]``: one fine-tuning run, e.g. the policy that
collects a tier's data; ``[probe.NAME]``: linear probes of pretrained encoders on a dataset)."""


def spec_data(path: Path, _seen: tuple[Path, ...] = ()) -> dict:
    """The spec file's table with ``[study] extends`` resolved: the named jobs of the base spec (a path relative to
    this file) that this spec refers to, directly or through each other, are added as the base defines them; a
    name this spec defines itself is its own. The base is validated as a spec of its own first."""
    path = Path(path)
    data = read_spec_file(path)
    meta = data.get("study", {})
    if not isinstance(meta, dict) or "extends" not in meta:
        return data
    r = SpecReader(path, data)
    if not isinstance(meta["extends"], str):
        raise r.fail("study", f"extends: expected the path of another spec file, got {meta['extends']!r}")
    base_path, chain = (path.parent / meta["extends"]).resolve(), (*_seen, path.resolve())
    if base_path in chain:
        raise r.fail("study", f"extends: {meta['extends']}: circular ({' -> '.join(p.name for p in chain)})")
    if not base_path.is_file():
        raise r.fail("study", f"extends: {base_path}: no such spec file")
    load_study(base_path, Path("base"), chain)
    base = spec_data(base_path, chain)
    merged = {**data, "study": {k: v for k, v in meta.items() if k != "extends"}}
    own = {kind: data.get(kind, {}) if isinstance(data.get(kind, {}), dict) else {} for kind in BASE_KINDS}
    grid = _grid_values(data)
    wanted = _references_in({k: v for k, v in data.items() if k != "study"}, base, grid)
    todo = list(wanted)
    while todo:
        kind, name = todo.pop()
        if name not in own[kind]:
            found = _references_in(base[kind][name], base, grid) - wanted
            todo, wanted = todo + list(found), wanted | found
    for kind in BASE_KINDS:
        inherited = {n: t for n, t in base.get(kind, {}).items() if (kind, n) in wanted and n not in own[kind]}
        if inherited:
            merged[kind] = {**inherited, **own[kind]}
    return merged


BASE_KINDS = ("collect", "pretrain", "train")
"""The named jobs a spec can take from the one it extends (those that ``{KIND.NAME}`` refers to)."""
PATTERN = re.compile(r"\{(collect|pretrain|train)\.((?:[A-Za-z0-9_-]|\{[a-z_]+\})+)\}")
"""A reference before the grid's variables are replaced: ``{pretrain.ma2cl-medium-{algo}}``."""


def _grid_values(data: dict) -> dict[str, list[str]]:
    """The values ``{algo}``, ``{env}``, ``{variant}`` and ``{seed}`` take in a spec (its ``[finetune]`` grid)."""

    def table(value: Any) -> dict:
        return value if isinstance(value, dict) else {}

    t, meta = table(data.get("finetune")), table(data.get("study"))
    variants = table(t.get("variants"))
    seeds = [meta.get("seeds", [0]), *(table(v).get("seeds", []) for v in variants.values())]
    values = {"algo": t.get("algos", ["mappo"]), "env": t.get("envs", []), "variant": list(variants)}
    values["seed"] = [s for group in seeds if isinstance(group, list) for s in group]
    return {k: [str(v) for v in vs] for k, vs in values.items() if isinstance(vs, list)}


def _references_in(value: Any, base: dict, grid: dict[str, list[str]]) -> set[tuple[str, str]]:
    """(kind, name) of the base's jobs that the ``{collect.NAME}``-style references in the strings of a spec's
    (nested) value name, with the grid's variables in a name taking each of their values."""
    if isinstance(value, str):
        found = set()
        for m in PATTERN.finditer(value):
            parts = re.split(r"(\{[a-z_]+\})", m.group(2))
            name = "".join(
                f"(?:{'|'.join(map(re.escape, grid.get(p[1:-1], [])))})" if p.startswith("{") else re.escape(p)
                for p in parts
            )
            found |= {(m.group(1), n) for n in base.get(m.group(1), {}) if re.fullmatch(name, n)}
        return found
    items = value.values() if isinstance(value, dict) else value if isinstance(value, list) else []
    return set().union(*(_references_in(v, base, grid) for v in items))


def load_study(path: Path, out: Path, _seen: tuple[Path, ...] = ()) -> Study:
    """Parse and validate the spec at ``path``; the jobs' outputs are under ``out``."""
    path = Path(path)
    data = spec_data(path, _seen)
    r = SpecReader(path, data)
    r.table("top level", data, ("study", *NAMED_KINDS, "finetune"))
    meta = r.table("study", data.get("study", {}), ("name", "description", "seeds", "cpus", "gpus"))
    name = r.name("study", str(meta.get("name", path.stem)))
    seeds = r.seeds(meta)
    cpus, gpus = r.number("study", "cpus", meta.get("cpus"), 1.0), r.number("study", "gpus", meta.get("gpus"), 0.0)
    study = Study(name, path, meta={**meta, "name": name, "seeds": seeds, "cpus": cpus, "gpus": gpus})
    named = _named_tables(r, data)
    outputs = _named_outputs(named, Path(out), seeds)
    for kind, name_, t in named:
        study.jobs += _named_jobs(r, kind, name_, t, outputs, seeds, cpus, gpus)
    if "finetune" in data:
        study.jobs += _finetune_jobs(r, data["finetune"], Path(out), seeds, cpus, gpus, outputs)
        study.normalise = _normalise(r, data["finetune"], outputs)
        study.compare = _compare(r, data["finetune"])
    if not study.jobs:
        raise UserError(
            f"{path}: no jobs (expected [collect.NAME], [pretrain.NAME], [train.NAME], [probe.NAME] or [finetune])"
        )
    _check_acyclic(r, study.jobs)
    return study


def _named_tables(r: SpecReader, data: dict) -> list[tuple[str, str, dict]]:
    """(kind, name, table) of every ``[collect.NAME]``, ``[pretrain.NAME]``, ``[train.NAME]`` and ``[probe.NAME]``."""
    named = []
    for kind in NAMED_KINDS:
        tables = data.get(kind, {})
        for name, table in r.table(kind, tables, tuple(tables) if isinstance(tables, dict) else ()).items():
            where = f"{kind}.{r.name(kind, name)}"
            named.append((kind, name, r.table(where, table, ("args", "per_seed", "cpus", "gpus"))))
    return named


def _named_outputs(named: list[tuple[str, str, dict]], out: Path, seeds: list[int]) -> dict[str, dict[str, Any]]:
    """kind -> name -> the job's id and output directory (per seed: seed -> them), known before any argument is
    resolved, so that jobs may refer to each other in any order of the file."""
    outputs: dict[str, dict[str, Any]] = {kind: {} for kind in NAMED_KINDS}
    for kind, name, t in named:
        if t.get("per_seed", False) is True:
            outputs[kind][name] = {s: (f"{kind}/{name}/seed-{s}", out / kind / name / f"seed-{s}") for s in seeds}
        else:
            outputs[kind][name] = (f"{kind}/{name}", out / kind / name)
    return outputs


def _named_jobs(
    r: SpecReader, kind: str, name: str, t: dict, outputs: dict, seeds: list[int], cpus: float, gpus: float
) -> list[Job]:
    """The job of a ``[KIND.NAME]`` table (one per study seed with ``per_seed = true``, which adds ``--seed``)."""
    where = f"{kind}.{name}"
    per_seed = t.get("per_seed", False)
    if not isinstance(per_seed, bool):
        raise r.fail(where, f"per_seed: expected true or false, got {per_seed!r}")
    raw = r.strings(where, t.get("args", []), seeded=per_seed)
    jobs = []
    for seed in seeds if per_seed else [None]:
        job_id, job_out = outputs[kind][name][seed] if per_seed else outputs[kind][name]
        values = {"out": str(job_out), **({"seed": str(seed)} if seed is not None else {})}
        args, deps = _references(r, where, _substitute(r, where, raw, values), outputs, seed)
        resources = (_cpus(r, where, t, cpus), r.number(where, "gpus", t.get("gpus"), gpus))
        jobs.append(Job(job_id, NAMED_KINDS[kind], tuple(args), job_out, seed, deps, *resources))
    return jobs


def _cpus(r: SpecReader, where: str, table: dict, default: float) -> float:
    return r.number(where, "cpus", table.get("cpus"), default)


def _check_acyclic(r: SpecReader, jobs: list[Job]) -> None:
    """UserError naming a job that depends on itself through its references."""
    deps = {j.id: j.deps for j in jobs}
    state: dict[str, int] = {}

    def visit(job_id: str, path: tuple[str, ...]) -> None:
        if state.get(job_id) == 2:
            return
        if state.get(job_id) == 1:
            raise r.fail(
                job_id.rsplit("/seed-", 1)[0].replace("/", ".", 1), f"circular references: {' -> '.join(path)}"
            )
        state[job_id] = 1
        for d in deps.get(job_id, ()):
            visit(d, (*path, d))
        state[job_id] = 2

    for j in jobs:
        visit(j.id, (j.id,))


def _substitute(r: SpecReader, where: str, args: list[str], values: dict[str, str]) -> list[str]:
    """Replace ``{env}``-style variables; an unknown one is an error naming it."""
    out = []
    for a in args:
        for key, value in values.items():
            a = a.replace("{" + key + "}", value)
        left = [m for m in re.findall(r"\{([a-z_]+)\}", a)]
        if left:
            raise r.fail(where, f"{a!r}: unknown variable {{{left[0]}}}; expected one of {sorted(values)}")
        out.append(a)
    return out


def _references(
    r: SpecReader, where: str, args: list[str], outputs: dict[str, dict[str, Any]], seed: int | None
) -> tuple[list[str], tuple[str, ...]]:
    """Replace ``{collect.NAME}`` / ``{pretrain.NAME}`` / ``{train.NAME}`` by that job's output directory;
    -> (args, dependency ids)."""
    deps: list[str] = []

    def replace(m: re.Match) -> str:
        kind, name = m.group(1), m.group(2)
        if name not in outputs[kind]:
            known = ", ".join(sorted(outputs[kind])) or "none"
            raise r.fail(where, f"{{{kind}.{name}}}: no [{kind}.{name}] in the spec (defined: {known})")
        target = outputs[kind][name]
        if isinstance(target, dict):  # a per-seed job: the one of this run's seed
            if seed is None or seed not in target:
                raise r.fail(where, f"{{{kind}.{name}}} is per seed; only a job with one of its seeds can use it")
            target = target[seed]
        deps.append(target[0])
        return str(target[1])

    return [REFERENCE.sub(replace, a) for a in args], tuple(dict.fromkeys(deps))


def _variants(r: SpecReader, table: Any) -> dict[str, dict[str, Any]]:
    """``[finetune.variants]``: name -> {args, algos (None = all), envs (None = all), seeds (None = the study's)}."""
    if not isinstance(table, dict) or not table:
        raise r.fail("finetune.variants", "expected a table of at least one variant (e.g. scratch = [])")
    variants = {}
    for name, v in table.items():
        where = f"finetune.variants.{r.name('finetune.variants', name)}"
        if isinstance(v, list):
            v = {"args": v}
        t = r.table(where, v, ("args", "algos", "envs", "seeds"))
        variants[name] = {
            "seeds": r.seeds({"seeds": t["seeds"]}, where) if "seeds" in t else None,
            "args": r.strings(where, t.get("args", []), seeded=True),
            "algos": r.strings(where, t["algos"], runner_flags=False) if "algos" in t else None,
            "envs": r.strings(where, t["envs"], runner_flags=False) if "envs" in t else None,
        }
    return variants


def _normalise(r: SpecReader, table: dict, outputs: dict) -> dict[str, tuple[Path, Path]]:
    """``normalise = {ENV = ["{collect.random}", "{collect.expert}"]}``: the datasets whose mean returns (their
    behaviour policies') score 0 and 1 on that environment, for normalised returns in the report."""
    where = "finetune.normalise"
    envs = r.strings("finetune.envs", table.get("envs", []), runner_flags=False)
    refs = _per_key_args(r, where, table.get("normalise", {}), envs)
    found = {}
    for env, pair in refs.items():
        if len(pair) != 2:
            raise r.fail(where, f"{env}: expected [low dataset, high dataset] (e.g. the random and expert tiers)")
        if any(REFERENCE.search(a) is None for a in pair):
            raise r.fail(where, f"{env}: {pair}: expected references to datasets such as {{collect.random}}")
        paths, _ = _references(r, f"{where}.{env}", pair, outputs, None)
        found[env_slug(env)] = (Path(paths[0]), Path(paths[1]))
    return found


def _compare(r: SpecReader, table: dict) -> list[tuple[str, str]]:
    """``compare = [["A", "B"], ...]``: pairs of distinct variants of the grid (e.g. a pretrained encoder frozen
    and the untrained one frozen, its control)."""
    where = "finetune.compare"
    pairs = table.get("compare", [])
    if not isinstance(pairs, list):
        raise r.fail(where, f"{pairs!r}: expected a list of [variant, variant] pairs")
    names = list(table["variants"])
    found = []
    for pair in pairs:
        if not (isinstance(pair, list) and len(pair) == 2 and pair[0] != pair[1]):
            raise r.fail(where, f"{pair!r}: expected a pair of two different variant names")
        unknown = [n for n in pair if n not in names]
        if unknown:
            raise r.fail(where, f"{unknown[0]!r}: not a variant of [finetune.variants] ({', '.join(names)})")
        found.append((str(pair[0]), str(pair[1])))
    return found


def _per_key_args(r: SpecReader, where: str, table: Any, keys: list[str]) -> dict[str, list[str]]:
    """``algo_args`` / ``env_args``: a table of argument lists for keys of the grid."""
    t = r.table(where, table, tuple(keys))
    return {k: r.strings(f"{where}.{k}", v, seeded=True) for k, v in t.items()}


def _finetune_jobs(
    r: SpecReader, table: Any, out: Path, seeds: list[int], cpus: float, gpus: float, outputs: dict
) -> list[Job]:
    """The grid env x algo x variant x seed."""
    keys = ("envs", "algos", "args", "algo_args", "env_args", "variants", "cpus", "gpus", "normalise", "compare")
    t = r.table("finetune", table, keys)
    envs = r.strings("finetune.envs", t.get("envs", []), runner_flags=False)
    algos = r.strings("finetune.algos", t.get("algos", ["mappo"]), runner_flags=False)
    if not envs or not algos:
        raise r.fail("finetune", "envs and algos: expected non-empty lists")
    common = r.strings("finetune.args", t.get("args", []), seeded=True)
    algo_args = _per_key_args(r, "finetune.algo_args", t.get("algo_args", {}), algos)
    env_args = _per_key_args(r, "finetune.env_args", t.get("env_args", {}), envs)
    variants = _variants(r, t.get("variants"))
    run_cpus, run_gpus = _cpus(r, "finetune", t, cpus), r.number("finetune", "gpus", t.get("gpus"), gpus)
    jobs = []
    for env in envs:
        for algo in algos:
            for vname, v in variants.items():
                if (v["algos"] is not None and algo not in v["algos"]) or (
                    v["envs"] is not None and env not in v["envs"]
                ):
                    continue
                where = f"finetune.variants.{vname}"
                raw = [env, "--algo", algo, *common, *env_args.get(env, []), *algo_args.get(algo, []), *v["args"]]
                for seed in v["seeds"] or seeds:
                    rel = Path(env_slug(env)) / algo / vname / f"seed-{seed}"
                    values = {
                        "env": env,
                        "algo": algo,
                        "variant": vname,
                        "seed": str(seed),
                        "out": str(out / "finetune" / rel),
                    }
                    args, deps = _references(r, where, _substitute(r, where, raw, values), outputs, seed)
                    jobs.append(
                        Job(
                            f"finetune/{rel.as_posix()}",
                            "finetune",
                            tuple(args),
                            out / "finetune" / rel,
                            seed,
                            deps,
                            run_cpus,
                            run_gpus,
                        )
                    )
    if not jobs:
        raise r.fail("finetune", "the variants' algos / envs leave no run")
    return jobs
