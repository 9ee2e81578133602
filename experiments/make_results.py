"""Rewrite the generated blocks of docs/results.md from the outputs of committed study specs.

    python experiments/make_results.py --study runs/studies/cheetah6x1-small --study runs/studies/walker3x2-small
    python experiments/make_results.py   # the results:separated block only, from the committed reports

Each ``--study DIR`` is what ``ma2cl study experiments/studies/NAME.toml --out DIR`` wrote (its ``study.json``,
``report.json`` and ``report/*.png``, study/report.py). Its block in docs/results.md, the lines between
``<!-- study:NAME -->`` and ``<!-- /study:NAME -->``, is rewritten: the command, the compute it took, the
report's table per environment x algorithm and its figures (copied to ``docs/img/study-NAME-*.png``). The
report's JSON is copied to ``experiments/results/study-NAME-report.json``. Each of the study's probe jobs
(``[probe.P]``, ``OUT/probe/P/probe.json``) has its own block, ``<!-- study:NAME/probe:P -->``: its command and
table, its figure (``docs/img/study-NAME-probe-P.png``) and JSON (``experiments/results/study-NAME-probe-P.json``).
The block ``<!-- results:separated -->`` is rewritten from every ``experiments/results/study-*-report.json``:
per study and cell, how many comparisons it makes and how many of their intervals exclude 0.5, and each that does.
A block not on the page yet is added at its end. Text outside the blocks (the answer, the discussion) is written
by hand and never touched.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
RESULTS = ROOT / "experiments" / "results"
FIGURES = {
    "curves": "IQM evaluation return vs steps, 95% bands",
    "improvement": "P(final return of A > B), 95% intervals",
    "profile": "fraction of runs with final return > tau, 95% bands",
}
"""What each kind of the report's figures (study/report.py) shows, for its caption."""


def reused_note(compute: dict) -> str:
    """``, of which N processes (X h) were another study's jobs, reused`` (and ``restored from a report's run
    records``) where the report counts some."""
    notes = [
        f"{compute[f'{kind}_processes']} processes ({compute[f'{kind}_process_hours']:.2f} h) {what}"
        for kind, what in (("reused", "were another study's jobs, reused"), ("restored", "were restored from a report"))
        if compute.get(f"{kind}_processes", 0)
    ]
    return ", of which " + " and ".join(notes) if notes else ""


def study_block(out: Path, docs: Path = DOCS, results: Path = RESULTS) -> tuple[str, list[str]]:
    """(study name, the lines of its block) from the study directory ``out``; copies figures and the report JSON."""
    from ma2cl.core.errors import UserError
    from ma2cl.study.report import cell_tables

    for name in ("study.json", "report.json"):
        if not (out / name).is_file():
            raise UserError(f"{out / name}: not found (expected the output of 'ma2cl study SPEC --out {out}')")
    record, report = json.loads((out / "study.json").read_text()), json.loads((out / "report.json").read_text())
    name = record["name"]
    results.mkdir(parents=True, exist_ok=True)
    shutil.copy(out / "report.json", results / f"study-{name}-report.json")
    compute = report.get("compute", {})
    lines = [
        f"Command: `ma2cl study {record['spec_file']} --out {out}`, then `python experiments/make_results.py "
        f"--study {out}`. {compute.get('processes', '?')} processes (a batch of seeds is one), their wall times "
        f"summing to {compute.get('process_hours', float('nan')):.2f} h{reused_note(compute)} (report: "
        f"`experiments/results/study-{name}-report.json`).",
        "",
    ]
    lines += cell_tables(report["cells"], level=3)
    (docs / "img").mkdir(parents=True, exist_ok=True)
    for png in sorted((out / "report").glob("*.png")):
        target = f"study-{name}-{png.name}"
        shutil.copy(png, docs / "img" / target)
        what = FIGURES.get(png.name.split("-", 1)[0], png.stem)
        lines += [f"![{name}: {what} ({png.stem.split('-', 1)[1]})](img/{target})", ""]
    return name, lines


def probe_blocks(out: Path, docs: Path = DOCS, results: Path = RESULTS) -> list[tuple[str, list[str]]]:
    """(block name, lines) of every finished probe job of the study in ``out``; copies its figure and JSON."""
    from ma2cl.pretrain.probe import markdown_table

    record = json.loads((out / "study.json").read_text())
    commands = {j["id"]: j["argv"] for j in record["jobs"]}
    blocks = []
    for report_file in sorted((out / "probe").glob("*/probe.json")):
        probe, job_id = report_file.parent.name, f"probe/{report_file.parent.name}"
        if job_id not in commands:
            continue  # not a job of this spec (any more)
        stem = f"study-{record['name']}-probe-{probe}"
        shutil.copy(report_file, results / f"{stem}.json")
        report = json.loads(report_file.read_text())
        lines = [
            f"Command (`[probe.{probe}]` of the study): `{' '.join(commands[job_id])}`; test R^2 of ridge probes "
            f"on {report['data']} (JSON: `experiments/results/{stem}.json`).",
            "",
            markdown_table(report),
            "",
        ]
        if (report_file.parent / "probe.png").is_file():
            shutil.copy(report_file.parent / "probe.png", docs / "img" / f"{stem}.png")
            lines += [f"![{record['name']}: probes ({probe})](img/{stem}.png)", ""]
        blocks.append((f"{record['name']}/probe:{probe}", lines))
    return blocks


def separated_block(results: Path = RESULTS) -> list[str]:
    """The lines of the ``results:separated`` block, from the committed study reports in ``results``."""
    from ma2cl.study.report import separated_tables

    reports = [json.loads(f.read_text()) for f in sorted(results.glob("study-*-report.json"))]
    return [
        "Generated by `python experiments/make_results.py` from the committed reports "
        "(`experiments/results/study-*-report.json`): every comparison of each study, on the final return and on "
        "the mean return over all evaluations, and those whose stratified bootstrap 95% interval of P(A > B) "
        "excludes 0.5. Comparisons within one cell share its runs (scratch above all), so they are not independent.",
        "",
        *separated_tables({r["study"]: r for r in reports}),
    ]


def replace_block(page: str, name: str, lines: list[str]) -> str:
    """``page`` with the block ``name`` (``study:NAME``, ``results:separated``) holding ``lines`` (appended at the
    end when it has none)."""
    start, end = f"<!-- {name} -->", f"<!-- /{name} -->"
    block = "\n".join([start, *lines, end])
    if start in page and end in page:
        head, rest = page.split(start, 1)
        return head + block + rest.split(end, 1)[1]
    return page.rstrip("\n") + "\n\n" + block + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--study", type=Path, action="append", default=[], help="a 'ma2cl study' output directory (repeatable)"
    )
    ap.add_argument("--page", type=Path, default=DOCS / "results.md", help="the page (figures go to its img/)")
    ap.add_argument("--results", type=Path, default=RESULTS, help="where the report JSON files are copied")
    args = ap.parse_args(argv)
    page = args.page.read_text()
    for out in args.study:
        name, lines = study_block(out, args.page.parent, args.results)
        page = replace_block(page, f"study:{name}", lines)
        print(f"{args.page}: study {name} from {out}")
        for block, lines in probe_blocks(out, args.page.parent, args.results):
            page = replace_block(page, f"study:{block}", lines)
            print(f"{args.page}: {block} from {out}")
    page = replace_block(page, "results:separated", separated_block(args.results))
    print(f"{args.page}: results:separated from {args.results}")
    args.page.write_text(page.rstrip("\n") + "\n")


if __name__ == "__main__":
    from ma2cl.core.cli import exit_code

    sys.exit(exit_code(main, "experiments/make_results.py"))
