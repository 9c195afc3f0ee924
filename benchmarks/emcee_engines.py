"""The three ways the benchmarks run the paper's emcee: "numba" (what shapecube's fits run),
"lean" (``LeanEnsembleSampler``) and "stock" (``emcee.EnsembleSampler``), the same chains bit for
bit. The references live with the tests that check them (``tests/fit/emcee_reference.py``)."""

from __future__ import annotations

import contextlib
import functools
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fit"))
from emcee_reference import run_emcee, run_emcee_stamps_reference  # noqa: E402

import shapecube.fit.samplers.emcee_numba as _numba  # noqa: E402

ENGINES = ("numba", "lean", "stock")
__all__ = ["ENGINES", "emcee_engine", "run_emcee"]


@contextlib.contextmanager
def emcee_engine(engine: str):
    """Within the block, ``sampler="emcee"`` fits run emcee with ``engine``."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    orig = _numba.run_emcee_stamps
    if engine != "numba":
        _numba.run_emcee_stamps = functools.partial(run_emcee_stamps_reference, lean=engine == "lean")
    try:
        yield
    finally:
        _numba.run_emcee_stamps = orig
