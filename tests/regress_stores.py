"""Small real stores shared by the regression test modules (tests/store, tests/report,
tests/test_properties_stores.py), each built once per session through the CLI.

Chains are the cheapest the CLI accepts (12 walkers x (2 + 2) steps, thin 1, synchronous):
the fits are poor (most are flagged), which does not matter for what these stores test
(store layout, verification, CLI messages)."""

import shutil

from shapecube.cli import main

TINY = ["--walkers", "12", "--burn", "2", "--steps", "2", "--set", "fit.thin=1", "--seed", "1",
        "--scheduler", "synchronous", "--no-progress"]

_built = {}


def run_args(n: int, chunk: int) -> list[str]:
    """`shapecube run` arguments (without --store) of the n-galaxy store in chunks of ``chunk``."""
    return ["run", "--galaxies", str(n), "--chunk", str(chunk), *TINY]


def built_store(tmp_path_factory, n: int, chunk: int):
    """Path of a finished store of ``n`` galaxies in chunks of ``chunk`` (built once per session;
    callers that change it must work on a copy, :func:`copy_store`)."""
    key = (n, chunk)
    if key not in _built:
        path = tmp_path_factory.mktemp(f"regress_n{n}_c{chunk}") / f"g{n}.zarr"
        rc = main([*run_args(n, chunk), "--store", str(path)])
        assert rc == 0, f"building the {n}-galaxy store failed (exit {rc})"
        _built[key] = path
    return _built[key]


def copy_store(src, dst):
    shutil.copytree(src, dst)
    return dst
