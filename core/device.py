"""The ``--device`` flag of the jobs that train or run networks: ``cpu``, ``cuda`` or ``auto`` (cuda when present)."""

from __future__ import annotations

from typing import Literal

import torch

from ma2cl.core.errors import UserError

DeviceName = Literal["auto", "cpu", "cuda"]


def device_kind(choice: str) -> str:
    """``choice`` -> ``"cuda"`` or ``"cpu"``; a UserError for ``cuda`` on a machine without a CUDA device."""
    if choice not in ("auto", "cpu", "cuda"):
        raise UserError(f"--device {choice}: expected auto, cpu or cuda")
    if choice == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available (use --device cpu or auto)")
    return "cuda" if choice == "cuda" or (choice == "auto" and torch.cuda.is_available()) else "cpu"
