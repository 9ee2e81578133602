"""``ma2cl bench pretrain``: pretraining update throughput, and the objective's overhead over its encoder.

Cases (synthetic tensors already in memory, so only the update is timed):

- ``mlp``: HalfCheetah-6x1-sized state data (N=6, obs 9, action 1), per-agent MLP, batch 128;
- ``authors``: the MA2CL authors' architecture on the same state data: MAT encoder (embed 64, 1 block,
  1 head), projector 64-512-64, 1 reconstruction block, batch 128, with the authors' loss options for
  ``--objective ma2cl`` (``negatives=batch``, ``recon_block=post-ln``, ``embedding_on=latent``,
  ``target_projector_init=independent``; other objectives: their defaults);
- ``cnn``: 4-drone RGB (N=4, 48x64x4 uint8, action 3), per-agent CNN, batches 128 and 512.

For each case, batch, ``--precisions`` entry (fp32, bf16 = the trainer's ``--precision bf16``) and
``--threads`` entry: ``update_ms`` / ``samples_per_s`` = one full training step (objective forward +
backward + gradient clipping + AdamW + EMA, the trainer's own ``train_step``); ``objective_ms`` =
objective forward + backward; ``encoder_ms`` = the encoder's own work on the same batch (online
forward + backward on the masked input's shape, target forward on the unmasked one) at that precision;
``overhead_ratio`` = (objective_ms - encoder_ms) / encoder_ms, i.e. what masking, projectors,
reconstruction and the loss add. Times are medians over ``--iters`` runs in which all variants of a
case take turns. ``--compile`` adds, per precision, the update with the objective under
``torch.compile`` (the trainer's ``--compile on``), its first calls' time as ``compile_s``.
"""

from __future__ import annotations

import copy
import json
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, TypeVar

import torch

from ma2cl.core.errors import UserError
from ma2cl.pretrain.encoders import EncoderConfig, build_encoder
from ma2cl.pretrain.objectives import MA2CLOptions, ObjectiveOptions, build_objective, objective_names
from ma2cl.pretrain.synthetic import image_spec, random_batch, state_spec

K = TypeVar("K")
AUTHORS_MA2CL = MA2CLOptions(
    negatives="batch", recon_block="post-ln", embedding_on="latent", target_projector_init="independent"
)
"""The MA2CL authors' loss options (their code: batch negatives, MAT's post-LN block, agent embedding on the
latent, independently initialised target projector); projector 64-512-64 and one block are the defaults."""


@dataclass
class PretrainBenchConfig:
    """Pretraining update throughput; objective overhead over the encoder alone."""

    case: Literal["all", "mlp", "authors", "cnn"] = "all"
    """Which case: mlp (HalfCheetah-6x1-sized state), authors (the MA2CL authors' MAT model), cnn (4-drone RGB)."""
    objective: str = "ma2cl"
    """Objective to time (a registered name: ma2cl, major, curl, ...), with its default options."""
    mlp_batches: tuple[int, ...] = (128,)
    """Batches of the mlp case."""
    authors_batches: tuple[int, ...] = (128,)
    """Batches of the authors case."""
    cnn_batches: tuple[int, ...] = (128, 512)
    """Batches of the cnn case."""
    precisions: tuple[Literal["fp32", "bf16"], ...] = ("fp32",)
    """Precisions to time (the trainer's --precision), side by side."""
    threads: tuple[int, ...] = (1,)
    """torch intra-op thread counts on the CPU (each case is timed at each)."""
    compile: bool = False
    """Also time the update with the objective under torch.compile (--compile on; compiling takes minutes on a CPU)."""
    iters: int = 20
    """Timed iterations per measurement (after warmup); the median is reported."""
    warmup: int = 3
    """Untimed iterations first."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto = cuda when available."""
    seed: int = 0
    """Seed of weights and synthetic batches."""
    seeds: int = 0
    """Also time this many seeds' objective forward + backward with their weights stacked under torch.func.vmap
    (one batched call) against the same seeds' separate calls (0 = not timed): the design ``ma2cl pretrain
    --seeds`` did not take on a CPU."""
    out: Path | None = None
    """Also write the JSON result to this file."""


def _median_ms(fns: dict[K, Callable[[], object]], iters: int, warmup: int, device: torch.device) -> dict[K, float]:
    """Median wall time in ms of each function over ``iters`` runs. The functions take turns, so load drift
    hits all alike; the median is what a run of many steps sees (a minimum flatters, a mean follows outliers)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[K, list[float]] = {name: [] for name in fns}
    for _ in range(iters):
        for name, fn in fns.items():
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            fn()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[name].append(time.perf_counter() - t0)
    return {name: 1000.0 * statistics.median(t) for name, t in times.items()}


def _variant(obj, data: dict, precision: str, compiled: bool, device: torch.device) -> dict:
    """The timed functions of one copy of ``obj`` (its own optimiser) at ``precision``, compiled or not."""
    from ma2cl.pretrain.train import PretrainConfig, make_autocast, make_optimizer, train_step

    obj = copy.deepcopy(obj)
    params = [p for p in obj.parameters() if p.requires_grad]
    opt = make_optimizer(params, PretrainConfig(data=Path("."), objective=obj.name))
    autocast = make_autocast(device, precision)
    model = torch.compile(obj) if compiled else obj

    def update():
        train_step(model, obj, opt, None, params, data, 1.0, autocast)

    def objective_only():
        with autocast:
            loss, _ = model(data)
        loss.backward()
        obj.zero_grad(set_to_none=True)

    compile_s = None
    if compiled:  # the first calls compile the forward and backward graphs
        t0 = time.perf_counter()
        update()
        objective_only()
        compile_s = time.perf_counter() - t0
    return {"update": update, "objective": objective_only, "compile_s": compile_s}


def _encoder_work(obj, obs_t, precision: str, device: torch.device):
    """The encoder's own share of an update at ``precision``: online forward + backward, target forward on obs_t."""
    from ma2cl.pretrain.train import make_autocast

    autocast = make_autocast(device, precision)

    def encoder_only():
        with autocast:
            z = obj.encoder(obs_t)
            with torch.no_grad():
                obj.target_encoder(obs_t)
        z.float().square().mean().backward()
        obj.zero_grad(set_to_none=True)

    return encoder_only


def measure(
    spec,
    enc_cfg: EncoderConfig,
    objective: str,
    batch: int,
    iters: int,
    warmup: int,
    device: torch.device,
    seed: int = 0,
    options: ObjectiveOptions | None = None,
    precisions: tuple[str, ...] = ("fp32",),
    compile: bool = False,
) -> list[dict]:
    """Rows of one case and batch, one per precision (and compiled variant): full update, objective fwd+bwd,
    encoder-only work (ms), and derived rates. All variants start from the same weights and take turns."""
    torch.manual_seed(seed)
    encoder = build_encoder(enc_cfg, spec)
    obj = build_objective(objective, options, encoder, spec).to(device)
    data = random_batch(spec, batch, k=obj.window_k, generator=torch.Generator().manual_seed(seed))
    data = {k: v.to(device) for k, v in data.items()}
    keys = [(p, c) for p in precisions for c in ((False, True) if compile else (False,))]
    variants = {key: _variant(obj, data, key[0], key[1], device) for key in keys}
    fns: dict[tuple, Callable[[], object]] = {}
    for (precision, compiled), v in variants.items():
        fns[(precision, compiled, "update")] = v["update"]
        fns[(precision, compiled, "objective")] = v["objective"]
        fns[(precision, "encoder")] = _encoder_work(obj, data["obs"][:, -1], precision, device)
    ms = _median_ms(fns, iters, warmup, device)
    rows = []
    for (precision, compiled), v in variants.items():
        update, fwd_bwd = ms[(precision, compiled, "update")], ms[(precision, compiled, "objective")]
        enc = ms[(precision, "encoder")]
        row = {
            "batch": batch,
            "n_agents": spec.n_agents,
            "obs_shape": list(spec.obs_shape),
            "precision": precision,
            "compiled": compiled,
            "update_ms": update,
            "samples_per_s": batch / (update / 1000.0),
            "objective_ms": fwd_bwd,
            "encoder_ms": enc,
            "overhead_ratio": (fwd_bwd - enc) / enc,
        }
        if compiled:
            row["compile_s"] = v["compile_s"]
        rows.append(row)
    return rows


def measure_seed_batching(
    spec, enc_cfg: EncoderConfig, objective: str, options: ObjectiveOptions | None, batch: int, seeds: int,
    iters: int, warmup: int, device: torch.device,
) -> dict:  # fmt: skip
    """``seeds`` objectives (seeds 0..S-1, each its own batch and masks): objective forward + backward of all of them
    as one ``vmap(grad)`` over their stacked weights, against one call each. ``max_grad_diff`` compares the last
    seed's gradients: rounding-sized unless the loss draws its own noise (CURL), which vmap draws differently."""
    import warnings

    from torch.func import functional_call, grad_and_value, vmap

    objs, batches = [], []
    for s in range(seeds):
        torch.manual_seed(s)
        obj = build_objective(objective, copy.deepcopy(options), build_encoder(enc_cfg, spec), spec).to(device)
        gen = torch.Generator().manual_seed(s)
        data = random_batch(spec, batch, k=obj.window_k, generator=gen)
        if obj.masked_agents:  # drawn per seed by the trainer (StepBatches), outside the loss
            data["mask_index"] = torch.rand(batch, spec.n_agents, generator=gen).argsort(1)[:, : obj.masked_agents]
        objs.append(obj)
        batches.append({k: v.to(device) for k, v in data.items()})
    trained = [n for n, p in objs[0].named_parameters() if p.requires_grad]
    tensors = [dict(o.named_parameters()) | dict(o.named_buffers()) for o in objs]
    stacked = {n: torch.stack([t[n].detach() for t in tensors]) for n in tensors[0]}
    params = {n: stacked[n] for n in trained}
    rest = {n: v for n, v in stacked.items() if n not in params}
    data = {k: torch.stack([b[k] for b in batches]) for k in batches[0]}
    base = copy.deepcopy(objs[0]).to("meta")

    def loss(p, r, b):
        return functional_call(base, (p, r), (b,))[0]

    batched_grad = vmap(grad_and_value(loss), randomness="different")

    def batched():
        return batched_grad(params, rest, data)

    def separate():
        for obj, b in zip(objs, batches):
            obj.loss(b)[0].backward()
            obj.zero_grad(set_to_none=True)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # vmap's per-op fallback warnings (e.g. attention on a CPU)
        grads, _ = batched()
        objs[-1].loss(batches[-1])[0].backward()
        err = max(float((dict(objs[-1].named_parameters())[n].grad - grads[n][-1]).abs().max()) for n in trained)
        objs[-1].zero_grad(set_to_none=True)
        ms = _median_ms({"batched": batched, "separate": separate}, iters, warmup, device)
    return {
        "seeds": seeds,
        "batch": batch,
        "batched_ms": ms["batched"],
        "separate_ms": ms["separate"],
        "speedup": ms["separate"] / ms["batched"],
        "max_grad_diff": err,
    }


def _cases(cfg: PretrainBenchConfig) -> list[tuple[str, object, EncoderConfig, ObjectiveOptions | None, tuple]]:
    """(name, spec, encoder, objective options, batches) of the cases ``cfg.case`` asks for."""
    state = state_spec(n_agents=6, obs_size=9, act_size=1, env_id="synthetic/HalfCheetah-6x1-sized")
    rgb = image_spec(n_agents=4, hw=(48, 64), channels=4, act_size=3, env_id="synthetic/drones-rgb-sized")
    authors_options = copy.deepcopy(AUTHORS_MA2CL) if cfg.objective == "ma2cl" else None
    cases = [
        ("mlp", state, EncoderConfig(kind="mlp"), None, cfg.mlp_batches),
        ("authors", state, EncoderConfig(kind="mat", embed_dim=64, blocks=1, heads=1), authors_options,
         cfg.authors_batches),
        ("cnn", rgb, EncoderConfig(kind="cnn"), None, cfg.cnn_batches),
    ]  # fmt: skip
    return [c for c in cases if cfg.case in ("all", c[0])]


def bench_pretrain(cfg: PretrainBenchConfig) -> dict:
    """Run the cases of ``cfg``; print and return JSON with samples_per_s per case, precision and thread count."""
    if cfg.objective not in objective_names():
        raise UserError(f"--objective {cfg.objective}: expected one of {', '.join(objective_names())}")
    if not cfg.threads or min(cfg.threads) < 1:
        raise UserError(f"--threads {' '.join(map(str, cfg.threads))}: expected one or more positive integers")
    kind = "cuda" if cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available()) else "cpu"
    device = torch.device(kind)
    results, seed_rows = [], []
    before = torch.get_num_threads()
    try:
        for threads in cfg.threads:
            torch.set_num_threads(threads)
            for name, spec, enc_cfg, options, batches in _cases(cfg):
                for b in batches:
                    rows = measure(
                        spec, enc_cfg, cfg.objective, b, cfg.iters, cfg.warmup, device, cfg.seed,
                        options, cfg.precisions, cfg.compile,
                    )  # fmt: skip
                    results += [{"case": name, "threads": threads, **r} for r in rows]
                    if cfg.seeds:
                        row = measure_seed_batching(
                            spec, enc_cfg, cfg.objective, options, b, cfg.seeds, cfg.iters, cfg.warmup, device
                        )
                        seed_rows.append({"case": name, "threads": threads, **row})
    finally:
        torch.set_num_threads(before)
    out = {
        "bench": "pretrain",
        "objective": cfg.objective,
        "device": kind,
        "device_name": torch.cuda.get_device_name(0) if kind == "cuda" else platform.processor() or platform.machine(),
        "threads": list(cfg.threads),
        "torch": torch.__version__,
        "results": results,
    }
    if seed_rows:
        out["seed_batching"] = seed_rows
    text = json.dumps(out, indent=2)
    print(text)
    if cfg.out is not None:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(text + "\n")
    return out
