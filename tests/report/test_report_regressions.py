"""Regression tests of `shapecube report` and `compare` (issue 20, defects 5 and 6; taken from
branch `regress`, tests/report/test_cli_regressions.py): report on a store too small for any
grid, compare of a store with itself."""

import re

import pytest
from regress_stores import built_store

from shapecube.cli import main
from shapecube.testing import synthetic_cube

DOUBLED = "shapecube report: error: shapecube report"


@pytest.fixture(scope="session")
def store32(tmp_path_factory):
    return built_store(tmp_path_factory, 32, 16)


def _check_messages(text):
    assert DOUBLED not in text, text
    assert "edges=" not in text and "grid_edges(" not in text, f"Python advice on the command line:\n{text}"
    assert "Traceback" not in text, text


# --- defect 5: report on a cube too small for the coarsest grid ---------------------------------

@pytest.mark.parametrize("partial", [False, True], ids=["plain", "partial-flag"])
def test_report_on_32_galaxy_store_writes_what_it_can(store32, tmp_path, capsys, partial):
    out = tmp_path / "rep"
    rc = main(["report", str(store32), "--out", str(out), "--bootstrap", "2", *(["--partial"] if partial else [])])
    cap = capsys.readouterr()
    text = cap.out + cap.err
    _check_messages(text)
    assert rc == 0, text
    assert (out / "report.md").is_file()
    for n in (1, 2):
        assert (out / f"fig{n}.png").is_file(), f"fig{n}.png not written"
    needs = [line for line in text.splitlines() if "need" in line.lower() and re.search(r"\d", line)]
    assert len(needs) == 1, f"expected one line saying which products need how many galaxies:\n{text}"


@pytest.fixture(scope="module")
def half_pending_store(tmp_path_factory):
    """A 32-galaxy (synthetic) store whose second chunk is pending: its status chunk is gone."""
    path = tmp_path_factory.mktemp("pending") / "half.zarr"
    synthetic_cube(32, seed=3, noise=0.1, chunk=16).shapecube.to_store(path, progress=False, scheduler="synchronous")
    status_chunk = path / "status" / "c" / "1"
    assert status_chunk.is_file()
    status_chunk.unlink()
    return path


def test_report_messages_on_a_partial_tiny_store(half_pending_store, tmp_path, capsys):
    """Refused without --partial: one prefix, the advice names --partial; with --partial the 16
    finished galaxies get what they can (exit 0), never a doubled prefix or `edges=` advice."""
    rc = main(["report", str(half_pending_store), "--out", str(tmp_path / "a"), "--bootstrap", "2"])
    cap = capsys.readouterr()
    _check_messages(cap.out + cap.err)
    assert rc == 2 and "--partial" in cap.err, cap.err
    assert cap.err.count("shapecube report:") == 1, cap.err
    rc = main(["report", str(half_pending_store), "--out", str(tmp_path / "b"), "--bootstrap", "2", "--partial"])
    cap = capsys.readouterr()
    _check_messages(cap.out + cap.err)
    assert rc == 0, cap.err
    assert (tmp_path / "b" / "fig1.png").is_file()


# --- defect 6: compare A A ------------------------------------------------------------------------

def test_compare_store_with_itself_writes_a_clean_table(tmp_path, capsys):
    store = tmp_path / "A.zarr"
    synthetic_cube(1200, seed=2, noise=0.1, chunk=600).shapecube.to_store(store, progress=False,
                                                                          scheduler="synchronous")
    out = tmp_path / "D"
    rc = main(["compare", str(store), str(store), "--out", str(out), "--bootstrap", "2", "--precision-grid", "2", "2"])
    assert rc == 0, capsys.readouterr().err
    text = (out / "compare.md").read_text()
    for bad in ("dtype:", "Name:", "dtype: float64", "dtype: object"):
        assert bad not in text, f"pandas Series text {bad!r} in compare.md:\n{text}"
