"""Store shapes as properties (review defect 9): for galaxy counts around the chunk size and
equal to other dimension sizes (component 2, method 4, LSST stamp 32, Euclid stamp 64), a
finished store verifies, a `run --verify` of it recomputes nothing, and `shapecube report`
gives its report (exit 0, with what the cube can support).

Real runs are the cheapest chains (12 walkers x (2 + 2) steps, chunk 4); a run of a few
galaxies costs ~2-5 s here, the 32-galaxy one ~15 s and the 64-galaxy one ~30 s (slow).
Synthetic stores (no fits) cover many more shapes through hypothesis."""

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from regress_stores import built_store, copy_store, run_args

import shapecube as sc
from shapecube.cli import main
from shapecube.testing import synthetic_cube

SHAPES = [  # (galaxies, chunk)
    (1, 4), (2, 4), (3, 4), (5, 4),  # 1, 2, chunk - 1, chunk + 1
    (2, 1),  # as many galaxies as components, one chunk each
    (4, 2),  # as many galaxies as methods
    pytest.param(32, 4, marks=pytest.mark.slow),  # the LSST stamp size (fast case: tests/store)
    pytest.param(64, 16, marks=pytest.mark.slow),  # the Euclid stamp size
]


@pytest.mark.parametrize(("n", "chunk"), SHAPES, ids=lambda v: str(v))
def test_run_then_verify(tmp_path_factory, tmp_path, capsys, n, chunk):
    store = built_store(tmp_path_factory, n, chunk)
    capsys.readouterr()
    rc = main(["status", str(store), "--verify"])
    out = capsys.readouterr().out
    assert rc == 0 and "damaged" not in out, out
    copy = copy_store(store, tmp_path / "copy.zarr")
    before = sc.open_cube(copy)["done_at"].values.copy()
    assert main([*run_args(n, chunk), "--store", str(copy), "--verify"]) == 0
    np.testing.assert_array_equal(sc.open_cube(copy)["done_at"].values, before,
                                  err_msg="run --verify recomputed chunks of a healthy store")


@pytest.mark.parametrize(("n", "chunk"), SHAPES, ids=lambda v: str(v))
def test_report_of_any_finished_store(tmp_path_factory, tmp_path, capsys, n, chunk):
    store = built_store(tmp_path_factory, n, chunk)
    capsys.readouterr()
    rc = main(["report", str(store), "--out", str(tmp_path / "rep"), "--bootstrap", "2"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err and "edges=" not in cap.out + cap.err, cap.err
    assert rc == 0, cap.err
    assert (tmp_path / "rep" / "report.md").is_file()


shapes = st.integers(1, 40).flatmap(lambda n: st.tuples(st.just(n), st.integers(1, n)))


@given(shape=shapes)
@example(shape=(2, 1))  # as many galaxies as components
@example(shape=(4, 3))  # as many galaxies as methods
@settings(max_examples=4, deadline=None, database=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_synthetic_store_of_any_shape_verifies(tmp_path_factory, capsys, shape):
    """Stores written from synthetic cubes (no fits, no stamps: ~3 s each here): every galaxy
    count and chunk verifies healthy."""
    n, chunk = shape
    path = tmp_path_factory.mktemp("syn") / "s.zarr"
    synthetic_cube(n, seed=n, noise=0.1, chunk=chunk).shapecube.to_store(path, progress=False,
                                                                         scheduler="synchronous")
    capsys.readouterr()
    rc = main(["status", str(path), "--verify"])
    out = capsys.readouterr().out
    assert rc == 0 and "damaged" not in out, f"{n} galaxies in chunks of {chunk}:\n{out}"
