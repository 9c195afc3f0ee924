"""Side-by-side validation of shapecube's Gaussian-mixture engine against ngmix (not a test).

ngmix (https://github.com/esheldon/ngmix, E. Sheldon, GPL-3) is what Schuhmann, Heymans & Zuntz
(2019) used. It is not installable from the package registry here and is NOT vendored: get its
source yourself and point this script at it, e.g.

    git clone https://github.com/esheldon/ngmix /tmp/ngmix-src      # or any copy of the repo
    git -C /tmp/ngmix-src checkout 9f0237fa673dc1c5861a344af2912df22be62ddf   # the commit used
    NUMBA_NUM_THREADS=1 python benchmarks/compare_ngmix.py --ngmix-path /tmp/ngmix-src

(``--ngmix-path`` or the environment variable NGMIX_PATH: the directory that CONTAINS the
``ngmix`` package; it is pure Python + numba and needs only numpy, numba and scipy, which
shapecube's environment already has.) Only ``import ngmix`` from that path is done here.

What is compared (same stamps, same priors, same parameter points):

(b) log-posterior at random parameter points, on simulated (noisy) LSST, Euclid and joint
    stamps: shapecube's ``log_posterior`` vs
      - "ngmix exact": ngmix's convolved GMix rendered with ``make_image(fast_exp=False)``
        (numpy exp, no truncation), chi^2 and ngmix's prior ``get_lnprob_scalar`` -- this checks
        the conventions (centre order, g->moments, T, flux/pixel-area normalisation, PSF);
      - "ngmix fit": ngmix's own fit objective ``FitModel.calc_lnprob`` (what its LM and an
        MCMC use), which evaluates Gaussians with a fast approximate exp (``exp5_smooth``,
        relative error <= 2e-6) and apodizes each Gaussian to 0 between chi^2 = 20 and 25.
(a) LM on noiseless exact-model stamps (shapecube's exp mixture at a known point, with the
    simulated weights), from the same start (shapecube's ``start_point``), in both codes:
    shapecube ``lm_fit``; ngmix ``ngmix.fitting.Fitter('exp', prior).go(obs, guess)`` with
    ftol = xtol = 1e-10.
(c) MCMC at the paper's settings (50 walkers, 300 burn-in + 200 steps) on the simulated noisy
    stamps, R independent repeats per code: shapecube ``fit_one`` (repeat = 0..R-1); ngmix 2.x
    has no emcee fitter any more, so ``emcee.EnsembleSampler(50, 6, fitmodel.calc_lnprob)`` is
    driven here with walkers from Normal(ngmix LM point, ngmix LM covariance) (redrawn while
    outside the prior) -- the same recipe as shapecube. Posterior means/stds of e1, e2, T, F and
    Delta_e (std of |e| over the chain thinned by 10) are compared in units of the chain noise
    (the scatter over the R repeats, pooled over both codes).
(d) timings on one core (NUMBA_NUM_THREADS=1): us per log-posterior evaluation, LM and MCMC
    seconds per galaxy, for the three fits (LSST, Euclid, joint pixels).

Parameter mapping: shapecube (c1=x, c2=y, e1, e2, T, F) <-> ngmix (row=v=y, col=u=x, g1, g2, T,
flux) with ``DiagonalJacobian(row=(N-1)/2, col=(N-1)/2, scale=pixel_scale)``; ngmix's model
value at a pixel is flux x density x pixel area, so ngmix gets ``image * area`` and
``weight / area**2`` (identical chi^2, same F). PSF: ngmix GMixModel([0,0,0,0,2 sigma^2,1],
'gauss'). Priors: ngmix.joint_prior.PriorSimpleSep(CenPrior(0, 0, 3.2, 3.2),
ZDisk2D(1), FlatPrior(0, 1e5), FlatPrior(0, 1e7)).

(e) ``--timing``: only the whole-galaxy cost, the issue-12 measurement: per galaxy, ngmix's
    three fits (LM + emcee on ``calc_lnprob``), shapecube's with ``sampler="emcee"`` (once with
    stock emcee, once with ``LeanEnsembleSampler``, once in numba: same chains), with
    ``sampler="stretch"`` and with ``sampler="stretch-da"`` (delayed acceptance), interleaved in
    one process on one core, ``--repeats`` times; prints
    the CPU model, the per-galaxy CPU seconds, the ratios, and emcee's own Python per run
    (trivial log-prob) for stock emcee and shapecube's ``LeanEnsembleSampler``.

Options: --ngmix-path, --n (galaxies, default 8), --repeats (MCMC repeats, default 4),
--seed, --skip-mcmc, --quick (n=3, repeats=2), --timing.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/machine.py, also when imported by tests
from machine import cpu_model, timeit  # noqa: E402

from shapecube.fit.batch import fit_one
from shapecube.fit.config import FitConfig, make_stampset
from shapecube.fit.gmix.models import mixture_T_over_rhalf2
from shapecube.fit.gmix.prior import F_MAX, T_MAX
from shapecube.fit.gmix.stamps import model_image  # noqa: E402
from shapecube.fit.lm import lm_fit, log_posterior, start_point  # noqa: E402
from shapecube.sim.survey import EUCLID, LSST  # noqa: E402

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
FITS = {"lsst": ("lsst",), "euclid": ("euclid",), "jointpix": ("lsst", "euclid")}
SIGMA_C = 0.5 * LSST.stamp_side  # 3.2": the centre prior (docs/decisions.md#priors), same for both stamps
NGMIX_COMMIT_TESTED = "9f0237fa673dc1c5861a344af2912df22be62ddf"


# --- ngmix access ---------------------------------------------------------------------------------
def import_ngmix(path: str | None = None):
    """Import ngmix from ``path`` (the directory containing the ``ngmix`` package) or NGMIX_PATH.
    Raises ImportError with instructions when neither is usable."""
    path = path or os.environ.get("NGMIX_PATH")
    if not path:
        raise ImportError("ngmix is not installable here: clone https://github.com/esheldon/ngmix "
                          "and pass --ngmix-path DIR or set NGMIX_PATH=DIR (DIR contains ngmix/)")
    path = os.path.abspath(path)
    if not os.path.isdir(os.path.join(path, "ngmix")):
        raise ImportError(f"no ngmix/ package under {path!r}")
    if path not in sys.path:
        sys.path.insert(0, path)
    return importlib.import_module("ngmix")


def ngmix_commit(path: str | None) -> str:
    import subprocess

    path = path or os.environ.get("NGMIX_PATH", "")
    try:
        out = subprocess.run(["git", "-C", path, "rev-parse", "HEAD"], capture_output=True, text=True)
        if out.returncode == 0:
            return out.stdout.strip()
    except OSError:
        pass
    return f"unknown (not a git checkout; tested with {NGMIX_COMMIT_TESTED})"


def sc_to_ng(p):
    """shapecube (c1=x, c2=y, e1, e2, T, F) -> ngmix (row=y, col=x, g1, g2, T, flux); works on (..., 6)."""
    p = np.asarray(p, dtype=np.float64)
    return p[..., [1, 0, 2, 3, 4, 5]]


ng_to_sc = sc_to_ng  # the swap is its own inverse


def ngmix_obs(ngmix, image, weight, survey):
    """An ngmix Observation of one shapecube stamp (surface brightness, inverse variance)."""
    n = image.shape[0]
    h = survey.pixel_scale
    area = h * h
    jac = ngmix.DiagonalJacobian(row=0.5 * (n - 1), col=0.5 * (n - 1), scale=h)
    psf_gm = ngmix.GMixModel([0.0, 0.0, 0.0, 0.0, survey.psf_T, 1.0], "gauss")
    psf_im = psf_gm.make_image((n, n), jacobian=jac)
    psf_obs = ngmix.Observation(psf_im, jacobian=jac, gmix=psf_gm)
    return ngmix.Observation(np.asarray(image, np.float64) * area,
                             weight=np.asarray(weight, np.float64) / area**2,
                             jacobian=jac, psf=psf_obs)


def ngmix_obslist(ngmix, images, weights, names):
    obs = [ngmix_obs(ngmix, images[n], weights[n], SURVEYS[n]) for n in names]
    if len(obs) == 1:
        return obs[0]
    ol = ngmix.ObsList()
    for o in obs:
        ol.append(o)
    return ol


def ngmix_prior(ngmix, seed=0):
    rng = np.random.RandomState(seed)
    P = ngmix.priors
    return ngmix.joint_prior.PriorSimpleSep(
        cen_prior=P.CenPrior(0.0, 0.0, SIGMA_C, SIGMA_C, rng=rng),
        g_prior=P.ZDisk2D(1.0, rng=rng),
        T_prior=P.FlatPrior(0.0, T_MAX, rng=rng),
        F_prior=P.FlatPrior(0.0, F_MAX, rng=rng),
    )


def ngmix_fitmodel(ngmix, obs, guess_sc, prior):
    from ngmix.fitting.results import FitModel

    return FitModel(obs=obs, model="exp", guess=sc_to_ng(guess_sc), prior=prior)


def ngmix_exp(ngmix, pn, coeffs="ngmix"):
    """The "exp" model at ngmix parameters pn as an ngmix GMix: ngmix's own GMixModel
    (coeffs="ngmix") or one 'gauss' GMixModel per component with shapecube's coefficients."""
    if coeffs == "ngmix":
        return ngmix.GMixModel(pn, "exp")
    from shapecube.fit.gmix.models import get_model

    pk, fk = get_model("exp")
    return ngmix.gmix.gmix_concat([ngmix.GMixModel([pn[0], pn[1], pn[2], pn[3], pn[4] * f, pn[5] * q], "gauss")
                                   for q, f in zip(pk, fk)])


def ngmix_exact_logpost(ngmix, images, weights, names, p_sc, prior, coeffs="ngmix"):
    """ngmix's model rendered with numpy exp (``make_image(fast_exp=False)``: no fast exp, no
    apodization): -0.5 chi^2 + ngmix's ln prior. coeffs="ngmix": ngmix's own "exp" GMixModel;
    coeffs="shapecube": the same ngmix machinery (GMixModel 'gauss' per component, g -> moments,
    convolve, render) but with shapecube's renormalised 6-digit Hogg & Lang coefficients."""
    pn = sc_to_ng(p_sc)
    try:
        lp = prior.get_lnprob_scalar(pn)
    except ngmix.GMixRangeError:
        return -np.inf
    gm0 = ngmix_exp(ngmix, pn, coeffs)
    chi2 = 0.0
    for n in names:
        s = SURVEYS[n]
        obs = ngmix_obs(ngmix, images[n], weights[n], s)
        gm = gm0.convolve(obs.psf.gmix)
        m = gm.make_image(obs.image.shape, jacobian=obs.jacobian, fast_exp=False)
        chi2 += float(np.sum(obs.weight * (obs.image - m) ** 2))
    return lp - 0.5 * chi2


# --- data -----------------------------------------------------------------------------------------
def choose_galaxies(n, seed, pool=256, config=None):
    """n simulated galaxies spread in magnitude (quantiles of a pool of ``pool``), drawn with the
    ``SimConfig`` ``config`` (default: the paper's surveys)."""
    import shapecube as sc

    cube = sc.simulate(pool, seed=seed, chunk=1, config=config)
    mag = cube["mag"].values
    order = np.argsort(mag)
    idx = np.sort(order[np.linspace(0, pool - 1, n).round().astype(int)])
    sub = cube.isel(galaxy=idx).compute()
    gals = []
    for k in range(n):
        g = {v: sub[v].values[k] for v in ("mag", "size", "sersic_n", "flux")}
        g["e_lensed"] = sub["e_lensed"].values[k].astype(np.float64)
        g["e_true"] = sub["e_true"].values[k].astype(np.float64)
        g["index"] = int(idx[k])
        g["images"] = {s: sub[f"image_{s}"].values[k].astype(np.float64) for s in SURVEYS}
        g["weights"] = {s: sub[f"weight_{s}"].values[k].astype(np.float64) for s in SURVEYS}
        gals.append(g)
    return gals


def exact_truth(g):
    """A parameter point for the exact-model stamps: small centre offset, e_lensed, the exp
    mixture's T for the circularised half-light radius, the true flux."""
    eabs = float(np.hypot(*g["e_true"]))
    q = (1 - eabs) / (1 + eabs)
    rh = float(g["size"]) * np.sqrt(q)
    T = mixture_T_over_rhalf2("exp") * rh * rh
    return np.array([0.013, -0.021, g["e_lensed"][0], g["e_lensed"][1], T, float(g["flux"])])


def exact_images(p):
    return {s: model_image(p, (sv.stamp_size,) * 2, sv.pixel_scale, sv.psf_sigma) for s, sv in SURVEYS.items()}


# --- (b) likelihood -------------------------------------------------------------------------------
def random_points(g, rng, k):
    t = exact_truth(g)
    pts = np.empty((k, 6))
    pts[:, 0:2] = rng.normal(0, 0.1, (k, 2))
    r = np.sqrt(rng.uniform(0, 0.8**2, k))
    th = rng.uniform(0, 2 * np.pi, k)
    pts[:, 2] = r * np.cos(th)
    pts[:, 3] = r * np.sin(th)
    pts[:, 4] = t[4] * np.exp(rng.normal(0, 0.5, k))
    pts[:, 5] = t[5] * np.exp(rng.normal(0, 0.3, k))
    return pts


def check_loglike(ngmix, gals, cfg, npts=10, seed=3):
    """Per fit: max |d lnP| and max relative |d lnP| of shapecube vs (1) ngmix exact render with
    shapecube's coefficients, (2) with ngmix's coefficients, (3) ngmix's fit objective, at random
    points; and (4) the spread (std) of shapecube - ngmix-fit-objective over points drawn from
    shapecube's LM posterior approximation Normal(LM point, LM cov) -- a constant offset does not
    change a posterior, the spread is what could."""
    rng = np.random.default_rng(seed)
    prior = ngmix_prior(ngmix)
    rows = []
    for fit, names in FITS.items():
        acc = {k: [] for k in ("sc", "ng", "fit", "rsc", "rng", "rfit")}
        bulk_sd, bulk_max = [], []
        for g in gals:
            ims = {n: g["images"][n] for n in names}
            wts = {n: g["weights"][n] for n in names}
            pts = random_points(g, rng, npts)
            lp_sc = log_posterior(pts, ims, wts, SURVEYS)
            obs = ngmix_obslist(ngmix, ims, wts, names)
            fm = ngmix_fitmodel(ngmix, obs, pts[0], prior)
            for p, a in zip(pts, lp_sc):
                for key, ref in (("sc", ngmix_exact_logpost(ngmix, ims, wts, names, p, prior, "shapecube")),
                                 ("ng", ngmix_exact_logpost(ngmix, ims, wts, names, p, prior, "ngmix")),
                                 ("fit", fm.calc_lnprob(sc_to_ng(p)))):
                    acc[key].append(abs(a - ref))
                    acc["r" + key].append(abs(a - ref) / abs(ref))
            # posterior bulk
            pl, cov, fl = lm_fit(ims, wts, SURVEYS, e_start=g["e_lensed"], config=cfg)
            if fl == 0:
                bp = pl + rng.standard_normal((200, 6)) @ np.linalg.cholesky(cov).T
                bp = bp[np.hypot(bp[:, 2], bp[:, 3]) < 1]
                d = log_posterior(bp, ims, wts, SURVEYS) - np.array([fm.calc_lnprob(sc_to_ng(x)) for x in bp])
                d = d[np.isfinite(d)]
                bulk_sd.append(d.std())
                bulk_max.append(np.max(np.abs(d - np.median(d))))
        rows.append((fit, len(acc["sc"]), max(acc["sc"]), max(acc["rsc"]), max(acc["ng"]), max(acc["rng"]),
                     max(acc["fit"]), max(acc["rfit"]), max(bulk_sd), max(bulk_max)))
    return rows


# --- (a) LM on exact-model stamps ----------------------------------------------------------------
def ngmix_lm(ngmix, obs, guess_sc, prior, ftol=1e-10, xtol=1e-10, maxfev=4000):
    fitter = ngmix.fitting.Fitter("exp", prior=prior, fit_pars={"maxfev": maxfev, "ftol": ftol, "xtol": xtol})
    res = fitter.go(obs, sc_to_ng(guess_sc))
    pars = ng_to_sc(res["pars"])
    cov = np.asarray(res["pars_cov"])[np.ix_([1, 0, 2, 3, 4, 5], [1, 0, 2, 3, 4, 5])]
    return pars, cov, int(res["flags"]), res


def check_lm(ngmix, gals, cfg):
    prior = ngmix_prior(ngmix)
    out = {}
    for fit, names in FITS.items():
        recs = []
        for gi, g in enumerate([gals[0]] + list(gals)):  # the first pass is a JIT warm-up
            t = exact_truth(g)
            allim = exact_images(t)
            ims = {n: allim[n] for n in names}
            wts = {n: g["weights"][n] for n in names}
            ss = make_stampset(ims, wts, SURVEYS, cfg)
            e0 = g["e_lensed"]
            guess = start_point(ss, e0)
            t0 = time.process_time()
            p_sc, cov_sc, fl_sc = lm_fit(ims, wts, SURVEYS, e_start=e0, config=cfg)
            t_sc = time.process_time() - t0
            obs = ngmix_obslist(ngmix, ims, wts, names)
            t0 = time.process_time()
            p_ng, cov_ng, fl_ng, _ = ngmix_lm(ngmix, obs, guess, prior)
            t_ng = time.process_time() - t0
            # the same fit with ngmix's exact-exp objective is not available; also record where
            # each code's own objective puts the optimum relative to the truth
            if gi == 0:
                continue
            recs.append(dict(truth=t, sc=p_sc, ng=p_ng, fl_sc=fl_sc, fl_ng=fl_ng, t_sc=t_sc, t_ng=t_ng,
                             err_sc=np.sqrt(np.diag(cov_sc)), err_ng=np.sqrt(np.abs(np.diag(cov_ng)))))
        out[fit] = recs
    return out


def check_lm_noisy(ngmix, gals, cfg):
    """LM on the simulated noisy stamps from the same start: per fit, max over galaxies of
    max_k |p_sc - p_ng|_k / err_sc,k and of max_k |err_ng,k / err_sc,k - 1|, with err_ng from
    ngmix's UNSCALED covariance pars_cov0 (its pars_cov is multiplied by chi^2/dof)."""
    prior = ngmix_prior(ngmix)
    rows = []
    for fit, names in FITS.items():
        dp, de, nfl = [], [], 0
        for g in gals:
            ims = {n: g["images"][n] for n in names}
            wts = {n: g["weights"][n] for n in names}
            guess = start_point(make_stampset(ims, wts, SURVEYS, cfg), g["e_lensed"])
            p_sc, cov_sc, fl_sc = lm_fit(ims, wts, SURVEYS, e_start=g["e_lensed"], config=cfg)
            p_ng, _, fl_ng, res = ngmix_lm(ngmix, ngmix_obslist(ngmix, ims, wts, names), guess, prior)
            if fl_sc or fl_ng:
                nfl += 1
                continue
            err_sc = np.sqrt(np.diag(cov_sc))
            idx = [1, 0, 2, 3, 4, 5]
            err_ng = np.sqrt(np.diag(np.asarray(res["pars_cov0"])[np.ix_(idx, idx)]))
            dp.append(np.max(np.abs(p_sc - p_ng) / err_sc))
            de.append(np.max(np.abs(err_ng / err_sc - 1)))
        rows.append((fit, nfl, max(dp), max(de)))
    return rows


# --- (c) MCMC -------------------------------------------------------------------------------------
def chain_stats(chain, thin):
    """Posterior summaries as fit_one computes them, from (nsteps, nwalkers, 6) in shapecube order."""
    flat = chain.reshape(-1, 6)
    th = chain[::thin].reshape(-1, 6)
    return dict(e1=flat[:, 2].mean(), e2=flat[:, 3].mean(), T=flat[:, 4].mean(), F=flat[:, 5].mean(),
                sd_e1=flat[:, 2].std(), sd_e2=flat[:, 3].std(), sd_T=flat[:, 4].std(), sd_F=flat[:, 5].std(),
                de=np.std(np.hypot(th[:, 2], th[:, 3])))


def ngmix_mcmc(ngmix, obs, guess_sc, prior, cfg, seed):
    """ngmix LM (its default tolerances) then emcee driven with ngmix's calc_lnprob."""
    import emcee

    t0 = time.process_time()
    p, cov, flags, _ = ngmix_lm(ngmix, obs, guess_sc, prior, ftol=1e-5, xtol=1e-5)
    t_lm = time.process_time() - t0
    fm = ngmix_fitmodel(ngmix, obs, p, prior)

    def lnp(x):
        return fm.calc_lnprob(sc_to_ng(x))

    rng = np.random.default_rng(seed)
    t0 = time.process_time()
    try:
        L = np.linalg.cholesky(cov) if flags == 0 else None
    except np.linalg.LinAlgError:
        L = None
    if L is None:
        L = np.diag(np.abs(p) * 1e-3 + 1e-4)
    p0 = p + rng.standard_normal((cfg.nwalkers, 6)) @ L.T
    for _ in range(100):
        bad = ~np.isfinite([lnp(x) for x in p0])
        if not bad.any():
            break
        p0[bad] = p + rng.standard_normal((int(bad.sum()), 6)) @ L.T
    sampler = emcee.EnsembleSampler(cfg.nwalkers, 6, lnp)
    sampler.random_state = np.random.RandomState(int(rng.integers(2**31))).get_state()
    state = sampler.run_mcmc(p0, cfg.nburn, store=False, skip_initial_state_check=True)
    sampler.reset()
    sampler.run_mcmc(state, cfg.nsteps, store=True, skip_initial_state_check=True)
    t_mc = time.process_time() - t0
    return sampler.get_chain(), float(sampler.acceptance_fraction.mean()), t_lm, t_mc, flags


QUANT = ("e1", "e2", "T", "F", "sd_e1", "sd_e2", "de")


def check_mcmc(ngmix, gals, cfg, repeats, seed):
    prior = ngmix_prior(ngmix)
    res = {}
    for fit, names in FITS.items():
        per_gal = []
        for gi, g in enumerate(gals):
            ims = {n: g["images"][n] for n in names}
            wts = {n: g["weights"][n] for n in names}
            ss = make_stampset(ims, wts, SURVEYS, cfg)
            guess = start_point(ss, g["e_lensed"])
            obs = ngmix_obslist(ngmix, ims, wts, names)
            sc_runs, ng_runs, tim = [], [], dict(sc_lm=[], sc_mc=[], ng_lm=[], ng_mc=[], acc_sc=[], acc_ng=[])
            for r in range(repeats):
                t0 = time.process_time()
                lm_fit(ims, wts, SURVEYS, e_start=g["e_lensed"], config=cfg)
                tim["sc_lm"].append(time.process_time() - t0)
                t0 = time.process_time()
                out = fit_one(ims, wts, g["e_lensed"], g["index"], seed, fit, cfg.replace(repeat=r), SURVEYS,
                              return_chain=True)
                tim["sc_mc"].append(time.process_time() - t0 - tim["sc_lm"][-1])
                sc_runs.append(chain_stats(out["chain"], cfg.thin))
                tim["acc_sc"].append(out["acceptance"])
                chain, acc, t_lm, t_mc, _ = ngmix_mcmc(ngmix, obs, guess, prior, cfg,
                                                        seed=[seed, g["index"], r, len(names)])
                ng_runs.append(chain_stats(chain, cfg.thin))
                tim["ng_lm"].append(t_lm)
                tim["ng_mc"].append(t_mc)
                tim["acc_ng"].append(acc)
            per_gal.append(dict(sc=sc_runs, ng=ng_runs, tim=tim, mag=g["mag"]))
            print(f"  mcmc {fit} galaxy {gi} done", file=sys.stderr, flush=True)
        res[fit] = per_gal
    return res


def mcmc_z(per_gal, q):
    """z = (mean_sc - mean_ng) / (pooled run-to-run std * sqrt(2/R)) for quantity q, per galaxy."""
    zs, rel = [], []
    for pg in per_gal:
        a = np.array([r[q] for r in pg["sc"]])
        b = np.array([r[q] for r in pg["ng"]])
        R = len(a)
        s = np.sqrt(0.5 * (a.var(ddof=1) + b.var(ddof=1)))
        zs.append((a.mean() - b.mean()) / (s * np.sqrt(2.0 / R)))
        rel.append(s)
    return np.array(zs), np.array(rel)


# --- (d) timing -----------------------------------------------------------------------------------
def time_loglike(ngmix, g, cfg):
    prior = ngmix_prior(ngmix)
    rng = np.random.default_rng(5)
    rows = []
    for fit, names in FITS.items():
        ims = {n: g["images"][n] for n in names}
        wts = {n: g["weights"][n] for n in names}
        ss = make_stampset(ims, wts, SURVEYS, cfg)
        pts = random_points(g, rng, 50)
        pts[:, 4] = exact_truth(g)[4]
        one = pts[:1].copy()
        ss.log_posterior(pts)
        t1 = timeit(lambda: ss.log_posterior(one), 300)
        t50 = timeit(lambda: ss.log_posterior(pts), 20) / 50
        obs = ngmix_obslist(ngmix, ims, wts, names)
        fm = ngmix_fitmodel(ngmix, obs, pts[0], prior)
        pn = sc_to_ng(pts)
        fm.calc_lnprob(pn[0])
        tn = timeit(lambda: [fm.calc_lnprob(x) for x in pn], 4) / 50
        rows.append((fit, t1 * 1e6, t50 * 1e6, tn * 1e6))
    return rows


# --- (e) timing mode: whole galaxies, same run -----------------------------------------------------
def emcee_overhead(cfg, lean):
    """CPU seconds of one emcee run at ``cfg``'s settings with a trivial vectorised log-prob:
    stock ``emcee.EnsembleSampler`` (lean=False) or shapecube's ``LeanEnsembleSampler``."""
    from emcee_engines import run_emcee  # benchmarks/

    def lp(x):
        return -0.5 * np.einsum("ij,ij->i", x, x)

    p0 = np.random.default_rng(0).standard_normal((cfg.nwalkers, 6))
    seed = np.arange(8, dtype=np.uint32)
    t0 = time.process_time()
    run_emcee(lp, p0, cfg.nburn, cfg.nsteps, cfg.stretch_a, seed, lean=lean)
    return time.process_time() - t0


def ngmix_galaxy(ngmix, g, cfg, prior, seed):
    """CPU seconds of ngmix's three fits (LM + emcee on ``calc_lnprob``) of one galaxy."""
    t0 = time.process_time()
    for names in FITS.values():
        ims = {n: g["images"][n] for n in names}
        wts = {n: g["weights"][n] for n in names}
        guess = start_point(make_stampset(ims, wts, SURVEYS, cfg), g["e_lensed"])
        ngmix_mcmc(ngmix, ngmix_obslist(ngmix, ims, wts, names), guess, prior, cfg,
                   seed=[seed, g["index"], len(names)])
    return time.process_time() - t0


def shapecube_galaxy(g, cfg, seed, engine="numba"):
    """CPU seconds of shapecube's three fits (``fit_one``: LM + MCMC) of one galaxy; with
    ``sampler="emcee"``, ``engine`` picks how emcee runs (``benchmarks/emcee_engines.py``:
    "numba", the default, "lean" ``LeanEnsembleSampler`` or "stock" ``emcee.EnsembleSampler``;
    the same chains, bit for bit: the before/after of each step in one run)."""
    from emcee_engines import emcee_engine  # benchmarks/

    with emcee_engine(engine):
        t0 = time.process_time()
        for fit, names in FITS.items():
            fit_one({n: g["images"][n] for n in names}, {n: g["weights"][n] for n in names},
                    g["e_lensed"], g["index"], seed, fit, cfg, SURVEYS)
        return time.process_time() - t0


def timing_mode(ngmix, gals, cfg, repeats, seed):
    """Per galaxy, interleaved in one process: ngmix, shapecube (emcee: stock emcee sampler, the
    lean one, the numba one), shapecube (stretch, stretch-da),
    ``repeats`` times (the first galaxy is fitted once before, at reduced settings, to load
    both codes' numba kernels). Returns {code: (n_gal, repeats) CPU seconds} and the emcee
    overheads {stock, lean: list of seconds}, and the load average at the start."""
    load0 = os.getloadavg()[0]
    prior = ngmix_prior(ngmix)
    warm = cfg.replace(nwalkers=12, nburn=2, nsteps=2, thin=1)
    ngmix_galaxy(ngmix, gals[0], warm, prior, seed)
    for sampler in ("emcee", "stretch", "stretch-da"):
        shapecube_galaxy(gals[0], warm.replace(sampler=sampler), seed)
    codes = {"ngmix": None, "emcee (stock EnsembleSampler)": (cfg, "stock"),
             "emcee (LeanEnsembleSampler)": (cfg, "lean"), "emcee (numba, default)": (cfg, "numba"),
             "stretch": (cfg.replace(sampler="stretch"), "numba"),
             "stretch-da (delayed acceptance)": (cfg.replace(sampler="stretch-da"), "numba")}
    t = {k: np.zeros((len(gals), repeats)) for k in codes}
    ov = {"stock": [], "lean": []}
    for r in range(repeats):
        for gi, g in enumerate(gals):
            for code, c in codes.items():
                t[code][gi, r] = (ngmix_galaxy(ngmix, g, cfg, prior, seed + r) if c is None
                                  else shapecube_galaxy(g, c[0].replace(repeat=r), seed, c[1]))
            print(f"  timing repeat {r} galaxy {gi}: " + ", ".join(f"{k} {v[gi, r]:.3f} s" for k, v in t.items()),
                  file=sys.stderr, flush=True)
        for lean, key in ((False, "stock"), (True, "lean")):
            ov[key].append(emcee_overhead(cfg, lean))
    return t, ov, load0


def print_timing(t, ov, load0, cfg):
    print(f"\n### (e) CPU seconds per galaxy (three fits: LSST, Euclid, joint; LM + {cfg.nwalkers} walkers x "
          f"({cfg.nburn} + {cfg.nsteps}) steps), one core, same run\n")
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, load average before "
          f"{load0:.2f}, after {os.getloadavg()[0]:.2f}; NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}\n")
    n, R = t["ngmix"].shape
    rows = []
    for code in t:
        v = t[code]
        ratio = t["ngmix"] / v  # per galaxy and repeat: same stamp, adjacent in time
        rows.append((code, f"{v.mean():.3f}", f"{v.min():.3f}-{v.max():.3f}",
                     f"{t['ngmix'].sum() / v.sum():.1f}", f"{ratio.min():.1f}-{ratio.max():.1f}"))
    print(md_table(["code", "mean s / galaxy", "range over galaxies x repeats", "ratio ngmix / code (totals)",
                    "per galaxy-repeat ratio range"], rows))
    print(f"\n({n} galaxies x {R} repeats, interleaved per galaxy in the order of the table.)")
    st, le = np.array(ov["stock"]), np.array(ov["lean"])
    print(f"\nemcee's own Python per run (trivial vectorised log-prob, same settings): stock emcee "
          f"{st.mean():.3f} s ({st.min():.3f}-{st.max():.3f}), shapecube's LeanEnsembleSampler {le.mean():.3f} s "
          f"({le.min():.3f}-{le.max():.3f}); ratio {st.sum() / le.sum():.2f}")


# --- report ---------------------------------------------------------------------------------------
def md_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ngmix-path", default=None)
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--seed", type=int, default=20190101)
    ap.add_argument("--skip-mcmc", action="store_true")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--timing", action="store_true",
                    help="only (e): whole-galaxy CPU time of ngmix vs shapecube (emcee, stretch, stretch-da), same run")
    args = ap.parse_args(argv)
    if args.quick:
        args.n, args.repeats = 3, 2
    ngmix = import_ngmix(args.ngmix_path)
    cfg = FitConfig()
    print(f"ngmix {ngmix.__version__} from {os.path.dirname(ngmix.__file__)}, commit "
          f"{ngmix_commit(args.ngmix_path)}")
    print(f"NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}; galaxies n={args.n}, seed={args.seed}; "
          f"MCMC {cfg.nwalkers} walkers, {cfg.nburn}+{cfg.nsteps} steps, {args.repeats} repeats per code")
    gals = choose_galaxies(args.n, args.seed)
    if args.timing:
        print_timing(*timing_mode(ngmix, gals, cfg, args.repeats, args.seed), cfg)
        return
    print()
    print(md_table(["galaxy", "index", "mag", "size (\")", "sersic n", "|e_lensed|", "T exact-model", "F"],
                   [(k, g["index"], f"{g['mag']:.2f}", f"{g['size']:.3f}", f"{g['sersic_n']:.2f}",
                     f"{np.hypot(*g['e_lensed']):.3f}", f"{exact_truth(g)[4]:.4f}", f"{g['flux']:.3f}")
                    for k, g in enumerate(gals)]))

    # (b)
    print("\n### (b) log-posterior at random parameter points (simulated noisy stamps)\n")
    rows = check_loglike(ngmix, gals, cfg)
    print(md_table(["fit", "random points", "(1) ngmix exact, sc coeffs: max abs", "max rel",
                    "(2) ngmix exact, ngmix coeffs: max abs", "max rel", "(3) ngmix fit objective: max abs", "max rel",
                    "(4) bulk: max std of d", "max |d - median|"],
                   [(r[0], r[1]) + tuple(f"{v:.1e}" for v in r[2:]) for r in rows]))
    print("\n|d lnP| = |lnP_shapecube - lnP_ngmix|; relative: / |lnP_ngmix|. Random points: c ~ N(0, 0.1\"), "
          "|e| < 0.8, T, F log-normal around the galaxy's (lnP ~ -1e2..-1e7). Bulk: 200 points ~ "
          "Normal(shapecube LM point, LM cov) per galaxy.")

    # (a)
    print("\n### (a) LM on noiseless exact-model stamps, same start\n")
    lm = check_lm(ngmix, gals, cfg)
    names = ("c1", "c2", "e1", "e2", "T", "F")
    hdr = ["fit", "flags sc/ng"] + [f"max abs d {nm}" for nm in names] + ["max rel d T", "max rel d F",
                                                                           "max |sc-truth|/err", "max |ng-truth|/err"]
    trows = []
    for fit, recs in lm.items():
        d = np.array([r["sc"] - r["ng"] for r in recs])
        rel = np.array([(r["sc"] - r["ng"])[4:] / r["truth"][4:] for r in recs])
        zsc = max(np.max(np.abs(r["sc"] - r["truth"]) / r["err_sc"]) for r in recs)
        zng = max(np.max(np.abs(r["ng"] - r["truth"]) / r["err_sc"]) for r in recs)
        fl = f"{sum(r['fl_sc'] != 0 for r in recs)}/{sum(r['fl_ng'] != 0 for r in recs)}"
        trows.append([fit, fl] + [f"{v:.1e}" for v in np.max(np.abs(d), axis=0)]
                     + [f"{v:.1e}" for v in np.max(np.abs(rel), axis=0)] + [f"{zsc:.1e}", f"{zng:.1e}"])
    print(md_table(hdr, trows))
    print("\n(err: shapecube's LM parameter error; 'flags': number of fits with nonzero flags.)")
    print("\nLM CPU time per fit (ms, mean over galaxies; ngmix at ftol=xtol=1e-10 here):\n")
    print(md_table(["fit", "shapecube", "ngmix"],
                   [(fit, f"{1e3 * np.mean([r['t_sc'] for r in recs]):.2f}",
                     f"{1e3 * np.mean([r['t_ng'] for r in recs]):.2f}") for fit, recs in lm.items()]))

    print("\nLM on the simulated noisy stamps, same start (ngmix ftol=xtol=1e-10):\n")
    print(md_table(["fit", "fits flagged (either code)", "max |p_sc - p_ng| / err", "max |err_ng / err_sc - 1|"],
                   [(r[0], r[1], f"{r[2]:.1e}", f"{r[3]:.1e}") for r in check_lm_noisy(ngmix, gals, cfg)]))
    print("\n(err_sc: sqrt diag of shapecube's (J^T J)^-1; err_ng: of ngmix's unscaled pars_cov0.)")

    # (d) likelihood timing
    print("\n### (d) CPU time per log-posterior evaluation (us), galaxy 0\n")
    tl = time_loglike(ngmix, gals[0], cfg)
    print(md_table(["fit", "shapecube single point", "shapecube batch of 50 (per point)",
                    "ngmix calc_lnprob (per point)", "ratio ngmix / shapecube batch"],
                   [(r[0], f"{r[1]:.1f}", f"{r[2]:.1f}", f"{r[3]:.1f}", f"{r[3] / r[2]:.1f}") for r in tl]))

    if args.skip_mcmc:
        return
    print("\n### (c) MCMC on noisy stamps (paper settings)\n", flush=True)
    mc = check_mcmc(ngmix, gals, cfg, args.repeats, args.seed)
    rows = []
    allz = []
    for fit, per_gal in mc.items():
        for q in QUANT:
            z, _ = mcmc_z(per_gal, q)
            allz.append(z)
            rows.append((fit, q, f"{np.mean(z):+.2f}", f"{np.sqrt(np.mean(z**2)):.2f}", f"{np.max(np.abs(z)):.2f}"))
    print(md_table(["fit", "quantity", "mean z", "rms z", "max |z|"], rows))
    allz = np.concatenate(allz)
    print(f"\nall {allz.size} z values: mean {allz.mean():+.3f}, rms {np.sqrt(np.mean(allz**2)):.3f}, "
          f"max |z| {np.max(np.abs(allz)):.2f}; z = (mean over {args.repeats} shapecube runs - mean over "
          f"{args.repeats} ngmix runs) / (pooled run-to-run std x sqrt(2/R)); with R={args.repeats} the "
          f"reference distribution is Student-t with {2 * args.repeats - 2} dof (rms "
          f"{np.sqrt((2 * args.repeats - 2) / (2 * args.repeats - 4)) if args.repeats > 2 else float('inf'):.2f}).")
    print("\nPer galaxy (mean over repeats; shapecube / ngmix; chain-noise = run-to-run std of one run):\n")
    prow = []
    for fit, per_gal in mc.items():
        for gi, pg in enumerate(per_gal):
            def m(q, who):
                return np.mean([r[q] for r in pg[who]])

            def s(q):
                return np.sqrt(0.5 * (np.var([r[q] for r in pg["sc"]], ddof=1) + np.var([r[q] for r in pg["ng"]], ddof=1)))

            prow.append((fit, gi, f"{pg['mag']:.2f}",
                         f"{m('e1', 'sc'):+.4f} / {m('e1', 'ng'):+.4f} ({s('e1'):.1e})",
                         f"{m('e2', 'sc'):+.4f} / {m('e2', 'ng'):+.4f} ({s('e2'):.1e})",
                         f"{m('T', 'sc'):.4g} / {m('T', 'ng'):.4g} ({s('T'):.1e})",
                         f"{m('F', 'sc'):.4g} / {m('F', 'ng'):.4g} ({s('F'):.1e})",
                         f"{m('de', 'sc'):.4f} / {m('de', 'ng'):.4f} ({s('de'):.1e})",
                         f"{np.mean(pg['tim']['acc_sc']):.2f} / {np.mean(pg['tim']['acc_ng']):.2f}"))
    print(md_table(["fit", "gal", "mag", "e1", "e2", "T", "F", "Delta_e", "acceptance"], prow))
    print("\n### (d) CPU seconds per galaxy (mean over galaxies and repeats)\n")
    trow = []
    for fit, per_gal in mc.items():
        def mt(k):
            return np.mean([np.mean(pg["tim"][k]) for pg in per_gal])

        trow.append((fit, f"{mt('sc_lm') * 1e3:.1f}", f"{mt('ng_lm') * 1e3:.1f}", f"{mt('sc_mc'):.3f}",
                     f"{mt('ng_mc'):.3f}", f"{mt('ng_mc') / mt('sc_mc'):.1f}"))
    print(md_table(["fit", "LM shapecube (ms)", "LM ngmix, default tol (ms)", "MCMC shapecube (s)", "MCMC ngmix (s)",
                    "MCMC ratio"], trow))


if __name__ == "__main__":
    main()
