"""The import graph of simb's packages: no circle, no upward import, few function-level imports, unique names."""

from __future__ import annotations

import ast
import subprocess
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYERS = ("kernels", "envs", "agents_free_training")
"""Lowest first: a module may import its own layer and the layers before it, never one after it."""

MAX_FUNCTION_LEVEL_IMPORTS = 5
"""Project imports inside functions hide the graph; the few allowed each carry a comment with the reason."""


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def project_sources() -> dict[str, tuple[Path, str]]:
    """module name -> (path, source) for every .py file of the layers."""
    return {module_name(p): (p, p.read_text()) for layer in LAYERS for p in sorted((ROOT / layer).rglob("*.py"))}


def imports_of(name: str, path: Path, source: str, modules: set[str]) -> list[tuple[str, int, bool]]:
    """(imported project module, line, inside a function) for every import statement in one module."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            targets = []
            if isinstance(child, ast.Import):
                targets = [a.name for a in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    anchor = package.split(".")[: len(package.split(".")) - (child.level - 1)]
                    base = ".".join([*anchor, base] if base else anchor)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in child.names]
            for t in targets:
                while t and t not in modules:
                    t = t.rpartition(".")[0]
                if t and t != name:
                    found.append((t, child.lineno, in_function))
            visit(child, inner)

    visit(ast.parse(source), False)
    return found


def layer_of(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle of the graph, as a list of modules, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def walk(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := walk(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := walk(node)):
            return cycle
    return None


def import_graph(sources: dict[str, tuple[Path, str]]) -> tuple[dict[str, set[str]], list[tuple[str, str, int, bool]]]:
    modules = set(sources)
    graph: dict[str, set[str]] = {m: set() for m in modules}
    edges = []
    for name, (path, source) in sources.items():
        for target, line, in_function in imports_of(name, path, source, modules):
            # A package's __init__ re-exporting its submodules is not a dependency of those submodules on it.
            if not target.startswith(name + ".") or path.name != "__init__.py":
                graph[name].add(target)
            edges.append((name, target, line, in_function))
    return graph, edges


# --------------------------------------------------------------------------------------------------
def test_no_import_circle():
    graph, _ = import_graph(project_sources())
    assert find_cycle(graph) is None, f"import circle: {' -> '.join(find_cycle(graph))}"


def test_no_upward_import():
    _, edges = import_graph(project_sources())
    upward = [f"{a}:{line} imports {b}" for a, b, line, _ in edges if layer_of(b) > layer_of(a)]
    assert not upward, upward


def test_function_level_imports_are_few_and_explained():
    sources = project_sources()
    _, edges = import_graph(sources)
    inside = [(a, b, line) for a, b, line, in_function in edges if in_function]
    assert len(inside) <= MAX_FUNCTION_LEVEL_IMPORTS, inside
    for a, b, line in inside:
        text = sources[a][1].splitlines()[line - 1]
        assert "#" in text, f"{a}:{line}: a function-level import of {b} needs a one-line reason in a comment"


def test_no_two_modules_share_a_file_name():
    tracked = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    names = Counter(Path(p).name for p in tracked if Path(p).name not in ("__init__.py", "conftest.py"))
    assert not [n for n, c in names.items() if c > 1], {n: c for n, c in names.items() if c > 1}


def test_the_checks_can_fail():
    """The graph code finds a planted circle and a planted upward import (so the tests above are not vacuous)."""
    fake = {
        "kernels.a": (Path("kernels/a.py"), "from .b import x\n"),
        "kernels.b": (Path("kernels/b.py"), "def f():\n    from kernels.a import y\n"),
        "envs.c": (Path("envs/c.py"), "import agents_free_training.d\n"),
        "agents_free_training.d": (Path("agents_free_training/d.py"), "import kernels.a\n"),
    }
    graph, edges = import_graph(fake)
    assert find_cycle(graph) == ["kernels.a", "kernels.b", "kernels.a"]
    assert [(a, b) for a, b, _, _ in edges if layer_of(b) > layer_of(a)] == [("envs.c", "agents_free_training.d")]
    assert [(a, b) for a, b, _, inside in edges if inside] == [("kernels.b", "kernels.a")]
