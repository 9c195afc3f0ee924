"""Cross-check of shapecube's Gaussian-mixture engine against ngmix (optional, slow).

ngmix is not installable from the registry here and is not vendored. To run these tests, get
its source (https://github.com/esheldon/ngmix; checked at commit
9f0237fa673dc1c5861a344af2912df22be62ddf) and point NGMIX_PATH at the directory containing the
``ngmix`` package:

    NGMIX_PATH=/tmp/ngmix-src pytest tests/test_ngmix_compare.py --run-slow

Without NGMIX_PATH the tests are skipped (they are not part of CI). The helpers (conventions,
Observation/prior construction) live in benchmarks/compare_ngmix.py, which documents them.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from shapecube.fit.config import FitConfig, make_stampset
from shapecube.fit.gmix.stamps import model_image
from shapecube.fit.lm import lm_fit, log_posterior, start_point
from shapecube.sim.survey import EUCLID, LSST

pytestmark = pytest.mark.slow

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
FITS = {"lsst": ("lsst",), "euclid": ("euclid",), "jointpix": ("lsst", "euclid")}


def _load_compare():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "compare_ngmix.py"
    spec = importlib.util.spec_from_file_location("compare_ngmix", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def cmp():
    if not os.environ.get("NGMIX_PATH"):
        pytest.skip("ngmix not available: set NGMIX_PATH to a checkout of github.com/esheldon/ngmix "
                    "(the directory containing ngmix/); it is not installable from the registry")
    mod = _load_compare()
    try:
        mod.ngmix = mod.import_ngmix(os.environ["NGMIX_PATH"])
    except Exception as exc:  # ImportError, or a broken checkout
        pytest.skip(f"ngmix not importable from NGMIX_PATH={os.environ['NGMIX_PATH']!r}: {exc!r}")
    return mod


TRUTHS = [
    np.array([0.013, -0.021, 0.25, -0.12, 0.30, 2.0]),   # resolved in both surveys
    np.array([-0.04, 0.02, -0.05, 0.45, 0.05, 0.6]),     # small, elliptical, faint
]


def _galaxy(truth, rng, snr=25.0):
    ims, noiseless, wts = {}, {}, {}
    for name, s in SURVEYS.items():
        m = model_image(truth, (s.stamp_size,) * 2, s.pixel_scale, s.psf_sigma)
        sig = m.max() / snr
        noiseless[name] = m
        ims[name] = m + rng.normal(0.0, sig, m.shape)
        wts[name] = np.full(m.shape, sig**-2)
    return ims, noiseless, wts


def _points(truth, rng, k):
    p = np.tile(truth, (k, 1))
    p[:, :2] += rng.normal(0, 0.1, (k, 2))
    r = np.sqrt(rng.uniform(0, 0.64, k))
    th = rng.uniform(0, 2 * np.pi, k)
    p[:, 2], p[:, 3] = r * np.cos(th), r * np.sin(th)
    p[:, 4] *= np.exp(rng.normal(0, 0.5, k))
    p[:, 5] *= np.exp(rng.normal(0, 0.3, k))
    return p


@pytest.mark.parametrize("fit", list(FITS))
def test_log_posterior_matches_ngmix(cmp, fit):
    """(b) same stamps, same points: conventions to float64 rounding with matched mixture
    coefficients; ngmix's own (more-digit) coefficients and its fit objective (fast exp,
    apodized at chi^2 20-25) differ at the 1e-7 / 1e-5 relative level."""
    ng = cmp.ngmix
    rng = np.random.default_rng(11)
    prior = cmp.ngmix_prior(ng)
    names = FITS[fit]
    for truth in TRUTHS:
        ims, _, wts = _galaxy(truth, rng)
        ims = {n: ims[n] for n in names}
        wts = {n: wts[n] for n in names}
        pts = _points(truth, rng, 6)
        lp = log_posterior(pts, ims, wts, SURVEYS)
        fm = cmp.ngmix_fitmodel(ng, cmp.ngmix_obslist(ng, ims, wts, names), truth, prior)
        for p, a in zip(pts, lp):
            ex_sc = cmp.ngmix_exact_logpost(ng, ims, wts, names, p, prior, coeffs="shapecube")
            ex_ng = cmp.ngmix_exact_logpost(ng, ims, wts, names, p, prior, coeffs="ngmix")
            fitobj = fm.calc_lnprob(cmp.sc_to_ng(p))
            assert abs(a - ex_sc) <= 1e-10 * abs(ex_sc) + 1e-8
            assert abs(a - ex_ng) <= 1e-6 * abs(ex_ng) + 1e-6
            assert abs(a - fitobj) <= 3e-5 * abs(fitobj) + 1e-3
        # outside the prior both are -inf
        bad = np.array([[0, 0, 0.8, 0.7, 0.3, 1.0], [0, 0, 0.1, 0.1, -0.1, 1.0], [0, 0, 0.1, 0.1, 0.3, -1.0]])
        assert np.all(np.isneginf(log_posterior(bad, ims, wts, SURVEYS)))
        assert all(np.isneginf(fm.calc_lnprob(cmp.sc_to_ng(b))) for b in bad)


@pytest.mark.parametrize("fit", list(FITS))
def test_lm_matches_ngmix_on_exact_model(cmp, fit):
    """(a) noiseless exact-model stamps, same start: LM optima agree to 1e-4 (absolute for the
    centre and e, relative for T and F)."""
    ng = cmp.ngmix
    rng = np.random.default_rng(12)
    prior = cmp.ngmix_prior(ng)
    names = FITS[fit]
    cfg = FitConfig()
    for truth in TRUTHS:
        _, noiseless, wts = _galaxy(truth, rng)
        ims = {n: noiseless[n] for n in names}
        wts = {n: wts[n] for n in names}
        e0 = truth[2:4] + 0.05
        guess = start_point(make_stampset(ims, wts, SURVEYS, cfg), e0)
        p_sc, _, fl_sc = lm_fit(ims, wts, SURVEYS, e_start=e0, config=cfg)
        p_ng, _, fl_ng, _ = cmp.ngmix_lm(ng, cmp.ngmix_obslist(ng, ims, wts, names), guess, prior)
        assert fl_sc == 0 and fl_ng == 0
        np.testing.assert_allclose(p_sc[:4], p_ng[:4], rtol=0, atol=1e-4)
        np.testing.assert_allclose(p_sc[4:], p_ng[4:], rtol=1e-4, atol=0)
        np.testing.assert_allclose(p_sc, truth, rtol=1e-6, atol=1e-6)
