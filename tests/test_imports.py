"""The import graph: no cycle among the modules of solver/, and the layers point one way
(clients -> service -> solver)."""

import ast

from tests.conftest import ROOT

LAYER = "unit"  # tests/conftest.py: unit, integration (Zenoh, processes) or system


def module_name(path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def module_imports(path, package: str, modules: set[str] | None = None) -> set[str]:
    """The modules of `package` that the module at `path` imports, at import time or later
    (inside functions: a deferred import is still a dependency), not those under
    `if TYPE_CHECKING:` (annotations only).  With the
    set of the package's `modules`, `from x import y` counts as x.y when that is a module
    (`from . import kernels` needs solver.kernels, not solver's __init__), else as x."""
    name = module_name(path)
    here = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: set[str] = set()
    body = list(ast.parse(path.read_text()).body)
    while body:
        node = body.pop(0)
        if isinstance(node, ast.If) and _is_type_checking(node):
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = here.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.add(sub if modules is not None and sub in modules else base)
        else:
            body.extend(ast.iter_child_nodes(node))
    return {m for m in out if m == package or m.startswith(package + ".")}


def import_graph(package: str) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (only the names that are modules)."""
    paths = sorted((ROOT / package).rglob("*.py"))
    modules = {module_name(p): p for p in paths}
    names = set(modules)
    return {m: {i for i in module_imports(p, package, names) if i in names and i != m}
            for m, p in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every cycle found by a depth-first search (one per back edge), as module lists."""
    found, state, stack = [], {}, []

    def visit(m: str) -> None:
        state[m] = "open"
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == "open":
                found.append([*stack[stack.index(n):], n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


def test_solver_has_no_import_cycle():
    """No module of solver/ imports, at import time, one that imports it back (through any
    chain; a package's __init__ counts as the module that imports its re-exports)."""
    graph = import_graph("solver")
    assert "solver.tick" in graph and "solver.steps.lifted" in graph["solver.steps"]
    assert "solver.kernels" in graph["solver.tick"] and "solver" not in graph["solver.tick"]
    assert cycles(graph) == []


def test_layers_point_one_way():
    """solver imports nothing from service or clients; service nothing from clients."""
    for package, forbidden in (("solver", ("service", "clients")), ("service", ("clients",))):
        for path in sorted((ROOT / package).rglob("*.py")):
            for other in forbidden:
                assert not module_imports(path, other), f"{module_name(path)} imports {other}"
