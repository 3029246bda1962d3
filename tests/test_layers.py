"""The package layers: no import runs upward, and no module imports itself in a circle.

Layers, lowest first: ``errors``; ``persist`` (configs, run directories, checkpoints,
provenance); ``envs``; ``algos`` (PPO, the method registry, ``load_policy``); ``nn`` (the
networks register their methods with ``algos``); ``transfer`` and ``analysis``;
``experiments`` (zoo, demo, controls: orchestration); ``api`` (``turret.load``,
``turret.train``, ``turret.transfer``); ``cli``. Imports inside functions count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import turret

ROOT = Path(turret.__file__).parent
RANK = {
    "errors": 0, "persist": 1, "envs": 2, "algos": 3, "nn": 4, "transfer": 5, "analysis": 5,
    "experiments": 6, "api": 7, "cli": 8, "__init__": 8,
}  # fmt: skip


def _modules() -> dict[str, Path]:
    return {
        ".".join(("turret", *p.relative_to(ROOT).with_suffix("").parts)): p
        for p in ROOT.rglob("*.py")
    }


def _imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("turret"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("turret")}
    return found


def _layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_no_import_runs_upward():
    upward = []
    for module, path in _modules().items():
        for imported in _imports(path):
            if imported != "turret" and RANK[_layer(imported)] > RANK[_layer(module)]:
                upward.append(f"{module} imports {imported}")
    assert upward == []


def test_persistence_imports_only_errors_and_itself():
    for module, path in _modules().items():
        if _layer(module) == "persist":
            # ``import turret`` for its version number is not a layer
            layers = {_layer(m) for m in _imports(path) if m != "turret"}
            assert layers <= {"errors", "persist"}, module


def test_no_circular_imports():
    modules = _modules()
    graph = {m: {i for i in _imports(p) if i in modules and i != m} for m, p in modules.items()}
    cycles, state = [], {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = "open"
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                cycles.append(" -> ".join([*stack[stack.index(n) :], n]))
            elif n not in state:
                visit(n, [*stack, n])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []
