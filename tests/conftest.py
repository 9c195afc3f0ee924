import os
import subprocess
import sys
from pathlib import Path

import matplotlib
import pytest

matplotlib.use("Agg")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", default=False, help="run tests marked slow")


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    """In the pytest-xdist controller, before its workers start: fill numba's caches
    (tests/warm_numba.py, the fit and the analysis kernels in two processes side by side), so
    that the workers load the kernels instead of each compiling them. A failure here only means
    the workers compile for themselves."""
    config = session.config
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    script = Path(__file__).with_name("warm_numba.py")
    procs = [subprocess.Popen([sys.executable, str(script), part], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for part in ("fit", "analysis")]
    for p in procs:
        try:
            p.wait(timeout=600)
        except subprocess.TimeoutExpired:
            p.kill()


def pytest_collection_modifyitems(config, items):
    if config.getoption("--run-slow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --run-slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)
