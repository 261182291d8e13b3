"""The package's import graph has no cycle, except type-only imports and the known one.

Every ``import`` / ``from … import`` statement of ``morfeo_calib`` counts, including the
imports inside functions (a cycle held by a function-level import is still a cycle);
imports under ``if TYPE_CHECKING:`` do not (type-only). Edges go to the imported module
(``from pkg import name`` goes to ``pkg.name`` when that is a module, else to ``pkg``).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "morfeo_calib"

#: Known cycles, each as the set of modules of its strongly connected component (none:
#: the control maths no longer read the configuration models, see control/adapters.py).
KNOWN_CYCLES: list[set[str]] = []


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else getattr(t, "attr", None)
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    for n in ast.walk(sub):
                        if hasattr(n, "lineno"):
                            lines.add(n.lineno)
    return lines


def import_graph() -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        skip = _type_checking_lines(tree)
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(tree):
            if getattr(node, "lineno", None) in skip:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    pkg = ".".join(base + ([node.module] if node.module else []))
                else:
                    pkg = node.module or ""
                targets = [
                    f"{pkg}.{a.name}" if f"{pkg}.{a.name}" in mods else pkg for a in node.names
                ]
            for t in targets:
                if t in mods and t != mod:
                    graph[mod].add(t)
    return graph


def _sccs(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's strongly connected components with more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[set[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_except_the_known_one():
    cycles = _sccs(import_graph())
    unexpected = [c for c in cycles if not any(c <= known for known in KNOWN_CYCLES)]
    assert not unexpected, "import cycles: " + "; ".join(
        " <-> ".join(sorted(c)) for c in unexpected
    )


def test_products_import_neither_config_nor_stages():
    g = import_graph()
    for mod, deps in g.items():
        if mod.startswith("morfeo_calib.products"):
            bad = {d for d in deps if d.split(".")[1:2] not in (["products"], ["errors"])}
            bad -= {"morfeo_calib", "morfeo_calib.plugins"}
            assert not bad, f"{mod} imports {sorted(bad)}"


def test_graph_sees_function_level_imports():
    g = import_graph()
    # runner.loop_products imports pi_block inside a function
    assert "morfeo_calib.projection.stage" in g["morfeo_calib.runner.loop_products"]
