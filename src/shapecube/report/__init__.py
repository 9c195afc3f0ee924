"""Reporting: the paper's figures (``figures``), the report and the comparison of runs as
Markdown with their tables (``markdown``), and the summary printed at the end of a run
(``run_summary``)."""

import importlib as _importlib

#: public name -> the module of this package that defines it, imported on first use (PEP 562):
#: importing ``shapecube`` (which needs a module of this package) does not pull in flox and numba
#: dispatch tables that only the calibration uses
_PUBLIC = {"write_compare": "markdown", "write_report": "markdown"}
__all__ = sorted(_PUBLIC)


def __getattr__(name):
    if name in _PUBLIC:
        return getattr(_importlib.import_module(f"{__name__}.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
