"""Gelman-Rubin convergence statistic and driver (shapecube.analysis.convergence)."""

import numpy as np
import pytest

from shapecube.analysis import convergence as validate
from shapecube.errors import ConfigError


def test_statistic_one_distribution_is_one():
    rng = np.random.default_rng(0)
    chains = rng.normal(size=(32, 2000, 3))
    r = validate.gelman_rubin_statistic(chains)
    assert r.shape == (3,)
    assert np.all(np.abs(r - 1) < 0.01)


def test_statistic_shifted_chains_above_one():
    rng = np.random.default_rng(1)
    chains = rng.normal(size=(4, 1000, 2))
    chains[0] += 3.0  # one chain elsewhere
    r = validate.gelman_rubin_statistic(chains)
    assert np.all(r > 1.3)
    chains2 = rng.normal(size=(4, 1000)) + np.arange(4)[:, None] * 0.3
    assert validate.gelman_rubin_statistic(chains2) > 1.02


def test_statistic_formula_by_hand():
    x = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]])  # 2 chains of 3 samples
    m, n = 2, 3
    w = np.mean([np.var(c, ddof=1) for c in x])
    b_n = np.var(x.mean(1), ddof=1)
    expect = np.sqrt(((n - 1) / n * w + (1 + 1 / m) * b_n) / w)
    np.testing.assert_allclose(validate.gelman_rubin_statistic(x), expect)
    # axes can be placed anywhere
    np.testing.assert_allclose(validate.gelman_rubin_statistic(x.T, axis_chain=1, axis_sample=0), expect)
    with pytest.raises(ConfigError):
        validate.gelman_rubin_statistic(x[:1])


def test_driver_tiny():
    # hard dependencies: a failed import fails the test (no importorskip)
    from shapecube.fit.config import FitConfig
    from shapecube.sim.stamps import simulate

    cube = simulate(n_galaxies=3, seed=1, chunk=3)
    config = FitConfig(nwalkers=12, nburn=20, nsteps=20, thin=2)
    gr = validate.gelman_rubin(cube, galaxies=3, repeats=3, config=config)
    assert gr.R.dims == ("galaxy", "method") and gr.R.shape == (3, 3)
    assert list(gr.method.values) == ["lsst", "euclid", "jointpix"]
    assert gr.R_e.shape == (3, 3, 2)
    np.testing.assert_array_equal(gr.R, gr.R_e.max("component"))
    finite = np.isfinite(gr.R.values)
    assert finite.any() and np.all(gr.R.values[finite] >= 0.8)
    for v in ("R_mean", "R_median", "R_p95"):
        assert gr[v].dims == ("method",) and gr[v].attrs["units"] == "1"
