"""The notebooks run top to bottom, at reduced sizes, and show what they promise.

Each notebook reads its sizes from ``SHAPECUBE_NB_*`` environment variables in its first
("parameters") cell; here they are set small (a few dozen galaxies, 12 walkers, 20 + 20 steps),
the kernel inherits them, and it runs in a temporary folder so every store lands there. Cells
carry ``tags`` naming what they show; the assertions read those cells' outputs.
Together the three take about a minute on 2 cores (``pytest --durations=0``).
"""

from __future__ import annotations

import re
from pathlib import Path

import nbclient  # noqa: E402
import nbformat  # noqa: E402  (dev extra: a missing one fails the suite, never skips it)
import pytest

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
FIT = {"SHAPECUBE_NB_WALKERS": "12", "SHAPECUBE_NB_BURN": "20", "SHAPECUBE_NB_STEPS": "20",
       "SHAPECUBE_NB_SEED": "1"}


@pytest.fixture(scope="module", autouse=True)
def _kernel():
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec("python3")
    except NoSuchKernel:  # pragma: no cover - ipykernel is a dev dependency
        pytest.skip("no 'python3' Jupyter kernel (pip install ipykernel)")


def run_notebook(name: str, tmp_path: Path, monkeypatch, **env) -> nbformat.NotebookNode:
    """Execute ``notebooks/<name>`` in ``tmp_path`` with the reduced sizes; any cell error fails."""
    for key, value in {**FIT, **env}.items():
        monkeypatch.setenv(key, str(value))
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the notebooks use the inline backend
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError, with the cell's traceback, on any error
    errors = [o for c in nb.cells for o in c.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    return nb


def cell(nb, tag: str):
    found = [c for c in nb.cells if tag in c.get("metadata", {}).get("tags", [])]
    assert len(found) == 1, f"expected one cell tagged {tag!r}, found {len(found)}"
    return found[0]


def text(c) -> str:
    """Everything a cell printed or displayed as text (stream, text/plain, text/html)."""
    parts = []
    for o in c.get("outputs", []):
        if o.get("output_type") == "stream":
            parts.append(o["text"])
        data = o.get("data", {})
        parts += [data[k] for k in ("text/plain", "text/html") if k in data]
    return "\n".join(parts)


def images(c) -> int:
    return sum("image/png" in o.get("data", {}) for o in c.get("outputs", []))


def test_parameters_cell_comes_first():
    for path in sorted(NOTEBOOKS.glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        assert "parameters" in code[0].metadata.get("tags", []), path.name
        assert "os.environ.get(" in code[0].source, path.name
        # committed with cleared outputs: small diffs, no embedded images
        assert all(not c.get("outputs") for c in code), f"{path.name} has outputs committed"


def test_quickstart(tmp_path, monkeypatch):
    nb = run_notebook("01-quickstart.ipynb", tmp_path, monkeypatch, SHAPECUBE_NB_GALAXIES=8)
    assert "dask.array" in text(cell(nb, "cube-repr"))
    for tag in ("stamps", "traces", "posterior"):
        assert images(cell(nb, tag)) == 1, tag
    table = text(cell(nb, "fit-table"))
    for column in ("e1", "e2", "e_lensed1", "e_lensed2", "e_err", "lsst", "euclid", "catcomb", "jointpix"):
        assert column in table, column
    summary = text(cell(nb, "method-summary"))
    assert all(m in summary for m in ("lsst", "euclid", "catcomb", "jointpix"))


@pytest.mark.slow  # ~60 s on 2 cores; the notebooks' machinery: test_quickstart
def test_reproduce_the_paper(tmp_path, monkeypatch):
    store = tmp_path / "small.zarr"
    nb = run_notebook("02-reproduce-the-paper.ipynb", tmp_path, monkeypatch, SHAPECUBE_NB_GALAXIES=48,
                      SHAPECUBE_NB_CHUNK=16, SHAPECUBE_NB_STORE=store, SHAPECUBE_NB_GR_GALAXIES=2,
                      SHAPECUBE_NB_GR_REPEATS=2)
    assert store.exists(), "the notebook should have written the missing store"
    assert "48/48 galaxies done" in text(cell(nb, "store"))
    assert "dask.array" in text(cell(nb, "cube-repr"))
    assert "coarse" in text(cell(nb, "calibrate"))  # 48 galaxies: far below the precision grid's 7,200
    for n in range(1, 7):
        assert images(cell(nb, f"figure-{n}")) == 1, f"figure {n}"
    table = text(cell(nb, "summary-table"))
    for row in ("mean shrinkage delta_e^lsst / delta_e^jointpix", "mean shrinkage delta_e^euclid",
                "mean shrinkage delta_e^catcomb", "N_eff gain jointpix vs catcomb", "largest |m|",
                "Gelman-Rubin R jointpix"):
        assert row in table, row
    for paper in ("2.32", "1.55", "1.14"):  # the paper's shrinkage numbers beside ours
        assert paper in table, paper


@pytest.mark.slow  # ~70 s on 2 cores; its kill/resume path is tests/store/test_cube.py's
def test_scale_out(tmp_path, monkeypatch):
    nb = run_notebook("03-scale-out.ipynb", tmp_path, monkeypatch, SHAPECUBE_NB_GALAXIES=32,
                      SHAPECUBE_NB_CHUNK=8, SHAPECUBE_NB_CLI_GALAXIES=32, SHAPECUBE_NB_OUTDIR=tmp_path)
    assert "32/32" in text(cell(nb, "cluster-write"))  # the progress bar reached the end
    assert "'chunks_done': 4" in text(cell(nb, "status"))
    assert "SIGKILL" in text(cell(nb, "kill"))
    done = re.search(r"(\d+)/8 chunks done", text(cell(nb, "status-after-kill")))
    assert done and 2 <= int(done.group(1)) < 8, text(cell(nb, "status-after-kill"))
    resumed = text(cell(nb, "resume"))
    assert f"resuming: {done.group(1)}/8 chunks already done" in resumed
    assert "done: 8/8 chunks" in resumed
    assert "left untouched (same done_at): True" in text(cell(nb, "resume-check"))
    assert (tmp_path / "nb03-cluster.zarr").exists() and (tmp_path / "nb03-interrupted.zarr").exists()
