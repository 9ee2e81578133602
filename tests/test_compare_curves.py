"""experiments/compare_curves.py: where one variant's IQM curve is above another's, from a study report."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from ma2cl.core.errors import UserError

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "compare_curves.py"


def _script():
    spec = importlib.util.spec_from_file_location("compare_curves", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _report(path: Path, steps: list[int], iqm: dict[str, list[float]]) -> Path:
    curves = {"steps": steps, "iqm": {v: {"iqm": c, "iqm_ci": [c, c]} for v, c in iqm.items()}}
    path.write_text(json.dumps({"cells": {"flock/mat": {"curves": curves}}}))
    return path


def test_counts_the_evaluations_where_a_is_above_b(tmp_path, capsys):
    script = _script()
    rep = _report(
        tmp_path / "r.json", [10, 20, 30, 40], {"aux": [1.0, 5.0, -2.0, 3.0], "scratch": [2.0, 4.0, -2.0, 1.0]}
    )
    out = tmp_path / "c.json"
    script.main([str(rep), "flock/mat", "aux", "scratch", "--json", str(out)])
    assert json.loads(out.read_text()) == {
        "evaluations": 4,
        "above": 2,  # a tie is not above
        "steps_above": [20, 40],
        "least": -1.0,
        "largest": 2.0,
    }
    assert "above scratch's at 2 of 4 evaluations" in capsys.readouterr().out
    script.main([str(rep), "flock/mat", "scratch", "aux", "--steps", "10-30", "--json", str(out)])
    assert json.loads(out.read_text())["steps_above"] == [10]  # both ends of the window in, 40 out
    with pytest.raises(UserError, match="no variant 'auxx'; it has aux, scratch"):
        script.main([str(rep), "flock/mat", "auxx", "scratch"])
    with pytest.raises(UserError, match="no cell 'flock/mappo'; it has flock/mat"):
        script.main([str(rep), "flock/mappo", "aux", "scratch"])
    with pytest.raises(UserError, match="--steps 50-60: no evaluation step"):
        script.main([str(rep), "flock/mat", "aux", "scratch", "--steps", "50-60"])


def test_a_bad_cell_is_one_line_on_stderr(tmp_path):
    rep = _report(tmp_path / "r.json", [10], {"aux": [1.0], "scratch": [0.0]})
    res = subprocess.run(
        [sys.executable, str(SCRIPT), str(rep), "x/y", "aux", "scratch"], capture_output=True, text=True
    )
    assert res.returncode == 2
    assert res.stderr == f"experiments/compare_curves.py: error: {rep}: no cell 'x/y'; it has flock/mat\n"


def test_reads_every_committed_report():
    """Every variant of every cell of the committed reports against its scratch: the format the script reads is
    the one ``ma2cl study`` writes."""
    script = _script()
    reports = sorted((ROOT / "experiments" / "results").glob("study-*-report.json"))
    assert reports
    for path in reports:
        report = json.loads(path.read_text())
        for cell, rep in report["cells"].items():
            steps, iqm = script.cell_curves(report, path, cell)
            for variant in set(iqm) - {"scratch"}:
                result = script.compare(steps, iqm[variant], iqm["scratch"], None)
                assert result["evaluations"] == len(rep["curves"]["steps"]) == len(iqm[variant])
