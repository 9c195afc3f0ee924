"""The paper's six figures render from a small synthetic cube (shapecube.report.figures)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pytest

import shapecube  # noqa: F401
from shapecube.analysis import headline as analysis
from shapecube.errors import ConfigError
from shapecube.report import figures as plots
from shapecube.report import markdown as report
from shapecube.testing import synthetic_cube

NOISE = {"lsst": 0.3, "euclid": 0.2, "catcomb": 0.15, "jointpix": 0.12}


@pytest.fixture(scope="module")
def prods():
    ds = synthetic_cube(16_000, seed=2, noise=NOISE, chunk=4000)
    return analysis.products(ds)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_figure_renders_with_labels(prods, n):
    ds, cal, cal_acc, ne = prods
    fig = plots.figure(ds, n, cal=cal, cal_acc=cal_acc, ne=ne)
    axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    expected = {1: 1, 2: 4, 3: 3, 4: 3, 5: 4, 6: 2}[n]
    assert len(axes) == expected
    for ax in axes:
        assert ax.get_xlabel() and ax.get_ylabel()
    if n in (1, 2, 4):
        assert axes[0].get_yscale() == "log"
    if n == 5:
        assert axes[0].get_xscale() == "log"
    fig.canvas.draw()
    plt.close(fig)


def test_figure_computes_products_itself_and_accessor():
    ds = synthetic_cube(8000, seed=3, noise=NOISE)
    fig = ds.shapecube.plot.figure(5)  # computes the accuracy calibration itself
    assert fig.axes[0].get_ylabel() == "multiplicative bias m"
    plt.close(fig)
    with pytest.raises(ConfigError):
        plots.figure(ds, 7)


def test_figures_leave_pyplot_and_the_backend_alone(prods, tmp_path):
    """Notebook-friendly: figures are not registered with pyplot's figure manager, and writing
    a report does not switch the session's backend."""
    ds, cal, cal_acc, ne = prods
    before = plt.get_fignums()
    figs = [plots.figure(ds, n, cal=cal, cal_acc=cal_acc, ne=ne) for n in range(1, 7)]
    assert plt.get_fignums() == before and all(f.canvas is not None for f in figs)
    backend = matplotlib.get_backend()
    try:
        matplotlib.use("svg")
        report.write_report(ds, tmp_path / "rep", cal=cal, cal_acc=cal_acc, ne=ne)
        assert matplotlib.get_backend() == "svg"
        assert (tmp_path / "rep" / "fig5.png").stat().st_size > 10_000
    finally:
        matplotlib.use(backend)


def test_fig5_size_ticks_are_the_bin_midpoints():
    import numpy as np

    from shapecube.analysis.calibration import calibrate, with_delta_e

    ds = synthetic_cube(4000, seed=4, noise=NOISE)
    cal = calibrate(ds, edges=(np.array([20.0, 25.2]), np.array([0.05, 3.0])))
    acc = calibrate(with_delta_e(ds, cal), grid="accuracy", weights="robust",
                    edges=(np.array([20.0, 24.0, 25.2]), np.array([0.05, 0.4, 3.0])))
    fig = plots.figure(ds, 5, cal_acc=acc)
    fig.canvas.draw()
    ax = fig.axes[0]
    mids = acc["size_bin"].values
    np.testing.assert_allclose(ax.get_xticks(), mids)
    assert [t.get_text() for t in ax.get_xticklabels()] == [f"{v:.2g}" for v in mids]
    assert all(not t.get_text() for t in ax.xaxis.get_minorticklabels())
