"""Property tests (hypothesis) of the binning and the weighted least-squares line, against
brute-force references."""

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shapecube.analysis.calibration_kernels import wls_line
from shapecube.analysis.grids import _bin_index, bin_grouper, cell_index

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@st.composite
def edges_and_values(draw, finite=finite):
    edges = np.unique(draw(arrays(np.float64, st.integers(2, 8), elements=finite)))
    if edges.size < 2:
        edges = np.array([0.0, 1.0])
    values = draw(arrays(np.float64, st.integers(0, 40), elements=st.one_of(finite, st.sampled_from(list(edges)),
                                                                           st.just(np.nan))))
    return edges, values


def _brute_bin(x, edges):
    out = []
    for v in x:
        k = -1
        for i in range(len(edges) - 1):
            last = i == len(edges) - 2
            if edges[i] <= v < edges[i + 1] or (last and v == edges[i + 1]):
                k = i
                break
        out.append(k)
    return np.array(out, dtype=int)


@given(edges_and_values())
@settings(max_examples=200, deadline=None)
def test_bin_index_matches_brute_force(ev):
    edges, x = ev
    np.testing.assert_array_equal(_bin_index(x, edges), _brute_bin(x, edges))


@given(edges_and_values(st.floats(-1e3, 1e3, allow_subnormal=False)))  # pandas' interval labels fail on subnormals
@settings(max_examples=200, deadline=None)
def test_bin_grouper_bins_as_bin_index(ev):
    """The xarray BinGrouper of calibrate and neff and the numpy _bin_index: one convention."""
    import xarray as xr

    edges, x = ev
    want = _bin_index(x, edges)
    assume((want >= 0).any())  # xarray refuses a numpy group with nothing in the bins
    codes = bin_grouper(edges).factorize(xr.DataArray(x, dims="g", name="x")).codes.values
    np.testing.assert_array_equal(codes, want)


@given(edges_and_values(), edges_and_values())
@settings(max_examples=100, deadline=None)
def test_cell_index_is_row_major_over_both_bins(a, b):
    (me, mag), (se, size) = a, b
    n = min(mag.size, size.size)
    mag, size = mag[:n], size[:n]
    im, js = _brute_bin(mag, me), _brute_bin(size, se)
    want = np.where((im >= 0) & (js >= 0), im * (len(se) - 1) + js, -1)
    np.testing.assert_array_equal(cell_index(mag, size, me, se), want)


@given(arrays(np.float64, st.integers(3, 30), elements=st.floats(-1, 1)),
       st.floats(-2, 2), st.floats(-1, 1), st.integers(0, 2**31 - 1))
@settings(max_examples=150, deadline=None)
def test_wls_line_matches_lstsq(x, slope, intercept, seed):
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(0.1, 2.0, x.size)
    y = slope * x + intercept + sigma * rng.normal(size=x.size)
    design = np.stack([x, np.ones_like(x)], axis=1)
    normal = design.T @ (design / sigma[:, None] ** 2)
    if np.linalg.cond(normal) > 1e8:
        return  # degenerate x: wls_line returns NaN or an ill-conditioned answer
    cov = np.linalg.inv(normal)
    ref = cov @ (design.T @ (y / sigma**2))
    s, i, vs, vi, c = wls_line(x, y, sigma)
    np.testing.assert_allclose([s, i], ref, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose([vs, vi, c], [cov[0, 0], cov[1, 1], cov[0, 1]], rtol=1e-6, atol=1e-10)


@given(arrays(np.float64, 12, elements=st.floats(-1, 1)), st.integers(0, 11))
@settings(max_examples=50, deadline=None)
def test_wls_line_ignores_bad_points(x, k):
    rng = np.random.default_rng(k)
    sigma = rng.uniform(0.5, 1.5, x.size)
    y = 0.3 * x + 0.1 + rng.normal(size=x.size) * sigma
    bad_sigma = sigma.copy()
    bad_sigma[k] = np.nan
    y_bad = y.copy()
    y_bad[(k + 1) % x.size] = np.inf
    keep = np.ones(x.size, bool)
    keep[[k, (k + 1) % x.size]] = False
    assume(np.ptp(x[keep]) > 1e-3)  # a well-posed line (degenerate x: both NaN or ill-conditioned)
    got = wls_line(x, y_bad, bad_sigma)
    want = wls_line(x[keep], y[keep], sigma[keep])
    # the same sums in another order: near-constant x (ptp 0.05 of 12 points, found by hypothesis)
    # conditions the normal equations to cond ~1e3, whose solve loses ~3 digits (measured 2.2e-12);
    # a bad point not skipped changes the line at O(1) or makes it NaN
    np.testing.assert_allclose(got, want, rtol=1e-9, equal_nan=True)
