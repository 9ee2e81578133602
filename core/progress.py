"""Progress reporting: a tqdm bar on a terminal, periodic log lines otherwise."""

from __future__ import annotations

import sys
import time


class _LogLines:
    """Minimal tqdm-like object that prints one line every ``every_s`` seconds."""

    def __init__(self, total: int | None, desc: str, unit: str, every_s: float, initial: int):
        self.total, self.desc, self.unit, self.every_s = total, desc, unit, every_s
        self.n = initial
        self._start_n = initial
        self._t0 = self._last = time.perf_counter()
        self.postfix = ""

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if now - self._last >= self.every_s:
            self._last = now
            self._print(now)

    def set_postfix_str(self, s: str) -> None:
        self.postfix = s

    def _print(self, now: float) -> None:
        rate = (self.n - self._start_n) / max(now - self._t0, 1e-9)
        line = f"{self.desc}: {self.n}"
        if self.total:
            eta = (self.total - self.n) / rate if rate > 0 else float("inf")
            eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta != float("inf") else "?"
            line += f"/{self.total} ({100.0 * self.n / self.total:.0f}%) ETA {eta_s}"
        line += f" {rate:.1f} {self.unit}/s"
        if self.postfix:
            line += f" {self.postfix}"
        print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.every_s != float("inf"):
            self._print(time.perf_counter())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def progress(
    total: int | None, desc: str, unit: str = "it", initial: int = 0, every_s: float = 10.0, enabled: bool = True
):
    """A progress bar with rate and ETA; degrades to a log line every ``every_s`` s off a terminal."""
    if not enabled:
        return _LogLines(total, desc, unit, every_s=float("inf"), initial=initial)
    if sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, unit=unit, initial=initial, dynamic_ncols=True)
    return _LogLines(total, desc, unit, every_s, initial)
