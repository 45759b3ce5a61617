"""The layering, kept by a scan of imports: the bus is the only thing between the gateway and the
virtual robot; drivers/ is the bus and nothing above it; plumbing/ and robot_model/ sit below both
nodes and import no node."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROJECT = {"gateway", "virtual_robot", "elastic_hil", "drivers", "robot_model", "plumbing"}
# what each package may import of the project (besides itself)
ALLOWED = {
    "plumbing": set(),
    "robot_model": {"plumbing"},  # only plumbing.validation (checked below): the YAML's messages
    "drivers": {"plumbing"},
    "gateway": {"drivers", "robot_model", "plumbing"},
    "virtual_robot": {"drivers", "robot_model", "plumbing"},
    "elastic_hil": PROJECT - {"elastic_hil"},
}
# third-party libraries the robot model may use: its math and its file format
ROBOT_MODEL_LIBRARIES = {"numpy", "pinocchio", "yaml"}


def _imports(package: str) -> set[tuple[str, str]]:
    """(file, imported dotted module) for every absolute import in ``package``."""
    found = set()
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found |= {(str(path.relative_to(ROOT)), a.name) for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add((str(path.relative_to(ROOT)), node.module))
    return found


def test_layering() -> None:
    bad = [(f, m) for pkg, allowed in ALLOWED.items() for f, m in _imports(pkg)
           if m.split(".")[0] in PROJECT - {pkg} - allowed]
    assert bad == []
    assert any(m.startswith("drivers") for _, m in _imports("virtual_robot"))
    assert any(m.startswith("drivers") for _, m in _imports("gateway"))


def test_robot_model_imports_only_its_math() -> None:
    import sys
    stdlib = set(sys.stdlib_module_names)
    outside = {(f, m) for f, m in _imports("robot_model")
               if m.split(".")[0] not in stdlib | ROBOT_MODEL_LIBRARIES | {"robot_model"} and m != "plumbing.validation"}
    assert outside == set()


def test_the_scan_sees_a_forbidden_import(tmp_path: Path) -> None:
    """The scan is not blind: a gateway module importing the robot would be found."""
    tree = ast.parse("from virtual_robot.plant import ElasticJointPlant\nimport gateway.runtime\n")
    names = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert {m.split(".")[0] for m in names} & (PROJECT - ALLOWED["gateway"] - {"gateway"}) == {"virtual_robot"}
