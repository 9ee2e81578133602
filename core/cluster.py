"""Connecting to Ray for ``--ray ADDRESS`` (``ma2cl study``, ``ma2cl collect``): the optional dependency ma2cl[ray]."""

from __future__ import annotations

import os
from typing import Any

from ma2cl.core.errors import UserError


def connect_ray(address: str) -> tuple[Any, bool]:
    """The ``ray`` module, connected: the instance this process already uses, else ``address`` ('auto' = the
    running cluster, 'local' = start one on this machine with one CPU per core, or a cluster address).
    Returns (ray, whether this call connected it: then the caller shuts it down). One-line UserErrors for a
    missing ray and for an address with no cluster behind it."""
    try:
        import ray
    except ImportError:
        raise UserError(
            "--ray: Ray is not installed; install the optional dependency: pip install 'ma2cl[ray]'"
        ) from None
    if ray.is_initialized():
        return ray, False
    try:
        if address == "local":
            ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
    except ConnectionError as e:
        raise UserError(
            f"--ray {address}: no Ray cluster there ({first_line(e)}); expected 'auto' (a running cluster), "
            f"'local' (start one here) or the address of a running cluster"
        ) from None
    return ray, True


def first_line(e: Exception) -> str:
    """The first non-empty line of ``e``'s message (Ray's are long), at most 200 characters."""
    lines = [line.strip() for line in str(e).splitlines() if line.strip()]
    return (lines[0] if lines else "no reason given")[:200]
