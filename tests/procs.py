"""Process facts from /proc for the tests that kill collections: a process's stat fields, whether it runs
(zombies have closed their files), the processes of a group."""

from __future__ import annotations

from pathlib import Path

PROC = Path("/proc")


def stat(pid: int) -> list[str] | None:
    """Fields of /proc/PID/stat after the command name (state, ppid, pgrp, ...); None once the process is gone."""
    try:
        return (PROC / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def running(pid: int) -> bool:
    fields = stat(pid)
    return fields is not None and fields[0] != "Z"


def all_stats() -> dict[int, list[str]]:
    """pid -> stat fields of every process there is."""
    found = {}
    for d in PROC.iterdir():
        fields = stat(int(d.name)) if d.name.isdigit() else None
        if fields is not None:
            found[int(d.name)] = fields
    return found


def running_in_group(pgid: int) -> list[int]:
    """The processes of group ``pgid`` that run (zombies aside)."""
    return [pid for pid, fields in all_stats().items() if int(fields[2]) == pgid and fields[0] != "Z"]
