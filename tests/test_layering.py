"""Imports point down the pipeline: a lower layer never imports a higher one (CONTRIBUTING.md)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "fte_pipeline"

#: package -> the packages it must never import (the layers above it).
FORBIDDEN = {
    "geometry": {"scene", "sources", "scoring", "filter", "vlm", "planner", "selection", "cot", "export", "rl"},
    "scene": {"sources", "scoring", "filter", "vlm", "planner", "selection", "cot", "export", "rl"},
    "sources": {"scoring", "filter", "vlm", "planner", "selection", "cot", "export", "rl"},
    "scoring": {"filter", "vlm", "planner", "selection", "cot", "export", "rl"},
    "planner": {"selection", "cot", "export", "rl"},
    "selection": {"cot", "export", "rl"},
    "cot": {"export", "rl"},
}


def _imported_packages(path: Path) -> set[str]:
    """The fte_pipeline sub-packages a module imports (absolute imports, module level or not)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
        for name in names:
            parts = name.split(".")
            if parts[0] == "fte_pipeline" and len(parts) > 1:
                found.add(parts[1])
    return found


@pytest.mark.parametrize("layer", sorted(FORBIDDEN))
def test_layer_imports_only_downwards(layer):
    offenders = {
        str(p.relative_to(PACKAGE)): sorted(_imported_packages(p) & FORBIDDEN[layer])
        for p in sorted((PACKAGE / layer).rglob("*.py"))
    }
    assert not {k: v for k, v in offenders.items() if v}, f"{layer} imports a higher layer: {offenders}"


def test_the_check_sees_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from fte_pipeline.export.stage import ExportStage\n")
    assert _imported_packages(bad) == {"export"}
