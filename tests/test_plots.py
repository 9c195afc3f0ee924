"""The paper's six figures render from a small synthetic cube (shapecube.plots)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import pytest

import shapecube  # noqa: F401
from shapecube import plots, report
from shapecube.errors import ConfigError
from shapecube.testing import synthetic_cube

NOISE = {"lsst": 0.3, "euclid": 0.2, "catcomb": 0.15, "jointpix": 0.12}


@pytest.fixture(scope="module")
def prods():
    ds = synthetic_cube(16_000, seed=2, noise=NOISE, chunk=4000)
    return report.products(ds)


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
