"""The fitting engine: LM recovery, MCMC errors, joint fit, catalogue combination, flags, seeds."""

import json
import math

import numpy as np
import pytest

from shapecube.errors import ConfigError
from shapecube.fit.batch import fit_galaxies, fit_one
from shapecube.fit.catcomb import catcomb
from shapecube.fit.config import FLAG_BAD_INPUT, FLAG_LM_FAILED, FitConfig, decode_flags, make_stampset
from shapecube.fit.gmix.models import get_model
from shapecube.fit.gmix.stamps import model_image
from shapecube.fit.lm import lm_fit, log_posterior
from shapecube.schema import METHODS
from shapecube.schema import METHODS as PKG_METHODS
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
#: reduced sampler settings for tests
QUICK = FitConfig(nwalkers=20, nburn=60, nsteps=40, thin=4)


def noiseless(truth, surveys=("lsst", "euclid"), sn_pix=1e3):
    ims, wts = {}, {}
    for name in surveys:
        s = SURVEYS[name]
        m = model_image(truth, (s.stamp_size,) * 2, s.pixel_scale, s.psf_sigma)
        ims[name] = m
        wts[name] = np.full(m.shape, (sn_pix / m.max()) ** 2)
    return ims, wts


def noisy(truth, rng, sigma=None, surveys=("lsst", "euclid")):
    """Stamps with Gaussian noise; sigma: {survey: per-pixel noise}."""
    ims, wts = {}, {}
    for name in surveys:
        s = SURVEYS[name]
        m = model_image(truth, (s.stamp_size,) * 2, s.pixel_scale, s.psf_sigma)
        sig = sigma[name]
        ims[name] = m + rng.normal(0.0, sig, m.shape)
        wts[name] = np.full(m.shape, sig**-2)
    return ims, wts


def batch(truths, rng, sigma):
    ims = {"lsst": [], "euclid": []}
    wts = {"lsst": [], "euclid": []}
    for t in truths:
        i, w = noisy(t, rng, sigma)
        for k in ims:
            ims[k].append(i[k])
            wts[k].append(w[k])
    return {k: np.array(v) for k, v in ims.items()}, {k: np.array(v) for k, v in wts.items()}


SIGMA = {"lsst": 0.15, "euclid": 0.6}  # per-pixel noise: S/N ~ 30-50 for F ~ 2


def test_methods_order():
    assert METHODS == ("lsst", "euclid", "catcomb", "jointpix") == tuple(PKG_METHODS)


# --- config --------------------------------------------------------------------------------------
def test_fitconfig_defaults_and_roundtrip():
    c = FitConfig()
    assert (c.nwalkers, c.nburn, c.nsteps, c.thin, c.pixel_response, c.model, c.repeat) == (
        50, 300, 200, 10, False, "exp", 0)
    d = json.loads(json.dumps(c.to_dict()))
    assert FitConfig.from_dict(d) == c
    c2 = c.replace(nwalkers=20, repeat=3)
    assert c2.nwalkers == 20 and c2.repeat == 3 and c.nwalkers == 50


@pytest.mark.parametrize("field,value", [
    ("nwalkers", 11), ("nwalkers", 13), ("nwalkers", 20.5), ("nburn", -1), ("nsteps", 0),
    ("thin", 0), ("thin", 500), ("model", "dev"), ("repeat", -2), ("pixel_response", "yes"),
    ("lm_ftol", 0.0), ("min_acceptance", 1.5), ("stretch_a", 1.0), ("sampler", "zeus"),
])
def test_fitconfig_validation_names_field(field, value):
    with pytest.raises(ConfigError, match=field if field != "thin" or value == 0 else "thin"):
        FitConfig(**{field: value})


def test_fitconfig_unknown_fields():
    with pytest.raises(ConfigError, match="unknown"):
        FitConfig.from_dict({"nwalker": 3})
    with pytest.raises(ConfigError, match="unknown"):
        FitConfig().replace(bogus=1)


# --- LM -------------------------------------------------------------------------------------------
TRUTHS = [
    (0.0, 0.0, 0.0, 0.0, 0.3, 2.0),
    (0.037, -0.061, 0.3, -0.15, 0.5, 5.0),       # sub-pixel offsets
    (-0.09, 0.013, -0.5, 0.4, 0.08, 1.0),        # small, elliptical
    (0.011, 0.07, 0.05, 0.6, 2.5, 30.0),          # large
]


@pytest.mark.parametrize("surveys", [("lsst",), ("euclid",), ("lsst", "euclid")],
                         ids=["lsst", "euclid", "joint"])
@pytest.mark.parametrize("truth", TRUTHS)
def test_lm_recovers_noiseless(truth, surveys):
    truth = np.array(truth)
    ims, wts = noiseless(truth, surveys)
    # start e not exactly at the truth, to make the fit do work
    p, cov, flags = lm_fit(ims, wts, SURVEYS, truth[2:4] * 0.8 + 0.02, FitConfig())
    assert flags == 0, decode_flags(flags)
    assert np.allclose(p[2:4], truth[2:4], atol=1e-4, rtol=0)
    assert p[4] == pytest.approx(truth[4], rel=1e-3)
    assert p[5] == pytest.approx(truth[5], rel=1e-3)
    assert np.allclose(p[:2], truth[:2], atol=1e-4)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_lm_recovers_galsim_drawn_stamps():
    """Plumbing (orientation, centre, units) with stamps drawn by GalSim: the same Gaussian
    mixture, FFT-convolved, drawn without pixel and divided by the pixel area."""
    import galsim
    gsp = galsim.GSParams(kvalue_accuracy=1e-10, folding_threshold=1e-6, maxk_threshold=1e-10)
    truth = np.array([0.043, -0.021, 0.25, -0.3, 0.4, 3.0])
    p, f = get_model("exp")
    ims, wts = {}, {}
    for name, s in SURVEYS.items():
        comps = []
        for pk, fk in zip(p, f):
            T = truth[4] * fk
            g2 = truth[2] ** 2 + truth[3] ** 2
            sig = math.sqrt(0.5 * T * (1 - g2) / (1 + g2))
            comps.append(galsim.Gaussian(sigma=sig, flux=truth[5] * pk, gsparams=gsp)
                         .shear(g1=truth[2], g2=truth[3]).shift(truth[0], truth[1]))
        obj = galsim.Convolve(galsim.Add(comps), galsim.Gaussian(sigma=s.psf_sigma, gsparams=gsp))
        im = obj.drawImage(nx=s.stamp_size, ny=s.stamp_size, scale=s.pixel_scale,
                           method="no_pixel").array / s.pixel_area
        ims[name] = im
        wts[name] = np.full(im.shape, (1e3 / im.max()) ** 2)
    for subset in (["lsst"], ["euclid"], ["lsst", "euclid"]):
        par, cov, flags = lm_fit({k: ims[k] for k in subset}, {k: wts[k] for k in subset},
                                 SURVEYS, truth[2:4], FitConfig())
        assert flags == 0
        assert np.allclose(par[:4], truth[:4], atol=1e-4)
        assert par[4] == pytest.approx(truth[4], rel=1e-3)
        assert par[5] == pytest.approx(truth[5], rel=1e-3)


def test_lm_on_galsim_exponential():
    """A real GalSim Exponential (with pixel, as the simulations draw it) is fitted sensibly."""
    import galsim
    hlr, flux, g1, g2 = 0.5, 4.0, 0.2, 0.1
    ims, wts = {}, {}
    for name, s in SURVEYS.items():
        obj = galsim.Convolve(galsim.Exponential(half_light_radius=hlr, flux=flux).shear(g1=g1, g2=g2),
                              galsim.Gaussian(sigma=s.psf_sigma))
        im = obj.drawImage(nx=s.stamp_size, ny=s.stamp_size, scale=s.pixel_scale).array / s.pixel_area
        ims[name] = im
        wts[name] = np.full(im.shape, (100 / im.max()) ** 2)
    par, cov, flags = lm_fit(ims, wts, SURVEYS, (g1, g2), FitConfig(pixel_response=True))
    assert flags == 0
    assert np.allclose(par[2:4], (g1, g2), atol=0.01)
    assert np.allclose(par[:2], 0, atol=1e-3)
    assert par[5] == pytest.approx(flux, rel=0.03)
    assert par[4] == pytest.approx(2.09 * hlr**2 * (1 + g1**2 + g2**2) / (1 - g1**2 - g2**2), rel=0.1)


def test_joint_of_identical_stamps_equals_double_weight():
    rng = np.random.default_rng(11)
    truth = np.array([0.02, -0.01, 0.2, 0.3, 0.4, 2.0])
    ims, wts = noisy(truth, rng, SIGMA, surveys=("lsst",))
    surveys = {"a": LSST, "b": LSST, "lsst": LSST}
    two_i = {"a": ims["lsst"], "b": ims["lsst"]}
    two_w = {"a": wts["lsst"], "b": wts["lsst"]}
    dbl_w = {"lsst": 2 * wts["lsst"]}
    pars = truth + rng.normal(0, 0.02, (30, 6))
    lp2 = log_posterior(pars, two_i, two_w, surveys)
    lp1 = log_posterior(pars, ims, dbl_w, surveys)
    assert np.allclose(lp2, lp1, rtol=1e-12, atol=1e-9)
    p2, c2, f2 = lm_fit(two_i, two_w, surveys, truth[2:4])
    p1, c1, f1 = lm_fit(ims, dbl_w, surveys, truth[2:4])
    assert f1 == f2 == 0
    assert np.allclose(p1, p2, rtol=1e-6, atol=1e-8)
    scale = np.sqrt(np.outer(np.diag(c1), np.diag(c1)))
    assert np.all(np.abs(c1 - c2) <= 1e-4 * scale)


# --- MCMC -----------------------------------------------------------------------------------------
def test_fit_one_outputs_and_chain_in_prior():
    rng = np.random.default_rng(2)
    truth = np.array([0.0, 0.0, 0.5, 0.6, 0.05, 0.5])  # faint, small, very elliptical
    ims, wts = noisy(truth, rng, {"lsst": 0.1, "euclid": 0.5})
    for method, names in (("lsst", ["lsst"]), ("euclid", ["euclid"]), ("jointpix", ["lsst", "euclid"])):
        r = fit_one({k: ims[k] for k in names}, {k: wts[k] for k in names}, truth[2:4], 0, 1,
                    method, QUICK, SURVEYS, return_chain=True)
        ch = r["chain"]
        assert ch.shape == (QUICK.nsteps, QUICK.nwalkers, 6)
        assert np.all(np.hypot(ch[..., 2], ch[..., 3]) < 1)
        assert np.all(ch[..., 4] >= 0) and np.all(ch[..., 5] >= 0)
        assert np.isfinite(r["e"]).all() and r["e_err"] > 0
        assert 0 < r["acceptance"] < 1
        thinned = ch[:: QUICK.thin].reshape(-1, 6)
        assert r["e_err"] == pytest.approx(np.std(np.hypot(thinned[:, 2], thinned[:, 3])))
        assert np.allclose(r["e"], ch.reshape(-1, 6)[:, 2:4].mean(axis=0))
        assert r["s2n"] > 0


def _scatter_experiment(nreal, config, seed):
    truth = np.array([0.0, 0.0, 0.3, 0.0, 0.4, 2.0])
    sigma = {"lsst": 0.2}
    rng = np.random.default_rng(seed)
    es, errs = [], []
    for k in range(nreal):
        ims, wts = noisy(truth, rng, sigma, surveys=("lsst",))
        r = fit_one(ims, wts, truth[2:4], k, seed, "lsst", config, SURVEYS)
        assert r["fit_flags"] == 0
        es.append(r["e"])
        errs.append(r["e_err"])
    es = np.array(es)
    return np.std(np.hypot(es[:, 0], es[:, 1]), ddof=1), np.std(es[:, 0], ddof=1), np.mean(errs)


@pytest.mark.parametrize("sampler", ["emcee", "stretch", "stretch-da"])
def test_e_err_matches_noise_scatter_quick(sampler):
    """Delta_e vs the scatter of e over 80 noise realisations (reduced sampler). The sample std
    of 80 values has a relative error 1/sqrt(2*79) = 8%, the chain estimates of 20x20 thinned
    samples each ~ 16% (averaging over 80 makes it < 2%): a 25% tolerance is > 3 sigma."""
    cfg = FitConfig(nwalkers=20, nburn=100, nsteps=100, thin=5, sampler=sampler)
    scat_abs, scat_e1, mean_err = _scatter_experiment(80, cfg, 1234)
    assert 0.01 < mean_err < 0.1
    assert mean_err == pytest.approx(scat_abs, rel=0.25)
    assert mean_err == pytest.approx(scat_e1, rel=0.25)


@pytest.mark.slow
def test_e_err_matches_noise_scatter_paper_settings():
    """The same at the paper's settings over 300 realisations (std relative error 4%): 10%."""
    scat_abs, scat_e1, mean_err = _scatter_experiment(300, FitConfig(), 99)
    assert mean_err == pytest.approx(scat_abs, rel=0.10)


@pytest.mark.parametrize("sampler", ["stretch", "stretch-da"])
def test_stretch_sampler_matches_emcee(sampler):
    """Our numba stretch move, plain and with delayed acceptance, samples the same posterior as
    emcee (paper settings)."""
    rng = np.random.default_rng(21)
    truth = np.array([0.01, -0.02, 0.25, -0.15, 0.35, 2.0])
    ims, wts = noisy(truth, rng, {"lsst": 0.25}, surveys=("lsst",))
    r = {s: fit_one(ims, wts, truth[2:4], 3, 8, "lsst", FitConfig(sampler=s), SURVEYS,
                    return_chain=True) for s in ("emcee", sampler)}
    a, b = r["emcee"], r[sampler]
    assert a["fit_flags"] == b["fit_flags"] == 0
    assert np.all(np.abs(a["e"] - b["e"]) < 0.3 * a["e_err"])
    assert b["e_err"] == pytest.approx(a["e_err"], rel=0.2)
    assert b["T"] == pytest.approx(a["T"], abs=0.3 * a["T_err"])
    # delayed acceptance's rate counts moves accepted at both stages: ~0.48 against ~0.51
    assert b["acceptance"] == pytest.approx(a["acceptance"], abs=0.05 if sampler == "stretch" else 0.1)
    assert not np.array_equal(a["chain"], b["chain"])
    ch = b["chain"]
    assert np.all(np.hypot(ch[..., 2], ch[..., 3]) < 1)
    # reproducible
    b2 = fit_one(ims, wts, truth[2:4], 3, 8, "lsst", FitConfig(sampler=sampler), SURVEYS,
                 return_chain=True)
    assert np.array_equal(b2["chain"], ch)


# --- batch, catcomb, flags, seeds ---------------------------------------------------------------
@pytest.fixture(scope="module")
def small_batch():
    rng = np.random.default_rng(7)
    truths = [np.array([0.01, -0.02, 0.2, -0.1, 0.3, 2.0]),
              np.array([-0.03, 0.02, -0.3, 0.25, 0.6, 4.0]),
              np.array([0.0, 0.05, 0.1, 0.4, 0.15, 1.5])]
    ims, wts = batch(truths, rng, SIGMA)
    e0 = np.array([t[2:4] for t in truths])
    idx = np.array([10, 11, 12])
    res = fit_galaxies(ims, wts, e0, idx, 5, QUICK, return_chains=True)
    return ims, wts, e0, idx, res


def test_fit_galaxies_shapes_and_catcomb(small_batch):
    ims, wts, e0, idx, res = small_batch
    n = 3
    assert res["e"].shape == (n, 4, 2) and res["e_lm"].shape == (n, 4, 2)
    for k in ("e_err", "s2n", "T", "T_err", "F", "F_err", "acceptance"):
        assert res[k].shape == (n, 4) and res[k].dtype == np.float64
    assert res["fit_flags"].shape == (n, 4) and res["fit_flags"].dtype == np.int32
    assert set(res["chains"]) == {"lsst", "euclid", "jointpix"}
    assert res["chains"]["jointpix"].shape == (n, QUICK.nsteps, QUICK.nwalkers, 6)
    assert np.all(res["fit_flags"] == 0)
    L, E, C, J = (METHODS.index(m) for m in ("lsst", "euclid", "catcomb", "jointpix"))
    wl, we = res["e_err"][:, L] ** -2, res["e_err"][:, E] ** -2
    ecc = (wl[:, None] * res["e"][:, L] + we[:, None] * res["e"][:, E]) / (wl + we)[:, None]
    assert np.allclose(res["e"][:, C], ecc)
    assert np.allclose(res["e_err"][:, C], (wl + we) ** -0.5)
    assert np.allclose(res["s2n"][:, C], np.sqrt(res["s2n"][:, L] ** 2 + res["s2n"][:, E] ** 2))
    for k in ("T", "T_err", "F", "F_err", "acceptance"):
        assert np.all(np.isnan(res[k][:, C]))
    assert np.all(np.isnan(res["e_lm"][:, C]))
    assert np.all(np.isfinite(res["e"][:, [L, E, J]]))
    # the joint fit is at least as precise as either survey alone
    assert np.all(res["e_err"][:, J] < 1.2 * np.minimum(res["e_err"][:, L], res["e_err"][:, E]))


def test_catcomb_formula():
    e, err, s2n = catcomb([0.1, 0.2], 0.02, 30.0, [0.3, -0.1], 0.04, 40.0)
    wl, we = 0.02**-2, 0.04**-2
    assert np.allclose(e, (wl * np.array([0.1, 0.2]) + we * np.array([0.3, -0.1])) / (wl + we))
    assert err == pytest.approx((wl + we) ** -0.5)
    assert s2n == pytest.approx(50.0)


def test_batch_membership_and_seed_reproducible(small_batch):
    ims, wts, e0, idx, res = small_batch
    one = fit_galaxies({k: v[1:2] for k, v in ims.items()}, {k: v[1:2] for k, v in wts.items()},
                       e0[1:2], idx[1:2], 5, QUICK, return_chains=True)
    for k in ("e", "e_err", "e_lm", "s2n", "T", "F", "fit_flags"):
        assert np.array_equal(one[k][0], res[k][1], equal_nan=True), k
    assert np.array_equal(one["chains"]["jointpix"][0], res["chains"]["jointpix"][1])
    # another master seed or repeat: other walkers, other chain
    other = fit_galaxies({k: v[1:2] for k, v in ims.items()}, {k: v[1:2] for k, v in wts.items()},
                         e0[1:2], idx[1:2], 5, QUICK.replace(repeat=1), return_chains=True)
    assert not np.array_equal(other["chains"]["lsst"][0], res["chains"]["lsst"][1])
    assert np.array_equal(other["e_lm"][0], res["e_lm"][1], equal_nan=True)  # LM does not depend on the seed


def test_bad_inputs_flagged_batch_continues(small_batch):
    ims, wts, e0, idx, res = small_batch
    ims = {k: v.copy() for k, v in ims.items()}
    wts = {k: v.copy() for k, v in wts.items()}
    ims["lsst"][0, 3, 4] = np.nan          # galaxy 0: NaN pixel in LSST
    wts["euclid"][1][:] = 0.0              # galaxy 1: all-zero Euclid weights
    out = fit_galaxies(ims, wts, e0, idx, 5, QUICK)
    L, E, C, J = (METHODS.index(m) for m in ("lsst", "euclid", "catcomb", "jointpix"))
    f = out["fit_flags"]
    assert f[0, L] & FLAG_BAD_INPUT and f[0, J] & FLAG_BAD_INPUT and f[0, C] & FLAG_BAD_INPUT
    assert f[0, E] == 0 and np.array_equal(out["e"][0, E], res["e"][0, E])
    assert np.all(np.isnan(out["e"][0, [L, C, J]]))
    assert f[1, E] & FLAG_BAD_INPUT and f[1, J] & FLAG_BAD_INPUT and f[1, L] == 0
    assert np.array_equal(out["e"][2], res["e"][2])  # untouched galaxy unchanged


def test_wrong_shapes_raise_configerror(small_batch):
    ims, wts, e0, idx, res = small_batch
    with pytest.raises(ConfigError, match="lsst"):
        fit_galaxies({"lsst": ims["lsst"][:, :30, :30], "euclid": ims["euclid"]}, wts, e0, idx, 5, QUICK)
    with pytest.raises(ConfigError, match="weights"):
        fit_galaxies(ims, {"lsst": wts["lsst"], "euclid": wts["euclid"][:, :, :10]}, e0, idx, 5, QUICK)
    with pytest.raises(ConfigError, match="e_start"):
        fit_galaxies(ims, wts, e0[:2], idx, 5, QUICK)
    with pytest.raises(ConfigError, match="galaxy_index"):
        fit_galaxies(ims, wts, e0, idx.astype(float), 5, QUICK)
    with pytest.raises(ConfigError, match="euclid"):
        fit_galaxies({"lsst": ims["lsst"]}, {"lsst": wts["lsst"]}, e0, idx, 5, QUICK)


def test_failed_lm_is_flagged_and_mcmc_still_runs(monkeypatch):
    """LM failures (not converged; raising) are flagged, the MCMC runs from the start point,
    and the other fits and galaxies are unaffected."""
    import scipy.optimize

    rng = np.random.default_rng(4)
    truth = np.array([0.01, 0.0, 0.2, 0.1, 0.3, 2.0])
    ims, wts = batch([truth, truth], rng, SIGMA)
    real = scipy.optimize.least_squares
    calls = []

    def fake(*args, **kw):
        calls.append(1)
        if len(calls) == 1:  # galaxy 0, lsst: "max_nfev reached"
            res = real(*args, **{**kw, "max_nfev": 3})
            res.status = 0
            return res
        if len(calls) == 3:  # galaxy 0, jointpix: LM blows up
            raise RuntimeError("boom")
        return real(*args, **kw)

    monkeypatch.setattr(scipy.optimize, "least_squares", fake)
    cfg = QUICK.replace(nburn=300)  # from a small ball at the start point: longer burn-in
    out = fit_galaxies(ims, wts, np.array([truth[2:4]] * 2), np.array([0, 1]), 3, cfg)
    L, E, C, J = (METHODS.index(m) for m in ("lsst", "euclid", "catcomb", "jointpix"))
    f = out["fit_flags"]
    assert f[0, L] == FLAG_LM_FAILED and f[0, J] == FLAG_LM_FAILED and f[0, E] == 0
    assert f[0, C] == FLAG_LM_FAILED
    assert np.all(f[1] == 0)
    for j in (L, J):
        assert np.all(np.isnan(out["e_lm"][0, j]))
        assert np.all(np.isfinite(out["e"][0, j])) and out["e_err"][0, j] > 0
        assert np.all(np.abs(out["e"][0, j] - truth[2:4]) < 0.2)
        assert np.isfinite(out["s2n"][0, j])


def test_lm_fit_bad_input_and_log_posterior_api():
    truth = np.array([0.0, 0.0, 0.1, 0.1, 0.3, 2.0])
    ims, wts = noiseless(truth, ("lsst",))
    bad = {"lsst": ims["lsst"].copy()}
    bad["lsst"][0, 0] = np.inf
    p, c, f = lm_fit(bad, wts, SURVEYS, (0, 0))
    assert f == FLAG_BAD_INPUT and np.all(np.isnan(p))
    lp = log_posterior(np.array([truth, truth * 1.01]), ims, wts, SURVEYS)
    assert lp.shape == (2,) and lp[0] > lp[1]
    ss = make_stampset(ims, wts, SURVEYS, FitConfig())
    assert ss.prior.sigma_c == pytest.approx(0.5 * LSST.stamp_side)
