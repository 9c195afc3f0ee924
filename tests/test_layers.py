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


def test_no_import_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]  # the check sees one
    graph = _module_graph()
    assert len(graph) > 20 and "shapecube.calibrate" in graph["shapecube.analysis"]
    # the package's __init__ is the top: importing it from a module below is a circle too
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_plots_compute_nothing_and_analysis_sits_below_report_and_plots():
    graph = _module_graph()
    assert "shapecube.analysis" not in graph["shapecube.plots"]
    assert "shapecube.report" not in graph["shapecube.analysis"] | graph["shapecube.plots"]
    assert "shapecube" not in graph["shapecube.calibrate"] | graph["shapecube.simulate"]


def test_no_module_over_450_lines():
    """Split by job: no module of the package grows past 450 lines (issue 11's limit)."""
    long = {str(f.relative_to(ROOT)): n for f in ROOT.rglob("*.py")
            if (n := len(f.read_text().splitlines())) > 450}
    assert not long, f"modules over 450 lines: {long}"
