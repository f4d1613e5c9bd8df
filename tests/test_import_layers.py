"""The packages' import graph: no cycles (function-level imports included: a lazy import that
hides a cycle is still one), and each layer imports only what docs/architecture.md allows it.

Imports under ``if TYPE_CHECKING:`` are type annotations, not run, and are left out.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("estimator", "vehicle_sim", "mavwire", "gcs")
# what each package may import, of the project's packages and of the I/O libraries
MAY_IMPORT = {
    "estimator": set(),
    "mavwire": set(),
    "vehicle_sim": {"estimator", "mavwire"},
    "gcs": {"estimator", "mavwire", "vehicle_sim"},
}
IO_LIBRARIES = {"pymavlink", "mcap", "rerun", "mcap_protobuf", "foxglove", "matplotlib"}
# the mathematics never imports I/O (DESIGN.md): the filter, and the quadcopter model
NO_IO = ("estimator.", "vehicle_sim.dynamics", "vehicle_sim.controller", "vehicle_sim.rotors")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            if "generated" in p.parts:
                continue
            parts = p.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = p
    return out


def _runtime_imports(tree: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement, at any depth, except those under ``if TYPE_CHECKING:``."""
    out = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and ast.unparse(child.test).endswith("TYPE_CHECKING"):
                for c in child.orelse:
                    visit(c)
                continue
            if isinstance(child, ast.Import | ast.ImportFrom):
                out.append(child)
            visit(child)

    visit(tree)
    return out


def _graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(project module -> project modules it imports, module -> top-level libraries)."""
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = defaultdict(set)
    libs: dict[str, set[str]] = defaultdict(set)
    for name, path in mods.items():
        pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in _runtime_imports(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
                targets = [f"{mod}.{a.name}" for a in node.names]
            else:
                targets = [f"{node.module}.{a.name}" for a in node.names]
            for t in targets:
                if t.split(".")[0] in PACKAGES:
                    r = resolve(t)
                    if r and r != name:
                        edges[name].add(r)
                else:
                    libs[name].add(t.split(".")[0])
    return edges, libs


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles() -> None:
    edges, _ = _graph()
    cycles = _cycles(edges)
    detail = [
        f"{c}: " + "; ".join(f"{v} -> {sorted(edges[v] & set(c))}" for v in c) for c in cycles
    ]
    assert not cycles, "import cycles:\n" + "\n".join(detail)


def test_each_package_imports_only_its_layers() -> None:
    edges, libs = _graph()
    wrong = [
        f"{m} imports {t}"
        for m, ts in edges.items()
        for t in ts
        if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in MAY_IMPORT[m.split(".")[0]]
    ]
    wrong += [
        f"{m} imports {lib}"
        for m, ls in libs.items()
        for lib in ls & IO_LIBRARIES
        if m.startswith(NO_IO) or m in (n.rstrip(".") for n in NO_IO)
    ]
    assert not wrong, "\n".join(sorted(wrong))


def test_the_graph_sees_function_level_imports() -> None:
    """The check reads imports inside functions: a cycle hidden in one would show."""
    tree = ast.parse("def f():\n    from gcs import cli\nif TYPE_CHECKING:\n    import mcap\n")
    names = [ast.unparse(n) for n in _runtime_imports(tree)]
    assert names == ["from gcs import cli"]
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
