"""Pretraining update throughput and the objective's overhead over its encoder (see docs/pretrain.md).

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_pretrain.py [--objective ma2cl] [--iters 20] [--out FILE]

The same as ``ma2cl bench pretrain``: prints JSON (samples_per_s, update_ms, objective_ms,
encoder_ms, overhead_ratio per case) and then a Markdown table for docs/pretrain.md.
"""

from __future__ import annotations

import sys

from ma2cl.bench.pretrain import PretrainBenchConfig, bench_pretrain
from ma2cl.core.config import parse


def table(result: dict) -> str:
    lines = [
        "| case | batch | update ms | samples/s | objective fwd+bwd ms | encoder work ms | overhead |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in result["results"]:
        lines.append(
            f"| {r['case']} N={r['n_agents']} obs {'x'.join(map(str, r['obs_shape']))} | {r['batch']} | "
            f"{r['update_ms']:.1f} | {r['samples_per_s']:.0f} | {r['objective_ms']:.1f} | "
            f"{r['encoder_ms']:.1f} | {100 * r['overhead_ratio']:+.0f}% |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    cfg = parse(PretrainBenchConfig, sys.argv[1:], prog="bench_pretrain.py")
    print(table(bench_pretrain(cfg)))
