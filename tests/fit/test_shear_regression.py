"""Shear-calibration regression in the style of metadetect's shear_meas_test: paired +/- shear
simulations of bright, well-resolved exponential (n = 1) galaxies, each pair sharing its
intrinsic shape and its noise realisation, and each shape also drawn rotated by 45 degrees
(which cancels the orientation-dependent part of the shear response). The exp model fitted to
them must recover the shear: |m| < max(1e-3, 3 sigma) and |c| < max(1e-4, 3 sigma), sigma
from a bootstrap over the pairs."""

import numpy as np

import shapecube as sc
from shapecube.fit.batch import fit_one
from shapecube.fit.config import FitConfig
from shapecube.sim.drawing import draw_stamp, galaxy_profile
from shapecube.sim.population import lens

SHEAR = 0.02
N_SETS = 30


def _pair_responses(config, n_sets=N_SETS, seed=3):
    survey = sc.LSST
    epfu = survey.electrons_per_flux_unit
    rng = np.random.default_rng(seed)
    m_terms, c_terms = {"e_lm": [], "e": []}, {"e_lm": [], "e": []}
    for k in range(n_sets):
        e_abs, theta = 0.2 * rng.random(), rng.uniform(0, np.pi)
        e0 = e_abs * np.array([np.cos(2 * theta), np.sin(2 * theta)])
        for rot, e_int in enumerate((e0, np.array([-e0[1], e0[0]]))):  # e and i*e (45 degrees)
            fits = {}
            for sign in (1, -1):
                e_lensed = lens(e_int[None], np.array([[sign * SHEAR, 0.0]]))[0]
                gal = galaxy_profile(0.6, 1.0, float(np.hypot(*e_int)), e_lensed, survey.electrons(21.0))
                noisy, _ = draw_stamp(survey, gal, seed=1000 + 2 * k + rot)  # same noise for +g and -g
                image = (noisy / epfu).astype(np.float32)
                weight = np.full(image.shape, epfu**2 / survey.sky_electrons, dtype=np.float32)
                fits[sign] = fit_one({"lsst": image}, {"lsst": weight}, e_lensed, 2 * k + rot, 5, "lsst", config,
                                     {"lsst": survey})
                assert fits[sign]["fit_flags"] == 0
            for name in m_terms:
                m_terms[name].append((fits[1][name][0] - fits[-1][name][0]) / (2 * SHEAR) - 1.0)
                c_terms[name].append((fits[1][name][1] + fits[-1][name][1]) / 2 - e_int[1])
    return {k: np.array(v) for k, v in m_terms.items()}, {k: np.array(v) for k, v in c_terms.items()}


def _bootstrap_mean(x, n=500, seed=0):
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n, x.size))].mean(axis=1)
    return x.mean(), means.std()


def test_exp_model_recovers_shear_of_exponential_galaxies():
    config = FitConfig(nwalkers=12, nburn=30, nsteps=30, pixel_response=True)
    m_terms, c_terms = _pair_responses(config)
    for name in ("e_lm", "e"):  # the LM point and the posterior mean
        m, m_err = _bootstrap_mean(m_terms[name])
        c, c_err = _bootstrap_mean(c_terms[name])
        assert m_err < 0.01 and c_err < 1e-3, (name, m_err, c_err)  # the test has power
        assert abs(m) < max(1e-3, 3 * m_err), (name, m, m_err)
        assert abs(c) < max(1e-4, 3 * c_err), (name, c, c_err)
