"""One place that seeds and snapshots every random number generator a job uses."""

from __future__ import annotations

import random

import numpy as np
import torch


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, NumPy's legacy global state and torch (CPU and CUDA); return a fresh Generator."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def rng_state(np_rng: np.random.Generator | None = None) -> tuple[dict, dict[str, torch.Tensor]]:
    """Snapshot all generators: (JSON-able dict, tensors for safetensors)."""
    py = random.getstate()
    meta = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy_global": _np_legacy_state(),
        "numpy": np_rng.bit_generator.state if np_rng is not None else None,
    }
    tensors = {"torch_cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, state in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"torch_cuda_{i}"] = state
    return meta, tensors


def set_rng_state(meta: dict, tensors: dict[str, torch.Tensor], np_rng: np.random.Generator | None = None) -> None:
    """Restore what :func:`rng_state` captured."""
    version, internal, gauss = meta["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = meta["numpy_global"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    if np_rng is not None and meta.get("numpy") is not None:
        np_rng.bit_generator.state = meta["numpy"]
    torch.set_rng_state(tensors["torch_cpu"])
    if torch.cuda.is_available():
        cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("torch_cuda_"))]
        if cuda:
            torch.cuda.set_rng_state_all(cuda)


def _np_legacy_state() -> list:
    kind, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    return [kind, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)]
