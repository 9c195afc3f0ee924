"""`shapecube ...` run inside the test process: ``cli(*args)`` calls ``shapecube.cli.main`` with
stdout and stderr captured and returns what ``subprocess.run`` would (returncode, stdout,
stderr), without the 4-5 s of imports a fresh interpreter pays per call.

Use a real subprocess where the test needs one: a process to kill, a timeout, output that
goes to the interpreter's own stderr (logging handlers, warnings shown by Python's default
filter) or a fresh interpreter's state (what an import pulls in)."""

from __future__ import annotations

import contextlib
import io
import subprocess

from shapecube.cli import main


def cli(*args) -> subprocess.CompletedProcess:
    out, err = io.StringIO(), io.StringIO()
    argv = [str(a) for a in args]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse: --help (0) and usage errors (2)
            rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return subprocess.CompletedProcess(["shapecube", *argv], rc, out.getvalue(), err.getvalue())
