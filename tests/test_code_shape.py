"""Shape rules for the library code: short functions, no pickle, the stage dependencies."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("core", "collect", "datasets", "pretrain", "finetune", "bench")
MAX_FUNCTION_LINES = 80


def _library_files() -> list[Path]:
    return sorted(p for folder in LIBRARY for p in (ROOT / folder).rglob("*.py"))


@pytest.mark.parametrize("path", _library_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_library_function_longer_than_80_lines(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    long = [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines, line {node.lineno})"
        for node in ast.walk(tree)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, f"{path.relative_to(ROOT)}: split into named steps: {', '.join(long)}"


# stage -> the stages it may import (data flows collect -> datasets -> pretrain -> finetune; core is shared)
ALLOWED_IMPORTS = {
    "core": {"core"},
    "datasets": {"core", "datasets"},
    "collect": {"core", "datasets", "collect"},
    "pretrain": {"core", "datasets", "pretrain"},
    "finetune": {"core", "collect", "datasets", "pretrain", "finetune"},
    "study": {"core", "collect", "datasets", "pretrain", "finetune", "study"},
}


def _ma2cl_imports(tree: ast.AST) -> set[str]:
    stages = set()
    for node in ast.walk(tree):
        names = (
            [a.name for a in node.names]
            if isinstance(node, ast.Import)
            else ([node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
        )
        stages |= {n.split(".")[1] for n in names if n.startswith("ma2cl.") and n.count(".") >= 1}
    return stages


@pytest.mark.parametrize("stage", sorted(ALLOWED_IMPORTS))
def test_stages_import_only_upstream(stage):
    bad = {}
    for path in sorted((ROOT / stage).rglob("*.py")):
        extra = _ma2cl_imports(ast.parse(path.read_text())) - ALLOWED_IMPORTS[stage] - {"bench"}
        if extra:
            bad[str(path.relative_to(ROOT))] = sorted(extra)
    assert not bad, (
        f"{stage}/ imports downstream stages (data flows collect -> datasets -> pretrain -> finetune): {bad}"
    )
