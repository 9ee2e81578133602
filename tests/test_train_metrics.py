"""experiments/train_metrics.py: per-run means of training metrics over windows of steps."""

import importlib.util
import json
from pathlib import Path

import pytest

from ma2cl.core.errors import UserError

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("train_metrics", ROOT / "experiments" / "train_metrics.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run(path: Path, rows: list[dict]) -> Path:
    path.mkdir(parents=True)
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_window_means_of_each_run(tmp_path, capsys):
    script = _script()
    a = _run(
        tmp_path / "a", [{"step": s, "train/value_loss": s / 1000, "train/aux_acc": 0.5} for s in (10, 20, 30, 40)]
    )
    b = _run(
        tmp_path / "b", [{"step": s, "train/value_loss": 1.0} for s in (10, 20, 30, 40)] + [{"step": 50, "eval": 1}]
    )
    out = tmp_path / "means.json"
    script.main(
        [
            str(a),
            str(b),
            "--keys",
            "train/value_loss",
            "train/aux_acc",
            "--windows",
            "10-20",
            "30-50",
            "--json",
            str(out),
        ]
    )
    means = json.loads(out.read_text())
    assert means[str(a)]["10-20"]["train/value_loss"] == pytest.approx(0.015)  # steps 10 and 20, both ends in
    assert means[str(a)]["30-50"]["train/value_loss"] == pytest.approx(0.035)
    assert means[str(b)]["30-50"]["train/value_loss"] == 1.0
    assert means[str(b)]["10-20"]["train/aux_acc"] != means[str(b)]["10-20"]["train/aux_acc"]  # NaN: not logged
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| run | train/value_loss (10-20) | train/aux_acc (10-20) |")
    assert table[3] == f"| {b} | 1 | - | 1 | - |"
    with pytest.raises(UserError, match="--keys train/valeu_loss: logged by none"):
        script.main([str(a), "--keys", "train/valeu_loss", "--windows", "10-20"])
    with pytest.raises(SystemExit):
        script.main([str(a), "--keys", "train/value_loss", "--windows", "20-10"])
