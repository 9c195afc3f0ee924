"""The fit's prior, ``gmix.prior.Prior``: one definition for the numba kernels, numpy and the LM
(docs/decisions.md#priors)."""

import dataclasses
import math

import numpy as np
import pytest
from gmix_reference import model_image_reference  # tests/fit/
from hypothesis import given, settings
from hypothesis import strategies as st

from shapecube.fit.config import E_MAX_LM, LM_PENALTY
from shapecube.fit.gmix.likelihood import logpost_batch
from shapecube.fit.gmix.prior import F_MAX, PACKED, T_MAX, Prior, log_prior_nb
from shapecube.fit.gmix.stamps import StampSet
from shapecube.sim.survey import EUCLID, LSST

PRIORS = [Prior(3.2), Prior(0.7, e_max=0.9, T_max=50.0, F_max=1e3)]
EPS = np.finfo(float).eps


def special_points(prior):
    """Boundaries of the support (inclusive T, F bounds, open e disk), just inside / outside
    them, NaN and inf in every coordinate, huge centres."""
    tm, fm, em = prior.T_max, prior.F_max, prior.e_max
    base = np.array([0.1, -0.2, 0.3 * em, -0.2 * em, 0.5 * tm, 0.5 * fm])
    rows = [base]
    for k, vals in {
        2: [em, -em, em * (1 - EPS), np.nextafter(em, 0.0), em * (1 + EPS)],
        3: [em, -em, np.nextafter(-em, 0.0)],
        4: [0.0, -0.0, tm, np.nextafter(tm, np.inf), np.nextafter(0.0, -1.0), -5e-324, 5e-324],
        5: [0.0, -0.0, fm, np.nextafter(fm, np.inf), np.nextafter(0.0, -1.0), -5e-324],
        0: [1e150, 1e200, -1e308, 5e-324],
    }.items():
        for v in vals:
            r = base.copy()
            r[k] = v
            if k == 2:
                r[3] = 0.0
            if k == 3:
                r[2] = 0.0
            rows.append(r)
    for k in range(6):
        for v in (np.nan, np.inf, -np.inf):
            r = base.copy()
            r[k] = v
            rows.append(r)
    for e1, e2 in [(0.6, 0.8), (0.8, -0.6), (0.28, 0.96), (-0.96, 0.28), (math.sqrt(0.5),) * 2]:
        r = base.copy()
        r[2:4] = (e1 * em, e2 * em)
        rows.append(r)
    return np.array(rows)


def sweep(rng, prior, n=4000):
    """Random points inside and outside the support; a quarter within a few ulp of the
    |e| = e_max circle; some coordinates NaN or infinite."""
    tm, fm, em = prior.T_max, prior.F_max, prior.e_max
    p = np.column_stack([
        rng.normal(0, 2 * prior.sigma_c, n), rng.normal(0, 2 * prior.sigma_c, n),
        rng.uniform(-1.3 * em, 1.3 * em, n), rng.uniform(-1.3 * em, 1.3 * em, n),
        rng.uniform(-0.1 * tm, 1.1 * tm, n), rng.uniform(-0.1 * fm, 1.1 * fm, n),
    ])
    m = n // 4
    th = rng.uniform(0, 2 * np.pi, m)
    r = em * (1 + rng.integers(-4, 5, m) * EPS)
    p[:m, 2], p[:m, 3] = r * np.cos(th), r * np.sin(th)
    bad = rng.random(p.shape) < 0.01
    p[bad] = rng.choice([np.nan, np.inf, -np.inf], bad.sum())
    return p


def numba_rows(pars, prior):
    arr = prior.packed()
    return np.array([log_prior_nb(*row, arr) for row in pars])


@pytest.mark.parametrize("prior", PRIORS, ids=["default", "other"])
def test_numpy_equals_numba_exactly(prior):
    """``Prior.log_prior`` (arrays) equals the kernels' scalar ``log_prior_nb`` bit for bit,
    -inf included, inside, outside, on the boundaries and for NaN / inf."""
    pars = np.vstack([special_points(prior), sweep(np.random.default_rng(4), prior)])
    got = prior.log_prior(pars)
    ref = numba_rows(pars, prior)
    assert np.array_equal(got, ref)
    fin = np.isfinite(got)
    assert 0.2 < fin.mean() < 0.8
    assert not np.isnan(got).any()
    assert np.all(got[fin] <= 0.0)


finite_or_not = st.one_of(st.floats(-2.0, 2.0), st.floats(allow_nan=True, allow_infinity=True),
                          st.sampled_from([0.0, -0.0, 1.0, -1.0, T_MAX, F_MAX]))


@given(st.lists(finite_or_not, min_size=6, max_size=6))
@settings(max_examples=300, deadline=None)
def test_numpy_equals_numba_property(row):
    p = np.array(row)
    for prior in PRIORS:
        assert np.array_equal(prior.log_prior(p), [log_prior_nb(*p, prior.packed())])


def test_support_boundaries():
    pr = PRIORS[0]
    lp = pr.log_prior
    b = np.array([0.1, -0.2, 0.3, -0.2, 0.5, 2.0])

    def at(k, v):
        r = b.copy()
        if k in (2, 3):
            r[2:4] = 0.0
        r[k] = v
        return lp(r)[0]

    assert lp(b)[0] == pytest.approx(-0.5 * (0.1**2 + 0.2**2) / 3.2**2, rel=1e-15)
    for k, v in [(4, 0.0), (4, T_MAX), (5, 0.0), (5, F_MAX), (2, 1 - EPS)]:
        assert np.isfinite(at(k, v)), (k, v)
    for k, v in [(4, -5e-324), (4, np.nextafter(T_MAX, np.inf)), (5, -5e-324),
                 (5, np.nextafter(F_MAX, np.inf)), (2, 1.0), (2, -1.0), (3, 1.0), (0, np.inf)]:
        assert at(k, v) == -np.inf, (k, v)
    for k in range(6):
        assert at(k, np.nan) == -np.inf


@pytest.mark.parametrize("prior", PRIORS, ids=["default", "other"])
def test_kernel_uses_the_prior(prior):
    """``logpost_batch`` on stamps of zero weight (log-likelihood 0) returns the prior itself,
    bit for bit, including which points near the |e| = e_max circle are inside."""
    shape = (LSST.stamp_size,) * 2
    ss = StampSet([np.zeros(shape)], [np.zeros(shape)], [LSST.pixel_scale], [LSST.psf_sigma],
                  prior=prior)
    pars = np.vstack([special_points(prior), sweep(np.random.default_rng(9), prior, 2000)])
    out = np.empty(pars.shape[0])
    logpost_batch(pars, ss.data, ss.wts, ss.geoms, ss.pk, ss.fk, ss.prior_arr, 0.0, out)
    assert np.array_equal(out, prior.log_prior(pars))
    assert np.array_equal(ss.log_posterior(pars), out)
    assert np.array_equal(ss.log_prior(pars), out)


def test_plain_numpy_formula_agrees_to_rounding():
    """The documented formula in plain numpy agrees with the kernels' (fastmath, fused
    multiply-add) arithmetic to a few ulp, and on the support except within ~1 ulp of the
    |e| = e_max circle (gmix.prior docstring)."""
    pr = PRIORS[0]
    p = sweep(np.random.default_rng(5), pr, 20000)
    c1, c2, e1, e2, T, F = p.T
    with np.errstate(all="ignore"):
        esq = e1 * e1 + e2 * e2
        ok = (T >= 0) & (T <= T_MAX) & (F >= 0) & (F <= F_MAX) & (esq < 1.0)
        ok &= np.isfinite(c1) & np.isfinite(c2)
        ref = np.where(ok, -0.5 * (c1 * c1 + c2 * c2) / pr.sigma_c**2, -np.inf)
    got = pr.log_prior(p)
    far = ~(np.abs(esq - 1.0) < 1e-14)
    assert np.array_equal(np.isfinite(got[far]), np.isfinite(ref[far]))
    both = np.isfinite(got) & np.isfinite(ref)
    assert np.all(np.abs(got[both] - ref[both]) <= 4 * np.spacing(np.abs(ref[both])))


# --- the LM's view ---------------------------------------------------------------------------
lm_point = st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-3, 3), st.floats(-3, 3),
                     st.one_of(st.floats(-2e5, 2e5), st.floats(-1, 1)),
                     st.one_of(st.floats(-2e7, 2e7), st.floats(-10, 10)))


@given(lm_point)
@settings(max_examples=400, deadline=None)
def test_projection_lands_inside_and_is_identity_inside(p):
    p = np.array(p)
    for prior in PRIORS:
        e_lim = prior.e_max * E_MAX_LM
        q, de, dT, dF = prior.project(p, e_lim)
        assert np.isfinite(prior.log_prior(q)[0])
        assert q[0] == p[0] and q[1] == p[1]
        emod = math.hypot(p[2], p[3])
        assert de == pytest.approx(max(emod - e_lim, 0.0), abs=1e-15)
        assert dT == max(-p[4], p[4] - prior.T_max, 0.0)
        assert dF == max(-p[5], p[5] - prior.F_max, 0.0)
        if emod <= e_lim and 0 <= p[4] <= prior.T_max and 0 <= p[5] <= prior.F_max:
            assert np.array_equal(q, p) and de == dT == dF == 0.0
        q2, *d2 = prior.project(q, e_lim)
        assert np.allclose(q2, q, rtol=1e-15, atol=0) and max(d2) <= 1e-15
        out = np.empty(5)
        assert np.array_equal(prior.lm_residuals(p, e_lim, LM_PENALTY, out), q)
        assert np.array_equal(out, [q[0] / prior.sigma_c, q[1] / prior.sigma_c, LM_PENALTY * de,
                                    LM_PENALTY * dT, LM_PENALTY * dF])
        assert out[0] ** 2 + out[1] ** 2 == pytest.approx(-2 * prior.log_prior(q)[0], rel=1e-12, abs=1e-300)


def test_projection_limit_must_be_inside_the_disk():
    p = np.array([0.0, 0.0, 2.0, 0.0, 1.0, 1.0])
    for bad in (1.0, 1.5, 0.0, np.nan):
        with pytest.raises(ValueError):
            PRIORS[0].project(p, bad)
    assert PRIORS[0].centre_jacobian() == 1.0 / 3.2


# --- the object ------------------------------------------------------------------------------
def test_prior_object():
    pr = Prior(2.0, T_max=10.0)
    assert PACKED == ("sigma_c", "T_max", "F_max", "e_max")
    assert np.array_equal(pr.packed(), [2.0, 10.0, F_MAX, 1.0]) and pr.packed().dtype == np.float64
    assert pr == Prior(2, 1, 10, F_MAX) and isinstance(pr.sigma_c, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        pr.sigma_c = 1.0
    for kw in ({"sigma_c": 0.0}, {"sigma_c": -1.0}, {"sigma_c": np.nan}, {"sigma_c": 1e-200},
               {"sigma_c": 1.0, "e_max": 1.5}, {"sigma_c": 1.0, "T_max": np.inf},
               {"sigma_c": 1.0, "F_max": 0.0}, {"sigma_c": "1"}):
        with pytest.raises(ValueError):
            Prior(**kw)
    with pytest.raises(ValueError):
        pr.log_prior(np.zeros((3, 5)))
    assert pr.log_prior(np.zeros(6)).shape == (1,)


def test_centre_width_does_not_depend_on_stamp_order():
    """sigma_c = half the smallest angular side over all stamps: 3.2" for LSST, Euclid and the
    joint fit in either order, bit for bit the former 'half the first stamp's side'."""
    L = ((LSST.stamp_size,) * 2, LSST.pixel_scale)
    E = ((EUCLID.stamp_size,) * 2, EUCLID.pixel_scale)
    old = 0.5 * LSST.stamp_size * LSST.pixel_scale
    for stamps in ([L], [E], [L, E], [E, L]):
        pr = Prior.for_stamps([s for s, _ in stamps], [h for _, h in stamps])
        assert pr.sigma_c == old
        assert pr == Prior(old)
    a = Prior.for_stamps([(20, 30), (64, 64)], [0.2, 0.1])
    b = Prior.for_stamps([(64, 64), (20, 30)], [0.1, 0.2])
    assert a == b and a.sigma_c == pytest.approx(2.0)
    ims = [np.zeros(s) for s in ((20, 30), (64, 64))]
    ss1 = StampSet(ims, ims, [0.2, 0.1], [0.3, 0.1])
    ss2 = StampSet(ims[::-1], ims[::-1], [0.1, 0.2], [0.1, 0.3])
    assert ss1.prior == ss2.prior == a


def test_stampset_prior_arguments():
    im = [np.zeros((8, 8))]
    assert StampSet(im, im, [0.2], [0.3], sigma_c=1.5).prior == Prior(1.5)
    pr = Prior(0.5, e_max=0.8)
    ss = StampSet(im, im, [0.2], [0.3], prior=pr)
    assert ss.prior is pr and np.array_equal(ss.prior_arr, pr.packed())
    with pytest.raises(ValueError):
        StampSet(im, im, [0.2], [0.3], sigma_c=1.0, prior=pr)


# --- the log-posterior did not change ----------------------------------------------------------
def pinned_stampset(surveys):
    rng = np.random.default_rng(17)
    truth = np.array([0.02, -0.01, 0.3, -0.2, 0.3, 2.5])
    out = []
    for s in (LSST, EUCLID):
        n = s.stamp_size
        m = model_image_reference(truth, (n, n), s.pixel_scale, s.psf_sigma**2)
        sig = m.max() / 20
        d = m + rng.normal(0, sig, m.shape)
        w = np.full(m.shape, sig**-2)
        w[:3, :5] = 0.0
        out.append((s.name, d, w, s.pixel_scale, s.psf_sigma))
    out = [o for o in out if o[0] in surveys]
    return StampSet(*([o[k] for o in out] for k in range(1, 5)))


PINNED_PARS = np.array([
    [0.02, -0.01, 0.3, -0.2, 0.3, 2.5],
    [0.0, 0.0, 0.0, 0.0, 0.0, 2.5],
    [0.3, -0.4, 0.6, 0.5, 1.0, 1.0],
    [-1.0, 2.0, -0.1, 0.9, 0.05, 4.0],
    [0.0, 0.0, 0.2, 0.97, 0.5, 2.0],
    [0.0, 0.0, 0.3, -0.2, 1e5, 2.0],
    [0.0, 0.0, 0.3, -0.2, 0.3, 0.0],
    [0.0, 0.0, 0.3, -0.2, 0.3, 1e7],
    [0.0, 0.0, 0.6, 0.8, 0.3, 2.0],
    [0.0, 0.0, 0.3, -0.2, -1e-12, 2.0],
    [np.nan, 0.0, 0.3, -0.2, 0.3, 2.0],
])
#: StampSet.log_posterior(PINNED_PARS, tol) of the code before the prior and the kernels were
#: split out of gmix/kernels.py (commit 880e7c0). Compared to 1e-13: numba builds of the same
#: code (a fresh compile, a cache load) differ in the last bit or two.
PINNED = {
    (('lsst',), 0.0): [
        '-0x1.f690e5aaac84ap+8', '-0x1.d84316c7f548ep+10', '-0x1.398ca55ba7fa2p+11', '-0x1.05a46050da893p+14',
        '-0x1.10b5035ebbe66p+10', '-0x1.a575414d8dda1p+11', '-0x1.a579c601f5364p+11', '-0x1.4912bc068144dp+55',
        '-inf', '-inf', '-inf',
    ],
    (('lsst',), 0.001): [
        '-0x1.f690e5aaeb67ap+8', '-0x1.d84316c7f2efap+10', '-0x1.398ca55bbd721p+11', '-0x1.05a46050dbe52p+14',
        '-0x1.10b5035eccdbap+10', '-0x1.a575414d8dda1p+11', '-0x1.a579c601f5364p+11', '-0x1.4912bc068144dp+55',
        '-inf', '-inf', '-inf',
    ],
    (('euclid',), 0.0): [
        '-0x1.ff6e2ab8e7fb0p+10', '-0x1.0483e96ff106dp+12', '-0x1.0f78d10a778f0p+12', '-0x1.c08765ea951d4p+16',
        '-0x1.0693a35a66336p+13', '-0x1.0c32319a89ee9p+12', '-0x1.0c32f6f3c2bbcp+12', '-0x1.e98497f97b821p+54',
        '-inf', '-inf', '-inf',
    ],
    (('euclid',), 0.001): [
        '-0x1.ff6e2ab8ed704p+10', '-0x1.0483e96ff106dp+12', '-0x1.0f78d10a86eafp+12', '-0x1.c08765ea951e6p+16',
        '-0x1.0693a35a669a1p+13', '-0x1.0c32319a89ee9p+12', '-0x1.0c32f6f3c2bbcp+12', '-0x1.e98497f97b821p+54',
        '-inf', '-inf', '-inf',
    ],
    (('lsst', 'euclid'), 0.0): [
        '-0x1.3e8931de965aep+11', '-0x1.7a94af21ee590p+12', '-0x1.ac3ef1b84b8c2p+12', '-0x1.00f81fbf65dfcp+17',
        '-0x1.28aa43c63db02p+13', '-0x1.deecd24150dbap+12', '-0x1.deefd9f4bd56ep+12', '-0x1.1eea84019f82ep+56',
        '-inf', '-inf', '-inf',
    ],
    (('lsst', 'euclid'), 0.001): [
        '-0x1.3e8931de97dc4p+11', '-0x1.7a94af21edc2bp+12', '-0x1.ac3ef1b8504e4p+12', '-0x1.00f81fbf65e69p+17',
        '-0x1.28aa43c63e736p+13', '-0x1.deecd24150dbap+12', '-0x1.deefd9f4bd56ep+12', '-0x1.1eea84019f82ep+56',
        '-inf', '-inf', '-inf',
    ],
}


@pytest.mark.parametrize("key", list(PINNED), ids=lambda k: f"{'+'.join(k[0])}-tol{k[1]}")
def test_log_posterior_unchanged(key):
    surveys, tol = key
    ref = np.array([float.fromhex(v) for v in PINNED[key]])
    got = pinned_stampset(surveys).log_posterior(PINNED_PARS, tol)
    assert np.array_equal(np.isfinite(got), np.isfinite(ref)) and not np.isnan(got).any()
    fin = np.isfinite(ref)
    assert np.allclose(got[fin], ref[fin], rtol=1e-13, atol=0)


def test_stale_kernel_cache_is_dropped(tmp_path):
    # numba checks a cached kernel against its own file only; the guard drops every cached
    # kernel of the folder when any source of it changed
    from shapecube.fit.gmix._cache import drop_if_stale

    (tmp_path / "a.py").write_text("x = 1\n")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    assert drop_if_stale(tmp_path) is False  # nothing cached yet: the sources are recorded
    (cache / "a.f-1.py311.nbi").write_bytes(b"index")
    (cache / "a.f-1.py311.1.nbc").write_bytes(b"code")
    assert drop_if_stale(tmp_path) is False and len(list(cache.glob("*.nb?"))) == 2  # unchanged: kept
    (tmp_path / "b.py").write_text("y = 2\n")  # a callee's module changed
    assert drop_if_stale(tmp_path) is True and not list(cache.glob("*.nb?"))
    assert drop_if_stale(tmp_path) is False
