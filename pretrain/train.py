"""``ma2cl pretrain DIR``: pretrain an observation encoder on a trajectory dataset.

    ma2cl pretrain DIR --objective ma2cl --encoder mlp --steps 5000 --batch 128 --out runs/pre

One process, or several with ``torchrun --nproc-per-node P -m ma2cl.core.cli pretrain ...``
(DistributedDataParallel; gloo on CPU, nccl on GPU). The global batch ``--batch`` is split evenly
over the processes. Batch b of step s is the same whatever the number of processes or DataLoader
workers: its window indices (and, for MA2CL, its masked agents) are drawn from a NumPy generator
seeded with (seed, s), and each process takes its slice. That also makes resume exact.

Per step: AdamW, linear warmup then cosine decay, gradient clipping, EMA of the targets; bf16
autocast and ``torch.compile`` on a GPU (``--amp`` / ``--compile``: auto = on for CUDA, off on CPU).
Logged (RUN/metrics.jsonl and TensorBoard): loss, acc (masked-agent retrieval accuracy),
online_std / target_std (collapse signal), grad_norm, lr, samples_per_s; val_loss / val_acc on
the dataset's val split. Checkpoints: module ``encoder`` (+ ``encoder.json`` = Encoder.describe())
and module ``objective`` (projectors, targets, W, ...), optimiser, scheduler, RNG.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro

from ma2cl.core.errors import UserError
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.objectives import ObjectiveConfig, build_objective

VAL_SEED_OFFSET = 1_000_003


@dataclass
class PretrainConfig:
    """Pretrain an observation encoder on a dataset (MA2CL, MAJOR or CURL)."""

    data: tyro.conf.Positional[Path]
    """Dataset directory (written by 'ma2cl collect' or write_dataset)."""
    out: Path = Path("runs/pretrain")
    """Run directory: config.json, metrics.jsonl, tb/, checkpoints/."""
    objective: Literal["ma2cl", "major", "curl"] = "ma2cl"
    """Pretraining objective."""
    encoder: Literal["mlp", "cnn", "mat"] = "mlp"
    """Encoder: mlp (per-agent, state obs), cnn (per-agent, images), mat (MAT encoder, either obs)."""
    encoder_base: Literal["auto", "mlp", "cnn"] = "auto"
    """(mat) Per-agent observation embedding; auto = mlp for state vectors, cnn for images."""
    embed_dim: int = 64
    """Embedding size per agent."""
    hidden: int = 64
    """(mlp) Hidden width."""
    layers: int = 2
    """(mlp) Number of Linear layers."""
    blocks: int = 1
    """(mat) Attention blocks."""
    heads: int = 1
    """(mat) Attention heads."""
    loss: ObjectiveConfig = field(default_factory=ObjectiveConfig)
    """Objective options (masking, projector, EMA, negatives, baselines)."""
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
    amp: Literal["auto", "on", "off"] = "auto"
    """bf16 autocast: auto = on for CUDA."""
    compile: Literal["auto", "on", "off"] = "auto"
    """torch.compile the objective: auto = on for CUDA."""
    tensorboard: bool = True
    """Also write TensorBoard event files."""
    progress: bool = True
    """Show a progress bar (a log line every 10 s off a terminal)."""

    def encoder_config(self) -> EncoderConfig:
        return EncoderConfig(kind=self.encoder, base=self.encoder_base, embed_dim=self.embed_dim, hidden=self.hidden,
                             layers=self.layers, blocks=self.blocks, heads=self.heads)


RESUME_IGNORED = ("resume", "steps", "out", "workers", "progress", "log_every", "val_every", "checkpoint_every",
                  "keep_checkpoints", "tensorboard", "cache")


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

    The global batch of step s: ``batch`` window indices and, for MA2CL, ``mask_index`` [B, N_m],
    drawn from ``np.random.default_rng((seed, s))``; process r of P takes rows r*B/P .. (r+1)*B/P.
    """

    def __init__(self, windows, batch: int, seed: int, rank: int = 0, world: int = 1, masked_agents: int = 0,
                 n_agents: int = 0):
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
    return torch.utils.data.DataLoader(batches, batch_size=None, sampler=_Steps(start, stop), num_workers=workers,
                                       pin_memory=pin, prefetch_factor=4 if workers else None, generator=gen)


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


def train_step(model, objective, opt, sched, params, batch: dict[str, torch.Tensor], grad_clip: float,
               autocast) -> dict[str, torch.Tensor]:
    """One update: loss, backward, clip, AdamW, schedule, EMA of the targets. Returns the metrics (tensors)."""
    with autocast:
        loss, metrics = model(batch)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(params, grad_clip if grad_clip > 0 else math.inf, foreach=True)
    opt.step()
    if sched is not None:
        sched.step()
    objective.ema_update()
    return dict(metrics, grad_norm=grad_norm)


def make_optimizer(params, cfg: "PretrainConfig") -> torch.optim.AdamW:
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, eps=cfg.adam_eps, foreach=True)


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


# ----------------------------------------------------------------------------- the job

def pretrain(cfg: PretrainConfig) -> dict:
    """Run the pretraining job ``cfg``; return a summary (run dir, steps, last metrics)."""
    from ma2cl.core.progress import progress
    from ma2cl.core.runs import Checkpoint, RunDir, load_checkpoint, save_checkpoint
    from ma2cl.core.seeding import seed_everything
    from ma2cl.datasets.reader import open_dataset

    _check(cfg)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    kind = "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    dist_info = init_distributed(kind)
    device = torch.device(kind, dist_info.local_rank) if kind == "cuda" else torch.device("cpu")
    if kind == "cuda":
        torch.cuda.set_device(device)
    use_amp = cfg.amp == "on" or (cfg.amp == "auto" and kind == "cuda")
    use_compile = cfg.compile == "on" or (cfg.compile == "auto" and kind == "cuda")
    if cfg.batch % dist_info.world:
        raise UserError(f"--batch {cfg.batch}: must be divisible by the {dist_info.world} processes")

    ds = open_dataset(cfg.data)
    spec = ds.spec
    seed_everything(cfg.seed)
    encoder = build_encoder(cfg.encoder_config(), spec)
    objective = build_objective(cfg.objective, cfg.loss, encoder, spec).to(device)
    torch.manual_seed(cfg.seed + 7919 * (dist_info.rank + 1))        # per-process noise/augmentation streams
    k = objective.window_k
    masked = cfg.loss.masked_agents if cfg.objective == "ma2cl" else 0

    train_windows = ds.windows(k=k, split="train", fields=("obs", "actions"), cache=cfg.cache)
    try:
        val_windows = ds.windows(k=k, split="val", fields=("obs", "actions"), cache=cfg.cache)
    except UserError:                                                 # too few episodes for a val split
        val_windows = None
        if dist_info.main:
            print(f"pretrain: {cfg.data}: the val split has no windows; validation is skipped", file=sys.stderr)

    params = [p for p in objective.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, min(cfg.warmup, cfg.steps // 5), cfg.steps, cfg.final_lr_ratio))

    run = RunDir(cfg.out, cfg, resume=cfg.resume, tensorboard=cfg.tensorboard,
                 ignore_on_resume=RESUME_IGNORED) if dist_info.main else None
    if dist_info.world > 1:
        torch.distributed.barrier()
    ckpt = Checkpoint(step=0, modules={"encoder": objective.encoder, "objective": objective.state_module()},
                      optimizers={"adamw": opt}, schedulers={"lr": sched}, state={})
    start = 0
    if cfg.resume:
        from ma2cl.core.runs import last_checkpoint

        last = last_checkpoint(cfg.out)
        if last is not None:
            state = load_checkpoint(last, ckpt)
            start = int(state["step"])
            if dist_info.world > 1:                                   # every process restored rank 0's RNG
                torch.manual_seed(cfg.seed + 7919 * (dist_info.rank + 1) + 104729 * start)
            if run is not None:
                run.truncate_metrics(start)

    model: torch.nn.Module = objective
    if dist_info.world > 1:
        model = torch.nn.parallel.DistributedDataParallel(
            objective, device_ids=[device.index] if kind == "cuda" else None)
    if use_compile:
        model = torch.compile(model)

    batches = StepBatches(train_windows, cfg.batch, cfg.seed, dist_info.rank, dist_info.world, masked, spec.n_agents)
    loader = step_loader(batches, start, cfg.steps, cfg.workers, pin=kind == "cuda")
    autocast = torch.autocast(device_type=kind, dtype=torch.bfloat16, enabled=use_amp)

    sums: dict[str, torch.Tensor] = {}
    count = 0
    t_interval = time.perf_counter()
    last_log: dict = {}
    bar = progress(cfg.steps, "pretrain", unit="step", initial=start, enabled=cfg.progress and dist_info.main)
    try:
        for step, batch in enumerate(loader, start=start):
            if "t" in batch and bool((batch["t"] < k).any()):
                raise RuntimeError(f"a window of k={k} reaches before its episode's first step")
            metrics = train_step(model, objective, opt, sched, params, _to_device(batch, device), cfg.grad_clip,
                                 autocast)
            for name, v in metrics.items():
                v = v.detach().float() if torch.is_tensor(v) else torch.tensor(float(v), device=device)
                sums[name] = sums[name] + v if name in sums else v
            count += 1
            done = step + 1
            bar.update(1)
            if done % cfg.log_every == 0 or done == cfg.steps:
                last_log = _reduce_log(sums, count, dist_info)
                elapsed = time.perf_counter() - t_interval
                last_log["samples_per_s"] = count * cfg.batch / max(elapsed, 1e-9)
                last_log["lr"] = sched.get_last_lr()[0]
                if run is not None:
                    run.log(done, **last_log)
                bar.set_postfix_str(f"loss {last_log['loss']:.4f} acc {last_log['acc']:.3f}")
                sums, count, t_interval = {}, 0, time.perf_counter()
            if (cfg.val_every and done % cfg.val_every == 0) or done == cfg.steps:
                if val_windows is not None and dist_info.main:
                    val = validate(objective, val_windows, cfg, spec.n_agents, masked, device, autocast)
                    run.log(done, **val)
                    last_log.update(val)
                t_interval = time.perf_counter()
            if (cfg.checkpoint_every and done % cfg.checkpoint_every == 0) or done == cfg.steps:
                if dist_info.main:
                    ckpt.step = done
                    ckpt.module_meta = {"encoder": objective.encoder.describe()}
                    ckpt.state = {"objective": cfg.objective, "world_size": dist_info.world}
                    save_checkpoint(cfg.out, ckpt, keep=cfg.keep_checkpoints or None)
                if dist_info.world > 1:
                    torch.distributed.barrier()
                t_interval = time.perf_counter()
    finally:
        bar.close()
        if run is not None:
            run.close()
        if dist_info.world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    summary = {"run": str(cfg.out), "step": max(start, cfg.steps), **last_log}
    if dist_info.rank == 0:
        shown = " ".join(f"{k} {float(v):.4g}" for k, v in last_log.items() if k in ("loss", "acc", "val_loss", "val_acc"))
        print(f"pretrain: {summary['step']} steps of {cfg.objective}/{cfg.encoder} {shown}; "
              f"encoder in {cfg.out / 'checkpoints' / 'last'}", flush=True)
    return summary


def _reduce_log(sums: dict[str, torch.Tensor], count: int, dist_info: Dist) -> dict[str, float]:
    """Interval means of the accumulated metrics (averaged over processes): one device sync."""
    names = sorted(sums)
    vec = torch.stack([sums[n] for n in names]) / count
    if dist_info.world > 1:
        torch.distributed.all_reduce(vec)
        vec = vec / dist_info.world
    return dict(zip(names, vec.tolist()))


@torch.no_grad()
def validate(objective, windows, cfg: PretrainConfig, n_agents: int, masked: int, device, autocast) -> dict:
    """Mean loss and accuracy over ``val_batches`` fixed batches of the val split."""
    batches = StepBatches(windows, cfg.batch, cfg.seed + VAL_SEED_OFFSET, masked_agents=masked, n_agents=n_agents)
    loss, acc = [], []
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(cfg.seed + VAL_SEED_OFFSET)            # the same noise at every validation
        for i in range(max(1, cfg.val_batches)):
            with autocast:
                l_, m = objective.loss(_to_device(batches[i], device))
            loss.append(l_.float())
            acc.append(m["acc"].float())
    return {"val_loss": float(torch.stack(loss).mean()), "val_acc": float(torch.stack(acc).mean())}
