"""The bus is the only thing between the gateway and the virtual robot: a scan of imports keeps it so."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(package: str) -> set[tuple[str, str]]:
    found = set()
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found |= {(str(path.relative_to(ROOT)), a.name.split(".")[0]) for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add((str(path.relative_to(ROOT)), node.module.split(".")[0]))
    return found


def test_dependency_direction() -> None:
    forbidden = {"gateway": {"virtual_robot", "elastic_hil"}, "virtual_robot": {"gateway", "elastic_hil"},
                 "drivers": {"gateway", "virtual_robot", "elastic_hil"}}
    bad = [(f, m) for pkg, banned in forbidden.items() for f, m in _imports(pkg) if m in banned]
    assert bad == []
    assert any(m == "drivers" for _, m in _imports("virtual_robot"))
    assert any(m == "drivers" for _, m in _imports("gateway"))
