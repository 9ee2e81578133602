"""``ma2cl bench pretrain``: pretraining update throughput, and the objective's overhead over its encoder.

Cases (synthetic tensors already in memory, so only the update is timed):

- ``mlp``: HalfCheetah-6x1-sized state data (N=6, obs 9, action 1), per-agent MLP, batch 128;
- ``cnn``: 4-drone RGB (N=4, 48x64x4 uint8, action 3), per-agent CNN, batches 128 and 512.

For each case and batch: ``update_ms`` / ``samples_per_s`` = one full training step (objective
forward + backward + gradient clipping + AdamW + EMA, the trainer's own ``train_step``);
``objective_ms`` = objective forward + backward; ``encoder_ms`` = the encoder's own work on the
same batch (online forward + backward on the masked input's shape, target forward on the
unmasked one); ``overhead_ratio`` = (objective_ms - encoder_ms) / encoder_ms, i.e. what masking,
projectors, reconstruction and the loss add.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from ma2cl.core.errors import UserError
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.objectives import build_objective, objective_names
from ma2cl.pretrain.synthetic import image_spec, random_batch, state_spec


@dataclass
class PretrainBenchConfig:
    """Pretraining update throughput; objective overhead over the encoder alone."""

    case: Literal["all", "mlp", "cnn"] = "all"
    """Which case: mlp (HalfCheetah-6x1-sized state), cnn (4-drone RGB), or all."""
    objective: str = "ma2cl"
    """Objective to time (a registered name: ma2cl, major, curl, ...), with its default options."""
    mlp_batches: tuple[int, ...] = (128,)
    """Batches of the mlp case."""
    cnn_batches: tuple[int, ...] = (128, 512)
    """Batches of the cnn case."""
    iters: int = 20
    """Timed iterations per measurement (after warmup); the best (minimum) time is reported."""
    warmup: int = 3
    """Untimed iterations first."""
    threads: int = 1
    """torch intra-op threads on the CPU."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto = cuda when available."""
    seed: int = 0
    """Seed of weights and synthetic batches."""
    out: Path | None = None
    """Also write the JSON result to this file."""


def _best_ms(fns: dict, iters: int, warmup: int, device: torch.device) -> dict[str, float]:
    """Best (minimum) wall time in ms of each function over ``iters`` runs. The functions take turns,
    so load drift hits all alike, and the minimum is the run least disturbed by other processes."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(iters):
        for name, fn in fns.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[name].append(time.perf_counter() - t0)
    return {name: 1000.0 * min(t) for name, t in times.items()}


def measure(
    spec,
    enc_cfg: EncoderConfig,
    objective: str,
    batch: int,
    iters: int,
    warmup: int,
    device: torch.device,
    seed: int = 0,
) -> dict:
    """Times of one case: full update, objective fwd+bwd, encoder-only work (ms), and derived rates."""
    from ma2cl.pretrain.train import PretrainConfig, make_optimizer, train_step

    torch.manual_seed(seed)
    encoder = build_encoder(enc_cfg, spec)
    obj = build_objective(objective, None, encoder, spec).to(device)
    data = random_batch(spec, batch, k=obj.window_k, generator=torch.Generator().manual_seed(seed))
    data = {k: v.to(device) for k, v in data.items()}
    params = [p for p in obj.parameters() if p.requires_grad]
    opt = make_optimizer(params, PretrainConfig(data=Path("."), objective=objective))
    autocast = torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=device.type == "cuda")

    def full():
        train_step(obj, obj, opt, None, params, data, 1.0, autocast)

    def objective_only():
        with autocast:
            loss, _ = obj.loss(data)
        loss.backward()
        obj.zero_grad(set_to_none=True)

    obs_t = data["obs"][:, -1]

    def encoder_only():
        with autocast:
            z = obj.encoder(obs_t)
            with torch.no_grad():
                obj.target_encoder(obs_t)
        z.float().square().mean().backward()
        obj.zero_grad(set_to_none=True)

    ms = _best_ms({"update": full, "objective": objective_only, "encoder": encoder_only}, iters, warmup, device)
    update, fwd_bwd, enc = ms["update"], ms["objective"], ms["encoder"]
    return {
        "batch": batch,
        "n_agents": spec.n_agents,
        "obs_shape": list(spec.obs_shape),
        "update_ms": update,
        "samples_per_s": batch / (update / 1000.0),
        "objective_ms": fwd_bwd,
        "encoder_ms": enc,
        "overhead_ratio": (fwd_bwd - enc) / enc,
    }


def bench_pretrain(cfg: PretrainBenchConfig) -> dict:
    """Run the cases of ``cfg``; print and return JSON with samples_per_s per case."""
    if cfg.objective not in objective_names():
        raise UserError(f"--objective {cfg.objective}: expected one of {', '.join(objective_names())}")
    torch.set_num_threads(cfg.threads)
    kind = "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    device = torch.device(kind)
    results = []
    if cfg.case in ("all", "mlp"):
        spec = state_spec(n_agents=6, obs_size=9, act_size=1, env_id="synthetic/HalfCheetah-6x1-sized")
        for b in cfg.mlp_batches:
            r = measure(spec, EncoderConfig(kind="mlp"), cfg.objective, b, cfg.iters, cfg.warmup, device, cfg.seed)
            results.append({"case": "mlp", **r})
    if cfg.case in ("all", "cnn"):
        spec = image_spec(n_agents=4, hw=(48, 64), channels=4, act_size=3, env_id="synthetic/drones-rgb-sized")
        for b in cfg.cnn_batches:
            r = measure(spec, EncoderConfig(kind="cnn"), cfg.objective, b, cfg.iters, cfg.warmup, device, cfg.seed)
            results.append({"case": "cnn", **r})
    out = {
        "bench": "pretrain",
        "objective": cfg.objective,
        "device": kind,
        "device_name": torch.cuda.get_device_name(0) if kind == "cuda" else platform.processor() or platform.machine(),
        "threads": cfg.threads,
        "torch": torch.__version__,
        "results": results,
    }
    text = json.dumps(out, indent=2)
    print(text)
    if cfg.out is not None:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(text + "\n")
    return out
