"""``ma2cl pretrain DIR``: pretrain an observation encoder on a trajectory dataset.

    ma2cl pretrain DIR --objective ma2cl --encoder mlp --steps 5000 --batch 128 --out runs/pre

One process, or several with ``torchrun --nproc-per-node P -m ma2cl.core.cli pretrain ...``
(DistributedDataParallel; gloo on CPU, nccl on GPU). The global batch ``--batch`` is split evenly
over the processes. Batch b of step s is the same whatever the number of processes or DataLoader
workers: its window indices (and its masked agents, for objectives that ask for them, as MA2CL does)
are drawn from a NumPy generator seeded with (seed, s), and each process takes its slice. That also
makes resume exact. The job is a few named phases: ``_set_up`` (devices, data, objective, optimiser,
run directory, resume), ``_train`` (the loop of updates), ``_after_step`` (log, validate,
checkpoint when due), ``_summary``.

Per step: AdamW, linear warmup then cosine decay, gradient clipping, EMA of the targets.
``--precision bf16``: the objective's forward under ``torch.autocast`` bf16 (CPU, or a CUDA device with bf16),
weights, gradients and AdamW state stay fp32; default fp32. ``--compile``: ``torch.compile`` of the objective
(auto = on for CUDA, off on CPU).
Logged (RUN/metrics.jsonl and TensorBoard): loss, acc (masked-agent retrieval accuracy),
online_std / target_std (collapse signal), grad_norm, lr, samples_per_s; val_loss / val_acc on
the dataset's val split. Checkpoints: module ``encoder`` (+ ``encoder.json`` = Encoder.describe())
and module ``objective`` (projectors, targets, W, ...), optimiser, scheduler, RNG.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import torch
import tyro

from ma2cl.core.errors import UserError
from ma2cl.core.seeds import process_stream_seed, validation_seed
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.objectives import Objective, ObjectiveOptions, build_objective, get_objective, objective_names

DEFAULT_OBJECTIVE = "ma2cl"


@dataclass
class PretrainConfig:
    """Pretrain an observation encoder on a dataset (MA2CL, MAJOR, CURL or another registered objective)."""

    data: tyro.conf.Positional[Path]
    """Dataset directory (written by 'ma2cl collect' or write_dataset)."""
    out: Path = Path("runs/pretrain")
    """Run directory: config.json, metrics.jsonl, tb/, checkpoints/."""
    objective: str = DEFAULT_OBJECTIVE
    """Pretraining objective (a registered name: ma2cl, major, curl, ...)."""
    encoder: Annotated[EncoderConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=EncoderConfig)
    """Encoder architecture (flags --encoder, --encoder-base, --embed-dim, --hidden, --layers, --blocks, --heads)."""
    loss: ObjectiveOptions | None = None
    """Options of the chosen --objective (its own options dataclass; None = its defaults). '--objective NAME --help'
    lists them."""
    steps: int = 5000
    """Optimiser steps in total (a resumed run continues up to this many)."""
    batch: int = 128
    """Global batch of windows per step (split over processes)."""
    lr: float = 5e-4
    """Peak learning rate of AdamW."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    adam_eps: float = 1e-6
    """AdamW epsilon."""
    warmup: int = 100
    """Linear warmup steps (at most a fifth of --steps)."""
    final_lr_ratio: float = 0.1
    """Cosine decay ends at lr * final_lr_ratio."""
    grad_clip: float = 1.0
    """Clip the gradient norm to this (0 = no clipping; the norm is logged either way)."""
    seed: int = 0
    """Seed of initialisation, batches and masks."""
    seeds: tuple[int, ...] = ()
    """Train these seeds' runs one after another in this process: --out DIR holds DIR/seed-<s>, each the run
    --seed s would make (--resume continues the unfinished ones); empty = the one run of --seed."""
    workers: int = 0
    """DataLoader worker processes reading batches (0 = in-process)."""
    cache: bool = True
    """Read the training split into RAM once (faster sampling); off = read windows from disk."""
    log_every: int = 50
    """Log training metrics every this many steps (averaged over them)."""
    val_every: int = 500
    """Validate on the val split every this many steps (0 = only at the end)."""
    val_batches: int = 8
    """Number of (fixed) batches of the val split per validation."""
    checkpoint_every: int = 1000
    """Save a checkpoint every this many steps (and at the end)."""
    keep_checkpoints: int = 3
    """Keep this many newest checkpoints (0 = keep all)."""
    resume: bool = False
    """Continue the run in --out from its last checkpoint."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to train: auto = cuda when available."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """Arithmetic of the objective's forward: fp32, or bf16 = torch.autocast bf16 (CPU, or CUDA with bf16);
    weights, gradients and the optimiser stay fp32 either way."""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile the objective: auto = on for CUDA."""
    tensorboard: bool = True
    """Also write TensorBoard event files."""
    progress: bool = True
    """Show a progress bar (a log line every 10 s off a terminal)."""

    def __post_init__(self) -> None:
        entry = get_objective(self.objective)
        if not isinstance(self.encoder, EncoderConfig):
            raise UserError(
                f"PretrainConfig.encoder: expected an EncoderConfig (e.g. EncoderConfig(kind='mat')), "
                f"got {self.encoder!r}"
            )
        if self.loss is None:
            self.loss = entry.options()
        elif not isinstance(self.loss, entry.options):
            raise UserError(
                f"PretrainConfig.loss: --objective {self.objective} takes {entry.options.__name__}, "
                f"got {type(self.loss).__name__}"
            )

    @classmethod
    def resolve_config(cls, data: dict, source: str) -> tuple[type[PretrainConfig], dict]:
        """The class to build saved config ``data`` with (``loss`` typed by its objective), and ``data`` in
        the current layout: configs saved with flat encoder fields (``encoder: "mlp"``, ``embed_dim``, ...)
        and one ``loss`` holding every objective's options get the encoder fields nested and keep the
        objective's own options; configs with ``amp`` (saved before ``--precision``) get the precision they ran in."""
        data = _precision_from_amp(dict(data))
        name = data.get("objective", DEFAULT_OBJECTIVE)
        if not isinstance(name, str) or name not in objective_names():
            raise UserError(f"{source}: field 'objective' is {name!r}; expected one of {', '.join(objective_names())}")
        if isinstance(data.get("encoder"), str):
            data["encoder"] = {new: data.pop(old) for old, new in _FLAT_ENCODER_FIELDS.items() if old in data}
            if isinstance(data.get("loss"), dict):
                own = {f.name for f in dataclasses.fields(get_objective(name).options)}
                data["loss"] = {k: v for k, v in data["loss"].items() if k in own}
        return config_class(name), data

    @classmethod
    def resolve_cli(
        cls, args: list[str], default: PretrainConfig | None
    ) -> tuple[type[PretrainConfig], PretrainConfig | None]:
        """The command-line class for ``args``: its ``--loss.*`` flags are the options of the chosen
        ``--objective`` (else the one of ``--config``, else ma2cl). A ``--config`` of another objective
        keeps its other fields and the options both objectives share."""
        if any(arg == "--amp" or arg.startswith("--amp=") for arg in args):
            raise UserError("--amp: replaced by --precision {fp32,bf16} (--amp on = --precision bf16)")
        name = _flag_value(args, "--objective") or (default.objective if default is not None else DEFAULT_OBJECTIVE)
        variant = config_class(name)
        _check_loss_flags(args, name)
        if default is not None and default.objective != name:
            options = get_objective(name).options
            shared = {
                f.name: getattr(default.loss, f.name)
                for f in dataclasses.fields(options)
                if hasattr(default.loss, f.name)
            }
            rest = {
                f.name: getattr(default, f.name)
                for f in dataclasses.fields(default)
                if f.name not in ("objective", "loss")
            }
            default = variant(**rest, objective=name, loss=options(**shared))
        return variant, default


# flag/field of the flat layout (configs saved before the encoder options were nested) -> EncoderConfig field
_FLAT_ENCODER_FIELDS = {
    "encoder": "kind",
    "encoder_base": "base",
    "embed_dim": "embed_dim",
    "hidden": "hidden",
    "layers": "layers",
    "blocks": "blocks",
    "heads": "heads",
}
_CONFIG_CLASSES: dict[tuple, type[PretrainConfig]] = {}


def _precision_from_amp(data: dict) -> dict:
    """``data`` with the field ``amp`` of configs saved before ``precision`` existed turned into the precision that
    run trained in: on = bf16, off = fp32, auto = bf16 on CUDA (its ``device``: cuda, or auto where CUDA is
    available now, as it was resolved then), else fp32."""
    if "amp" not in data:
        return data
    amp = data.pop("amp")
    cuda = data.get("device") == "cuda" or (data.get("device", "auto") == "auto" and torch.cuda.is_available())
    data.setdefault("precision", "bf16" if amp == "on" or (amp == "auto" and cuda) else "fp32")
    return data


def config_class(objective: str) -> type[PretrainConfig]:
    """``PretrainConfig`` with ``loss`` typed as the options of ``objective`` and ``objective`` limited to the
    registered names: the class the command line and saved configs are parsed into."""
    entry = get_objective(objective)
    key = (objective, entry.options, objective_names())
    if key not in _CONFIG_CLASSES:
        choices = Literal[objective_names()]  # type: ignore[valid-type]
        _CONFIG_CLASSES[key] = dataclasses.make_dataclass(
            "PretrainConfig",
            [
                ("objective", choices, field(default=objective)),
                ("loss", entry.options, field(default_factory=entry.options)),
            ],
            bases=(PretrainConfig,),
            namespace={"__module__": __name__, "__doc__": PretrainConfig.__doc__},
        )
    return _CONFIG_CLASSES[key]


def _check_loss_flags(args: list[str], objective: str) -> None:
    """UserError for a ``--loss.*`` flag that is an option of other objectives but not of ``objective``."""
    own = {f.name for f in dataclasses.fields(get_objective(objective).options)}
    for arg in args:
        if not arg.startswith("--loss."):
            continue
        flag = arg.split("=", 1)[0]
        name = flag[len("--loss.") :].replace("-", "_")
        name = name[3:] if name.startswith("no_") and name not in own else name
        if name in own:
            continue
        others = [
            n for n in objective_names() if name in {f.name for f in dataclasses.fields(get_objective(n).options)}
        ]
        if others:
            raise UserError(f"{flag}: an option of --objective {' / '.join(others)}, not of --objective {objective}")


def _flag_value(args: list[str], flag: str) -> str | None:
    """The value of ``flag`` in ``args`` (``--flag V`` or ``--flag=V``; the last one wins), else None."""
    value = None
    for i, arg in enumerate(args):
        if arg == flag and i + 1 < len(args):
            value = args[i + 1]
        elif arg.startswith(flag + "="):
            value = arg.split("=", 1)[1]
    return value


RESUME_IGNORED = (
    "resume",
    "steps",
    "out",
    "workers",
    "progress",
    "log_every",
    "val_every",
    "checkpoint_every",
    "keep_checkpoints",
    "tensorboard",
    "cache",
)


# ----------------------------------------------------------------------------- distributed


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device_kind: str) -> Dist:
    """Join the torchrun process group if launched by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
    return Dist(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", "0")))


# ----------------------------------------------------------------------------- batches


class StepBatches(torch.utils.data.Dataset):
    """Item s = this process's slice of the global batch of step s (a dict of tensors).

    The global batch of step s: ``batch`` window indices and, when the objective asks for
    ``masked_agents`` N_m > 0 (MA2CL), ``mask_index`` [B, N_m], drawn from
    ``np.random.default_rng((seed, s))``; process r of P takes rows r*B/P .. (r+1)*B/P.
    """

    def __init__(
        self, windows, batch: int, seed: int, rank: int = 0, world: int = 1, masked_agents: int = 0, n_agents: int = 0
    ):
        self.windows, self.batch, self.seed = windows, batch, seed
        self.rank, self.world = rank, world
        self.masked_agents, self.n_agents = masked_agents, n_agents

    def __len__(self) -> int:
        return 2**62

    def global_draw(self, step: int) -> tuple[np.ndarray, np.ndarray | None]:
        rng = np.random.default_rng((self.seed, step))
        idx = rng.integers(0, len(self.windows), size=self.batch)
        mask = None
        if self.masked_agents:
            mask = np.argsort(rng.random((self.batch, self.n_agents)), axis=1)[:, : self.masked_agents]
        return idx, mask

    def __getitem__(self, step: int) -> dict[str, torch.Tensor]:
        idx, mask = self.global_draw(int(step))
        per = self.batch // self.world
        rows = slice(self.rank * per, (self.rank + 1) * per)
        out = self.windows.get_batch(idx[rows])
        if mask is not None:
            out["mask_index"] = mask[rows]
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in out.items()}


class _Steps(torch.utils.data.Sampler):
    def __init__(self, start: int, stop: int):
        self.start, self.stop = start, stop

    def __iter__(self):
        return iter(range(self.start, self.stop))

    def __len__(self) -> int:
        return self.stop - self.start


def step_loader(batches: StepBatches, start: int, stop: int, workers: int, pin: bool):
    """Batches of steps start..stop-1 in order. The loader has its own generator: creating it does
    not draw from the global torch RNG (which the objectives' noise uses and checkpoints restore)."""
    gen = torch.Generator().manual_seed(batches.seed)
    return torch.utils.data.DataLoader(
        batches,
        batch_size=None,
        sampler=_Steps(start, stop),
        num_workers=workers,
        pin_memory=pin,
        prefetch_factor=4 if workers else None,
        generator=gen,
    )


# ----------------------------------------------------------------------------- schedule


def lr_factor(step: int, warmup: int, total: int, final: float) -> float:
    """Linear warmup over ``warmup`` steps, then cosine from 1 to ``final`` at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, max(0.0, (step - warmup) / span))
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def _check(cfg: PretrainConfig) -> None:
    for name in ("steps", "batch", "log_every"):
        if getattr(cfg, name) < 1:
            raise UserError(f"--{name.replace('_', '-')} {getattr(cfg, name)}: expected a positive integer")
    for name in ("workers", "warmup", "val_every", "val_batches", "checkpoint_every", "keep_checkpoints"):
        if getattr(cfg, name) < 0:
            raise UserError(f"--{name.replace('_', '-')} {getattr(cfg, name)}: expected >= 0")
    if cfg.lr <= 0:
        raise UserError(f"--lr {cfg.lr}: expected a positive learning rate")


def train_step(
    model, objective, opt, sched, params, batch: dict[str, torch.Tensor], grad_clip: float, autocast
) -> dict[str, torch.Tensor]:
    """One update: loss, backward, clip, AdamW, schedule, EMA of the targets. Returns the metrics (tensors)."""
    with autocast:
        loss, metrics = model(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = clip_grad_norm(params, grad_clip if grad_clip > 0 else math.inf)
    opt.step()
    if sched is not None:
        sched.step()
    objective.ema_update()
    return dict(metrics, grad_norm=grad_norm)


def clip_grad_norm(params: list[torch.nn.Parameter], max_norm: float) -> torch.Tensor:
    """Scale the gradients of ``params`` to a total L2 norm of at most ``max_norm`` (inf = leave them); return the norm
    before clipping. The arithmetic of ``torch.nn.utils.clip_grad_norm_`` (coefficient max_norm / (norm + 1e-6), at
    most 1) for gradients on one device, in two foreach ops without its per-call grouping by device and dtype."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros((), device=params[0].device if params else None)
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    if math.isfinite(max_norm):
        torch._foreach_mul_(grads, torch.clamp(max_norm / (norm + 1e-6), max=1.0))
    return norm


def make_optimizer(params, cfg: PretrainConfig) -> torch.optim.AdamW:
    """AdamW over ``params``: the fused kernel (one op for all tensors) on CPU and CUDA, else the foreach one."""
    fused = all(p.device.type in ("cpu", "cuda") and p.dtype == torch.float32 for p in params)
    return torch.optim.AdamW(
        params, lr=cfg.lr, weight_decay=cfg.weight_decay, eps=cfg.adam_eps, fused=fused or None, foreach=not fused
    )


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


# ----------------------------------------------------------------------------- the job


def pretrain(cfg: PretrainConfig) -> dict:
    """Run the pretraining job ``cfg``; return a summary (run dir, steps, last metrics). With ``--seeds``: every
    seed's run (:func:`pretrain_seeds`)."""
    if cfg.seeds:
        return pretrain_seeds(cfg)
    job = _set_up(cfg)
    try:
        last_log = _train(job)
    finally:
        _close(job)
    return _summary(job, last_log)


def pretrain_seeds(cfg: PretrainConfig) -> dict:
    """``--seeds``: the runs of ``--seed s`` for each seed, into ``--out``/seed-<s>, one after another.

    Sequential, not batched: stacking the seeds' weights under ``torch.func.vmap`` made the MA2CL update slower
    on a CPU (``ma2cl bench pretrain --seeds``, docs/pretrain.md). With ``--resume``, finished runs return at
    once, an interrupted one continues from its last checkpoint and seeds not started yet start."""
    if len(set(cfg.seeds)) != len(cfg.seeds) or any(s < 0 for s in cfg.seeds):
        raise UserError(f"--seeds {' '.join(map(str, cfg.seeds))}: expected distinct seeds >= 0")
    _check(cfg)
    out = Path(cfg.out)
    if (out / "config.json").is_file():
        raise UserError(
            f"--out {out}: holds a single run (config.json); --seeds writes its runs into {out}/seed-<s>: "
            f"give another --out"
        )
    runs = []
    for s in cfg.seeds:
        run_out = out / f"seed-{s}"
        resume = cfg.resume and (run_out / "config.json").is_file()
        runs.append(pretrain(dataclasses.replace(cfg, seed=s, seeds=(), out=run_out, resume=resume)))
    print(f"pretrain: {len(runs)} seeds {list(cfg.seeds)} in {out}/seed-<s>", flush=True)
    return {"run": str(out), "seeds": list(cfg.seeds), "runs": runs}


@dataclass
class _Job:
    """What the training loop of one run works with (built by :func:`_set_up`)."""

    cfg: PretrainConfig
    dist: Dist
    device: torch.device
    autocast: Any
    objective: Objective
    model: torch.nn.Module  # the objective, wrapped by DDP and torch.compile where enabled
    params: list[torch.nn.Parameter]
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LambdaLR
    ckpt: Any  # ma2cl.core.runs.Checkpoint
    run: Any  # ma2cl.core.runs.RunDir on the main process, else None
    start: int
    train_windows: Any
    val_windows: Any  # None when the val split has no windows


def _set_up(cfg: PretrainConfig) -> _Job:
    """Devices and processes, the dataset's windows, encoder and objective, optimiser, run directory, resume."""
    from ma2cl.core.seeding import seed_everything
    from ma2cl.datasets.reader import open_dataset

    _check(cfg)
    _check_resume_steps(cfg)
    dist_info, device, use_compile = _placement(cfg)
    ds = open_dataset(cfg.data)
    seed_everything(cfg.seed)
    encoder = build_encoder(cfg.encoder, ds.spec)
    objective = build_objective(cfg.objective, cfg.loss, encoder, ds.spec).to(device)
    torch.manual_seed(process_stream_seed(cfg.seed, dist_info.rank))  # per-process noise/augmentation streams
    train_windows, val_windows = _windows(ds, objective.window_k, cfg, dist_info)

    params = [p for p in objective.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, min(cfg.warmup, cfg.steps // 5), cfg.steps, cfg.final_lr_ratio)
    )
    run, ckpt, start = _open_run(cfg, dist_info, objective, opt, sched)

    model: torch.nn.Module = objective
    if dist_info.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if device.type == "cuda" else None
        )
    if use_compile:
        model = torch.compile(model)
    autocast = make_autocast(device, cfg.precision)
    return _Job(
        cfg,
        dist_info,
        device,
        autocast,
        objective,
        model,
        params,
        opt,
        sched,
        ckpt,
        run,
        start,
        train_windows,
        val_windows,
    )


def _check_resume_steps(cfg: PretrainConfig) -> None:
    """UserError when ``--resume --steps N`` asks for fewer steps than the run's last checkpoint has done (checked
    before the run directory is touched)."""
    from ma2cl.core.jsonio import read_json
    from ma2cl.core.runs import last_checkpoint

    last = last_checkpoint(cfg.out) if cfg.resume else None
    state = last / "training_state" / "state.json" if last is not None else None
    if state is None or not state.is_file():
        return
    done = int(read_json(state).get("step", 0))
    if cfg.steps < done:
        raise UserError(
            f"--resume --steps {cfg.steps}: the run in {cfg.out} has already done {done} steps; "
            f"give --steps {done} or more to continue it"
        )


def _placement(cfg: PretrainConfig) -> tuple[Dist, torch.device, bool]:
    """The process group (under torchrun), this process's device, and whether compile is on."""
    from ma2cl.core.device import device_kind

    kind = device_kind(cfg.device)
    dist_info = init_distributed(kind)
    device = torch.device(kind, dist_info.local_rank) if kind == "cuda" else torch.device("cpu")
    if kind == "cuda":
        torch.cuda.set_device(device)
    use_compile = cfg.compile == "on" or (cfg.compile == "auto" and kind == "cuda")
    if cfg.batch % dist_info.world:
        raise UserError(f"--batch {cfg.batch}: must be divisible by the {dist_info.world} processes")
    return dist_info, device, use_compile


def make_autocast(device: torch.device, precision: str) -> torch.autocast:
    """The autocast context of ``--precision``: bf16 on ``device`` (CPU, or CUDA with bf16 support), or a disabled
    one for fp32. Autocast only changes the dtype ops compute in: parameters and gradients stay fp32."""
    if precision not in ("fp32", "bf16"):
        raise UserError(f"--precision {precision}: expected fp32 or bf16")
    bf16 = precision == "bf16"
    if bf16 and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise UserError(
            f"--precision bf16: {torch.cuda.get_device_name(device)} has no bf16 support; use --precision fp32"
        )
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16)


def _windows(ds, k: int, cfg: PretrainConfig, dist_info: Dist) -> tuple[Any, Any]:
    """Train and val windows of k+1 steps (val None when that split has too few episodes)."""
    train_windows = ds.windows(k=k, split="train", fields=("obs", "actions"), cache=cfg.cache)
    try:
        val_windows = ds.windows(k=k, split="val", fields=("obs", "actions"), cache=cfg.cache)
    except UserError:  # too few episodes for a val split
        val_windows = None
        if dist_info.main:
            print(f"pretrain: {cfg.data}: the val split has no windows; validation is skipped", file=sys.stderr)
    return train_windows, val_windows


def _open_run(cfg: PretrainConfig, dist_info: Dist, objective: Objective, opt, sched) -> tuple[Any, Any, int]:
    """The run directory (main process), the checkpoint layout, and the step to start from (after --resume)."""
    from ma2cl.core.runs import Checkpoint, RunDir, last_checkpoint, load_checkpoint

    run = (
        RunDir(cfg.out, cfg, resume=cfg.resume, tensorboard=cfg.tensorboard, ignore_on_resume=RESUME_IGNORED)
        if dist_info.main
        else None
    )
    if dist_info.world > 1:
        torch.distributed.barrier()
    ckpt = Checkpoint(
        step=0,
        modules={"encoder": objective.encoder, "objective": objective.state_module()},
        optimizers={"adamw": opt},
        schedulers={"lr": sched},
        state={},
    )
    start = 0
    last = last_checkpoint(cfg.out) if cfg.resume else None
    if last is not None:
        state = load_checkpoint(last, ckpt)
        start = int(state["step"])
        if dist_info.world > 1:  # every process restored rank 0's RNG
            torch.manual_seed(process_stream_seed(cfg.seed, dist_info.rank, start))
    if run is not None and cfg.resume:  # without a checkpoint the run starts over: every earlier row goes
        run.truncate_metrics(start if last is not None else -1)
    return run, ckpt, start


def _train(job: _Job) -> dict:
    """Steps ``start .. steps-1``: one update each, then logging, validation and checkpoints when due."""
    from ma2cl.core.progress import progress

    cfg, k = job.cfg, job.objective.window_k
    batches = StepBatches(
        job.train_windows,
        cfg.batch,
        cfg.seed,
        job.dist.rank,
        job.dist.world,
        job.objective.masked_agents,
        job.objective.spec.n_agents,
    )
    loader = step_loader(batches, job.start, cfg.steps, cfg.workers, pin=job.device.type == "cuda")
    interval = _Interval(job.device)
    last_log: dict = {}
    bar = progress(cfg.steps, "pretrain", unit="step", initial=job.start, enabled=cfg.progress and job.dist.main)
    try:
        for step, batch in enumerate(loader, start=job.start):
            if "t" in batch and bool((batch["t"] < k).any()):
                raise RuntimeError(f"a window of k={k} reaches before its episode's first step")
            interval.add(
                train_step(
                    job.model,
                    job.objective,
                    job.opt,
                    job.sched,
                    job.params,
                    _to_device(batch, job.device),
                    cfg.grad_clip,
                    job.autocast,
                ),
                step,
            )
            bar.update(1)
            last_log = _after_step(job, step + 1, interval, last_log, bar)
    finally:
        bar.close()
    return last_log


def _after_step(job: _Job, done: int, interval: _Interval, last_log: dict, bar) -> dict:
    """Log the interval's means, validate, checkpoint: each when ``done`` steps call for it. Returns the last log."""
    cfg = job.cfg
    log_due = done % cfg.log_every == 0 or done == cfg.steps
    val_due = bool(cfg.val_every and done % cfg.val_every == 0) or done == cfg.steps
    save_due = bool(cfg.checkpoint_every and done % cfg.checkpoint_every == 0) or done == cfg.steps
    if log_due or val_due or save_due:
        bad = interval.first_nonfinite()
        if bad is not None:
            raise UserError(_nonfinite_message(job, bad, "the loss or gradient norm is NaN or infinite"))
    if log_due:
        last_log = interval.means(job.dist, cfg.batch)
        last_log["lr"] = job.sched.get_last_lr()[0]
        if job.run is not None:
            job.run.log(done, **last_log)
        acc = f" acc {last_log['acc']:.3f}" if "acc" in last_log else ""
        bar.set_postfix_str(f"loss {last_log['loss']:.4f}{acc}")
        interval.reset()
    if val_due:
        if job.val_windows is not None and job.dist.main:
            val = validate(job.objective, job.val_windows, cfg, job.device, job.autocast)
            job.run.log(done, **val)
            last_log.update(val)
        interval.restart_clock()
    if save_due:
        _save(job, done)
        interval.restart_clock()
    return last_log


def _save(job: _Job, done: int) -> None:
    """Checkpoint ``done`` (main process; the others wait for it)."""
    from ma2cl.core.runs import nonfinite_keys, save_checkpoint

    bad = [f"{name}.{k}" for name, module in job.ckpt.modules.items() for k in nonfinite_keys(module)]
    if bad:  # never replace a good checkpoints/last with NaN weights
        raise UserError(
            _nonfinite_message(job, done - 1, f"non-finite weights ({', '.join(bad[:3])}), not checkpointed")
        )
    if job.dist.main:
        job.ckpt.step = done
        job.ckpt.module_meta = {"encoder": job.objective.encoder.describe()}
        job.ckpt.state = {"objective": job.cfg.objective, "world_size": job.dist.world}
        save_checkpoint(job.cfg.out, job.ckpt, keep=job.cfg.keep_checkpoints or None)
    if job.dist.world > 1:
        torch.distributed.barrier()


def _nonfinite_message(job: _Job, step: int, what: str) -> str:
    """One line: the (1-based) step ``step + 1`` that went non-finite, its likely cause, the checkpoint that stays."""
    from ma2cl.core.runs import last_checkpoint

    cfg = job.cfg
    bad_input = _nonfinite_input(job, step)
    if bad_input is not None:
        cause = (
            f"its input batch is not finite ({bad_input}): dataset {cfg.data} holds non-finite values "
            f"(collect it again; new datasets refuse them)"
        )
    else:
        cause = (
            f"its input batch is finite, so likely --lr {cfg.lr} is too high: retry with a smaller --lr "
            f"(or a longer --warmup, or --grad-clip)"
        )
    last = last_checkpoint(cfg.out)
    kept = (
        f"{last} is unchanged"
        if last is not None
        else f"no checkpoint was written (remove --out {cfg.out} to start again with other options)"
    )
    return f"pretrain: step {step + 1}: {what}; {cause}; {kept}"


def _nonfinite_input(job: _Job, step: int) -> str | None:
    """Where the global batch of ``step`` (drawn again: batches are a function of the step) holds a NaN or
    infinite value (field, episode, step), else None."""
    idx, _ = StepBatches(job.train_windows, job.cfg.batch, job.cfg.seed).global_draw(step)
    batch = job.train_windows.get_batch(idx)
    k = job.objective.window_k
    for name in ("obs", "actions"):
        x = batch.get(name)
        if x is None or x.dtype.kind != "f" or np.isfinite(x).all():
            continue
        row, j = (int(i) for i in np.argwhere(~np.isfinite(x))[0][:2])
        return f"'{name}' of episode {int(batch['episode'][row])}, step {int(batch['t'][row]) - k + j}"
    return None


def _close(job: _Job) -> None:
    if job.run is not None:
        job.run.close()
    if job.dist.world > 1 and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def _summary(job: _Job, last_log: dict) -> dict:
    """The job's return value; rank 0 also prints it as one line."""
    cfg = job.cfg
    summary = {"run": str(cfg.out), "step": max(job.start, cfg.steps), **last_log}
    if job.dist.rank == 0 and job.start >= cfg.steps:
        print(
            f"pretrain: {cfg.out} already holds {job.start} steps (--steps {cfg.steps}); nothing to train; "
            f"pass a larger --steps to continue",
            flush=True,
        )
    elif job.dist.rank == 0:
        shown = " ".join(
            f"{k} {float(v):.4g}" for k, v in last_log.items() if k in ("loss", "acc", "val_loss", "val_acc")
        )
        print(
            f"pretrain: {summary['step']} steps of {cfg.objective}/{cfg.encoder.kind} {shown}; "
            f"encoder in {cfg.out / 'checkpoints' / 'last'}, metrics in {cfg.out / 'metrics.jsonl'}",
            flush=True,
        )
    return summary


class _Interval:
    """Sums of the step metrics since the last log line, kept on the device (one sync per log line)."""

    def __init__(self, device: torch.device):
        self.device = device
        self.first_bad = torch.full((), -1, dtype=torch.long, device=device)  # first step with a non-finite loss
        self.reset()

    def reset(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0
        self.restart_clock()

    def restart_clock(self) -> None:
        """Start timing anew (after validation or a checkpoint, which samples_per_s does not count)."""
        self.t0 = time.perf_counter()

    def add(self, metrics: dict, step: int) -> None:
        """Add step ``step``'s metrics; remember it if its loss or gradient norm is not finite (on the device)."""
        loss = metrics.get("loss", metrics["grad_norm"])
        bad = ~(torch.isfinite(torch.as_tensor(loss, device=self.device)) & torch.isfinite(metrics["grad_norm"]))
        self.first_bad = torch.where(bad & (self.first_bad < 0), step, self.first_bad)
        for name, v in metrics.items():
            v = v.detach().float() if torch.is_tensor(v) else torch.tensor(float(v), device=self.device)
            self.sums[name] = self.sums[name] + v if name in self.sums else v
        self.count += 1

    def first_nonfinite(self) -> int | None:
        """The first (0-based) step whose loss or gradient norm was NaN or infinite, else None (one device sync)."""
        step = int(self.first_bad)
        return step if step >= 0 else None

    def means(self, dist_info: Dist, batch: int) -> dict[str, float]:
        """Interval means (averaged over processes) and samples_per_s of the interval."""
        out = _reduce_log(self.sums, self.count, dist_info)
        out["samples_per_s"] = self.count * batch / max(time.perf_counter() - self.t0, 1e-9)
        return out


def _reduce_log(sums: dict[str, torch.Tensor], count: int, dist_info: Dist) -> dict[str, float]:
    """Interval means of the accumulated metrics (averaged over processes): one device sync."""
    names = sorted(sums)
    vec = torch.stack([sums[n] for n in names]) / count
    if dist_info.world > 1:
        torch.distributed.all_reduce(vec)
        vec = vec / dist_info.world
    return dict(zip(names, vec.tolist()))


@torch.no_grad()
def validate(objective: Objective, windows, cfg: PretrainConfig, device: torch.device, autocast) -> dict:
    """Mean loss (and accuracy, if the objective reports one) over ``val_batches`` fixed batches of the val split."""
    batches = StepBatches(
        windows,
        cfg.batch,
        validation_seed(cfg.seed),
        masked_agents=objective.masked_agents,
        n_agents=objective.spec.n_agents,
    )
    loss, acc = [], []
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(validation_seed(cfg.seed))  # the same noise at every validation
        for i in range(max(1, cfg.val_batches)):
            with autocast:
                l_, m = objective.loss(_to_device(batches[i], device))
            loss.append(l_.float())
            if "acc" in m:
                acc.append(m["acc"].float())
    out = {"val_loss": float(torch.stack(loss).mean())}
    if acc:
        out["val_acc"] = float(torch.stack(acc).mean())
    return out
