"""The package's layers point one way: no import circle between its modules, counting the
imports inside functions too."""

import ast
from pathlib import Path

import shapecube

ROOT = Path(shapecube.__file__).parent


def _module_graph():
    mods = {}
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    graph = {m: set() for m in mods}
    for m, f in mods.items():
        package = m if f.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for a in node.names:  # a submodule, or a name defined in the target module
                    name = f"{target}.{a.name}" if f"{target}.{a.name}" in mods else target
                    if name in mods and name != m:
                        graph[m].add(name)
            elif isinstance(node, ast.Import):
                graph[m] |= {a.name for a in node.names if a.name in mods and a.name != m}
    return graph


def _cycle(graph):
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        state[m] = 2
        stack.pop()
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def _imports_of(graph, package):
    """Every shapecube module that a module of ``package`` (or ``package`` itself) imports."""
    return set().union(*(deps for m, deps in graph.items() if m == package or m.startswith(package + ".")))


def _in(modules, package):
    return sorted(m for m in modules if m == package or m.startswith(package + "."))


def test_no_import_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]  # the check sees one
    graph = _module_graph()
    assert len(graph) > 20 and "shapecube.analysis.calibration" in graph["shapecube.analysis.headline"]
    # the package's __init__ is the top: importing it from a module below is a circle too
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


#: package -> the packages it must never import (the layers of docs/architecture.md)
FORBIDDEN = {
    "shapecube.sim": ("shapecube.fit", "shapecube.settings", "shapecube.store", "shapecube.analysis", "shapecube.report"),
    "shapecube.fit": ("shapecube.settings", "shapecube.store", "shapecube.analysis", "shapecube.report"),
    "shapecube.settings": ("shapecube.store", "shapecube.analysis", "shapecube.report"),
    "shapecube.store": ("shapecube.analysis", "shapecube.report"),
    "shapecube.analysis": ("shapecube.store", "shapecube.report", "shapecube.settings"),
    "shapecube.report": ("shapecube.store", "shapecube.fit", "shapecube.sim.stamps"),
}
TOP = ("shapecube.accessor", "shapecube.cli", "shapecube.testing")


def test_layers_point_one_way():
    graph = _module_graph()
    bad = []
    for package, never in FORBIDDEN.items():
        used = _imports_of(graph, package)
        for other in never + TOP:
            bad += [f"{package} imports {m}" for m in _in(used, other)]
    assert not bad, "\n".join(bad)
    # the check sees a violation: the accessor (top) imports the store
    assert _in(_imports_of(graph, "shapecube.accessor"), "shapecube.store")


def test_figures_compute_nothing_and_analysis_sits_below_report():
    graph = _module_graph()
    assert not _in(graph["shapecube.report.figures"], "shapecube.analysis")
    assert "shapecube" not in _imports_of(graph, "shapecube.analysis") | _imports_of(graph, "shapecube.sim")


def test_each_name_is_imported_from_the_module_that_defines_it():
    """No shims: a module imports a shapecube name only from the module that defines it (a
    package's ``__init__`` hands on its public names; nothing else re-exports)."""
    defined = {}
    for f in ROOT.rglob("*.py"):
        if f.name == "__init__.py":
            continue
        mod = ".".join(f.relative_to(ROOT.parent).with_suffix("").parts)
        body = ast.parse(f.read_text()).body
        for node in body + [n for t in body if isinstance(t, ast.Try) for n in t.body]:
            names = []
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                names = [node.name]
            elif isinstance(node, ast.Assign):
                names = [t.id for t in node.targets if isinstance(t, ast.Name)]
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                names = [node.target.id]
            defined[mod] = defined.get(mod, set()) | set(names)
    bad = []
    for f in ROOT.rglob("*.py"):
        if f.name == "__init__.py":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and not node.level and (node.module or "").startswith("shapecube."):
                if node.module not in defined:
                    continue  # a package: ``from shapecube.fit import batch`` names a module
                for a in node.names:
                    if a.name not in defined[node.module] and f"{node.module}.{a.name}" not in defined:
                        bad.append(f"{f.relative_to(ROOT)}: {a.name} from {node.module}")
            if isinstance(node, ast.ImportFrom) and node.level:
                bad.append(f"{f.relative_to(ROOT)}: relative import (..) {node.module}") if node.level > 1 else None
    assert not bad, "names imported from a module that does not define them:\n" + "\n".join(bad)
