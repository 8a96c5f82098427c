"""No import cycles among the package's modules, counting every import statement anywhere in a file:
module level, under ``if``/``try``, and inside functions. A deferred (function-level) import only hides a
cycle until the function runs, so it counts too, unless the edge is on :data:`ALLOWED_LAZY_IMPORTS` with
the reason it must stay. A package ``__init__`` that imports a submodule which imports the package back
is a cycle too: the tokenizer and expert registries live in ``base.py`` modules for that reason."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_histat"

#: ``(importer, imported) -> why`` for function-level imports that may close a cycle. Only imports inside
#: a function are honoured (a module-level cycle is never allowed). Empty: no cycle needs one today; add
#: an edge only with a reason (e.g. a heavy optional simulator that must load on first use).
ALLOWED_LAZY_IMPORTS: dict[tuple[str, str], str] = {}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported_names(node: ast.Import | ast.ImportFrom, package: str) -> set[str]:
    """Every module name the statement may load: ``from a.b import c`` -> ``a.b`` and ``a.b.c``."""
    if isinstance(node, ast.Import):
        return {a.name for a in node.names}
    base = node.module or ""
    if node.level:
        up = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(up + ([node.module] if node.module else []))
    return {base} | {f"{base}.{a.name}" for a in node.names}


def _imports(tree: ast.AST, package: str) -> list[tuple[str, bool]]:
    """``(imported module, inside a function)`` for every import statement of ``tree``."""
    found = []

    def visit(node: ast.AST, in_function: bool) -> None:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            found.extend((name, in_function) for name in _imported_names(node, package))
        nested = in_function or isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        for child in ast.iter_child_nodes(node):
            visit(child, nested)

    visit(tree, False)
    return found


def import_graph(sources: dict[str, str] | None = None, packages: set[str] | None = None,
                 allowed: dict[tuple[str, str], str] | None = None) -> dict[str, set[str]]:
    """Module -> the package modules it imports. ``sources`` (module -> code) and ``packages`` (which of
    them are ``__init__``) replace the files on disk, for testing the checker; ``allowed`` defaults to
    :data:`ALLOWED_LAZY_IMPORTS`."""
    if sources is None:
        paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
        sources = {name: path.read_text() for name, path in paths.items()}
        packages = {name for name, path in paths.items() if path.name == "__init__.py"}
    packages = packages or set()
    allowed = ALLOWED_LAZY_IMPORTS if allowed is None else allowed
    graph = {}
    for name, code in sources.items():
        package = name if name in packages else name.rpartition(".")[0]
        graph[name] = {dep for dep, lazy in _imports(ast.parse(code), package)
                       if dep in sources and dep != name and not (lazy and (name, dep) in allowed)}
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    cycles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "active"
        for dep in sorted(graph[node]):
            if state.get(dep) == "active":
                cycles.append(stack[stack.index(dep):] + [dep])
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return cycles


def test_the_checker_finds_a_cycle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_the_checker_sees_imports_inside_functions():
    sources = {
        "p": "from p.b import f\n",
        "p.a": "from p.b import f\n",
        "p.b": "import os\n\ndef f():\n    if os:\n        from p.a import g\n    return g\n",
        "p.c": "class C:\n    def m(self):\n        from . import a\n",
    }
    graph = import_graph(sources, packages={"p"}, allowed={})
    assert graph == {"p": {"p.b"}, "p.a": {"p.b"}, "p.b": {"p.a"}, "p.c": {"p", "p.a"}}
    assert find_cycles(graph) == [["p.b", "p.a", "p.b"]]
    # an allow-listed edge is dropped only where it is lazy
    assert find_cycles(import_graph(sources, packages={"p"}, allowed={("p.b", "p.a"): "why"})) == []
    module_level = {**sources, "p.b": "from p.a import g\n"}
    assert find_cycles(import_graph(module_level, packages={"p"}, allowed={("p.b", "p.a"): "why"})) != []


def test_allowed_lazy_imports_are_still_needed():
    """Every allow-listed edge names two package modules and has a reason (no stale entries)."""
    graph = import_graph(allowed={})
    for (importer, imported), why in ALLOWED_LAZY_IMPORTS.items():
        assert why.strip(), (importer, imported)
        assert imported in graph.get(importer, ()), f"{importer} no longer imports {imported}; drop the entry"


def test_no_import_cycles_in_the_package():
    graph = import_graph()
    assert len(graph) > 50 and any(graph.values())  # it read the package
    assert find_cycles(graph) == []
