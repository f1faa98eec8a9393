"""The package's layering: imports point one way, from the command line down to the model, with no cycles.

Every import of a package module inside the package (module level and inside functions) is read
from the source with ``ast``. A module may import from its own subpackage, from a lower layer,
and never from a higher one or from another subpackage of its own layer; the import graph of the
modules has no cycle. The checkers are tested on small made-up graphs so that they can fail.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import navintent_torch

PACKAGE = Path(navintent_torch.__file__).resolve().parent

LAYERS = {
    "utils": 0,
    "kernels": 0,
    "model": 1,
    "inference": 2,
    "data": 3,
    "baselines": 3,
    "offline": 4,
    "evaluation": 4,
    "online": 4,
    "learn": 5,
    "perf": 6,
    "testing": 6,
    "workflows": 6,
    "cli": 7,
    "": 8,  # navintent_torch/__init__.py: the public names
}
"""Layer of each subpackage (or top-level module): higher layers may import lower ones."""


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def import_graph() -> dict[str, set[str]]:
    """``{module: {package modules it imports}}`` over every module of the package."""
    modules = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        pkg = name if _is_package(path) else name.rsplit(".", 1)[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("navintent_torch"):
                    continue
                for alias in node.names:  # `from . import x` imports the module x
                    sub = f"{target}.{alias.name}"
                    deps.add(sub if sub in modules else target)
            elif isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("navintent_torch"))
        graph[name] = {d for d in deps if d in modules and d != name}
    return graph


def layer_of(module: str) -> tuple[str, int]:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else ""
    if top not in LAYERS:
        raise KeyError(f"{module}: subpackage {top!r} has no layer in tests/test_layout.py LAYERS")
    return top, LAYERS[top]


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for mod, deps in graph.items():
        top, rank = layer_of(mod)
        for d in deps:
            dtop, drank = layer_of(d)
            if dtop == top:
                continue
            if drank > rank:
                bad.append(f"{mod} (layer {rank}) imports {d} (layer {drank}), a higher layer")
            elif drank == rank:
                bad.append(f"{mod} imports {d}: two subpackages of the same layer {rank}")
    return sorted(bad)


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of the graph as a list of modules (first == last), or ``None``."""
    state = {}
    stack = []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state:
                c = visit(d)
                if c:
                    return c
        state[n] = 2
        stack.pop()
        return None

    for n in sorted(graph):
        if n not in state:
            c = visit(n)
            if c:
                return c
    return None


def test_every_module_has_a_layer():
    for mod in import_graph():
        layer_of(mod)


def test_imports_point_down():
    assert layer_violations(import_graph()) == []


def test_no_import_cycle():
    assert find_cycle(import_graph()) is None


def test_public_names_importable():
    for name in navintent_torch.__all__:
        assert getattr(navintent_torch, name) is not None


@pytest.mark.parametrize(
    "graph, n_bad",
    [
        (
            {
                "navintent_torch.model.policy": {"navintent_torch.inference.filter"},
                "navintent_torch.inference.filter": set(),
            },
            1,
        ),
        ({"navintent_torch.data.tracks": {"navintent_torch.baselines.cv"}, "navintent_torch.baselines.cv": set()}, 1),
        ({"navintent_torch.cli.ttr": {"navintent_torch.model.ttr"}, "navintent_torch.model.ttr": set()}, 0),
    ],
)
def test_layer_checker_can_fail(graph, n_bad):
    assert len(layer_violations(graph)) == n_bad


def test_cycle_checker_can_fail():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    cyc = find_cycle(g)
    assert cyc is not None and cyc[0] == cyc[-1] and set(cyc) == {"a", "b", "c"}
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_graph_sees_lazy_imports(tmp_path):
    # the real graph includes imports made inside functions (e.g. the CLI's command registry)
    g = import_graph()
    assert "navintent_torch.cli.perf" in g["navintent_torch.cli"]
