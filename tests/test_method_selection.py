"""No xarray selection by method through a keyword argument named ``method`` (issue 20, defect 3).

``.sel(method=...)`` and ``.reindex(method=...)`` pass the value to xarray's own fill/interpolation
keyword and silently select nothing (or the wrong thing); the package selects methods with the
dict form ``.sel({"method": ...})`` / ``.reindex(indexers={"method": ...})``. ``isel``/``loc``
are held to the same form, so one rule covers every call."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
CALLS = {"sel", "isel", "reindex", "reindex_like", "loc", "drop_sel", "where_sel"}


def method_keyword_calls(source: str, filename: str = "<string>") -> list[str]:
    """'file:line: .name(method=...)' for every call of a selection method with a keyword
    argument named ``method``."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in CALLS:
            if any(k.arg == "method" for k in node.keywords):
                found.append(f"{filename}:{node.lineno}: .{node.func.attr}(method=...)")
    return found


def test_the_check_finds_keyword_selections():
    bad = 'a = ds.sel(method="lsst")\nb = cal["x"].reindex(method=["a"]).T\nc = ds.isel(method=0)\n'
    assert len(method_keyword_calls(bad)) == 3
    good = 'a = ds.sel({"method": "lsst"})\nb = x.reindex(indexers={"method": m})\nc = f(method=1)\n'
    assert method_keyword_calls(good) == []


def test_no_source_file_selects_methods_by_keyword():
    files = sorted(SRC.rglob("*.py"))
    assert files, SRC
    found = [hit for f in files for hit in method_keyword_calls(f.read_text(), str(f.relative_to(SRC)))]
    assert not found, "select methods with the dict form ds.sel({'method': ...}):\n" + "\n".join(found)
