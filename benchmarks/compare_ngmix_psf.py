"""Side-by-side checks of shapecube's PSF-mixture path against ngmix (issue 21 items 5 and 7; not a test).

ngmix (https://github.com/esheldon/ngmix, GPL-3) is NOT vendored and nothing of it is copied
here: get its source and point this script at it, exactly as ``benchmarks/compare_ngmix.py``
(whose docstring gives the parameter mapping reused here):

    git clone https://github.com/esheldon/ngmix /tmp/ngmix-src
    git -C /tmp/ngmix-src checkout 9f0237fa673dc1c5861a344af2912df22be62ddf
    NUMBA_NUM_THREADS=1 python benchmarks/compare_ngmix_psf.py --ngmix-path /tmp/ngmix-src [--timing --n 2]

(``--ngmix-path`` or NGMIX_PATH: the directory that CONTAINS the ``ngmix`` package.)

(1) PSF EM fit. The PSF images the fitter uses (``shapecube.sim.psf.psf_image``: pixel-convolved,
    unit sum, stamp-sized) for LSST with a Kolmogorov (x obscured Airy) PSF, LSST with a Moffat
    (beta 2.5) and Euclid with its "airy" PSF (Airy x jitter Gaussian), fitted with 1 and 3
    Gaussians by shapecube's ``fit_psf_mixture`` (EM, tol 1e-8) and by ngmix's ``EMFitter``
    from the SAME start (shapecube's: every Gaussian at the clipped image's centroid, weight
    1/n, covariance s_j x its second moments, s_j = geomspace(0.3, 1.6, n)). ngmix sees the
    image (negative pixels clipped to 0 as shapecube does) on ``DiagonalJacobian(row=(N-1)/2,
    col=(N-1)/2, scale=h)`` with unit weights; its EM models image = mixture + sky with a fixed
    sky, so it is run (a) with a tiny sky s (added to the image and passed as ``sky``; s =
    1e-9 x the peak: ngmix's objective then tends to shapecube's sum_p I_p ln m_p) and (b) with
    ngmix's default (``sky=None``: ``prep_image`` adds 0.001 x (max - min) - min and fits with
    that sky), at tol (fractional change of its elogL) 1e-12 / maxiter 20000 unless given.
    Compared: the mixtures' total moments (T, e1, e2 = reduced-shear ellipticity: shapecube's
    ``PsfMixture.T / .e``, ngmix's ``get_g1g2T``; the centroid, ngmix's ``get_cen`` = (row, col)
    = (y, x)), against each other and against the image's own (clipped) unweighted moments,
    which an exact EM M step keeps; and the pixel residual sqrt(sum (I - F m)^2 / sum I^2),
    with m each mixture rendered by ``PsfMixture.image`` and F = sum I h^2.
    Two things on ngmix's side differ from shapecube's EM by construction: each Gaussian is
    evaluated with a fast exp (``exp5_smooth``, relative error <= 2e-6) and set to 0 beyond
    chi^2 = 25 (pixels farther than 5 sigma from every Gaussian go to the sky term).
(2) Galaxy log-posterior through the 3-Gaussian PSF mixture. Simulated noisy stamps with those
    PSFs (``shapecube.simulate`` with SimConfig(lsst=LSST kolmogorov, euclid=EUCLID airy));
    shapecube: ``make_stampset(..., FitConfig(psf_ngauss=3), psfs={survey: PsfMixture})``,
    ``.log_posterior``; ngmix: the same mixture as a full ``ngmix.GMix`` ([p, row, col, irr, irc,
    icc] = [w, dy, dx, Iyy, Ixy, Ixx]) on the Observations' psf, the "exp" model convolved with
    it and rendered exactly (``make_image(fast_exp=False)``), -chi^2 / 2 + ngmix's prior (as
    compare_ngmix.py's "ngmix exact" path, with shapecube's coefficients and with ngmix's own),
    and ngmix's fit objective ``FitModel.calc_lnprob`` (fast exp, apodized). Centre: ngmix's
    convolution re-centres the PSF on its centroid dbar (component at c + d_j - dbar) while
    shapecube's puts component j at c + d_j, so the exact render gets c + dbar per survey
    (``calc_lnprob`` gets c: it differs where dbar != 0). Run twice: the round mixtures fitted to
    the PSF images above (dbar ~1e-16") and mixtures fitted to sheared PSFs and moved by
    (+0.013, -0.021)" by hand, which test the covariance order and the centre mapping.
(3) ``--timing``: CPU seconds per galaxy of the three fits (LSST, Euclid, joint; LM + 50 walkers
    x (300 + 200) steps) with the 3-Gaussian PSFs: ngmix (its LM + emcee on ``calc_lnprob``, as
    compare_ngmix.py's ``ngmix_mcmc``) vs shapecube ``fit_one(..., psfs=...)`` with
    sampler="emcee", "stretch" and "stretch-da", interleaved per galaxy, one core.
    ``--timing --with-gaussian``: item 7's two ratios in one run, on the same galaxies: each galaxy
    also with the paper's round Gaussian PSFs (``compare_ngmix.py``'s timing fits), the two PSF
    cases interleaved per galaxy; prints both ratios ngmix / shapecube and mixture / Gaussian with
    a bootstrap error over the galaxies; ``--save CSV`` appends the per-galaxy seconds, ``--pool
    CSV...`` prints the same table over all galaxies of several runs (no fits).

Options: --ngmix-path, --n (galaxies for (2), default 6; for --timing, default 2), --points
(per galaxy in (2), default 4), --seed, --em-tol, --timing, --with-gaussian, --save, --pool.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/
from compare_ngmix import (  # noqa: E402
    FITS,
    import_ngmix,
    md_table,
    ngmix_commit,
    ngmix_exp,
    ngmix_fitmodel,
    ngmix_mcmc,
    ngmix_prior,
    random_points,
    sc_to_ng,
)
from compare_ngmix import choose_galaxies as _choose_galaxies
from machine import cpu_model  # noqa: E402

from shapecube.fit.config import FitConfig, make_stampset  # noqa: E402
from shapecube.fit.gmix.models import pixel_coords  # noqa: E402
from shapecube.fit.gmix.psfmix import PsfMixture  # noqa: E402
from shapecube.fit.psf import fit_psf_mixture  # noqa: E402
from shapecube.sim.psf import psf_image  # noqa: E402
from shapecube.sim.survey import EUCLID, LSST  # noqa: E402

LSST_K = LSST.replace(psf_profile="kolmogorov")
LSST_M = LSST.replace(psf_profile="moffat")
EUCLID_A = EUCLID.replace(psf_profile="airy")
PSF_CASES = {"LSST kolmogorov": LSST_K, "LSST moffat": LSST_M, "Euclid airy": EUCLID_A,
             # a sheared PSF, so that the ellipticity conventions are tested (the others are round: e = 0)
             "LSST kolmogorov g=(+0.05,-0.03)": LSST_K.replace(psf_e1=0.05, psf_e2=-0.03)}
SURVEYS = {"lsst": LSST_K, "euclid": EUCLID_A}  # the stamps of (2) and (3)


# --- conversions -------------------------------------------------------------------------------
def to_ngmix_gmix(ngmix, psf: PsfMixture, flux=1.0):
    """shapecube PsfMixture (w, (dx, dy), (Ixx, Ixy, Iyy)) -> ngmix full GMix [p, row, col, irr, irc, icc]."""
    pars = []
    for w, (dx, dy), (ixx, ixy, iyy) in zip(psf.weights, psf.centres, psf.covariances):
        pars += [flux * w, dy, dx, iyy, ixy, ixx]
    return ngmix.GMix(pars=np.array(pars, dtype=np.float64))


def from_ngmix_gmix(gm) -> PsfMixture:
    """ngmix GMix -> shapecube PsfMixture (weights normalised to 1)."""
    p = np.asarray(gm.get_full_pars(), dtype=np.float64).reshape(-1, 6)
    w = p[:, 0] / p[:, 0].sum()
    return PsfMixture(w, p[:, [2, 1]], p[:, [5, 4, 3]])


def ngmix_moments(gm):
    """(T, g1, g2, (x, y)) of an ngmix mixture (its get_g1g2T, get_cen)."""
    g1, g2, T = gm.get_g1g2T()
    row, col = gm.get_cen()
    return float(T), float(g1), float(g2), np.array([col, row])


def clipped_moments(img, h):
    """(centroid (x, y), (Ixx, Ixy, Iyy)) of the clipped image, as shapecube's EM start and M step see it."""
    V = np.clip(img, 0.0, None)
    ny, nx = img.shape
    x = pixel_coords(nx, h)[None, :]
    y = pixel_coords(ny, h)[:, None]
    s = V.sum()
    cx, cy = (V * x).sum() / s, (V * y).sum() / s
    u, v = x - cx, y - cy
    return np.array([cx, cy]), np.array([(V * u * u).sum(), (V * u * v).sum(), (V * v * v).sum()]) / s


def moments_of(cen, cov):
    ixx, ixy, iyy = cov
    T = ixx + iyy
    c1, c2 = (ixx - iyy) / T, 2 * ixy / T
    f = 1.0 / (1.0 + np.sqrt(1.0 - c1 * c1 - c2 * c2))
    return T, c1 * f, c2 * f, np.asarray(cen)


def em_start_gmix(ngmix, img, h, ngauss):
    """shapecube's EM start (fit_psf_mixture's docstring) as an ngmix GMix of total flux sum(img)."""
    (cx, cy), (ixx, ixy, iyy) = clipped_moments(img, h)
    scales = np.ones(1) if ngauss == 1 else np.geomspace(0.3, 1.6, ngauss)
    flux = float(np.clip(img, 0, None).sum())
    pars = []
    for s in scales:
        pars += [flux / ngauss, cy, cx, s * iyy, s * ixy, s * ixx]
    return ngmix.GMix(pars=np.array(pars))


def beyond_truncation(img, h, psf: PsfMixture):
    """(flux fraction, share of sum I r^2) of the image in pixels at chi^2 >= 25 from EVERY Gaussian of
    ``psf``: what ngmix's EM gives to its sky term instead of the mixture."""
    V = np.clip(img, 0.0, None)
    ny, nx = img.shape
    x = np.broadcast_to(pixel_coords(nx, h)[None, :], img.shape)
    y = np.broadcast_to(pixel_coords(ny, h)[:, None], img.shape)
    far = np.ones(img.shape, bool)
    for (dx, dy), (a, b, c) in zip(psf.centres, psf.covariances):
        u, v = x - dx, y - dy
        far &= (c * u * u - 2 * b * u * v + a * v * v) / (a * c - b * b) >= 25.0
    cen = psf.centroid
    r2 = (x - cen[0]) ** 2 + (y - cen[1]) ** 2
    return float(V[far].sum() / V.sum()), float((V * r2)[far].sum() / (V * r2).sum())


def residual(img, h, psf: PsfMixture):
    V = np.clip(img, 0.0, None)
    model = V.sum() * h * h * psf.image(img.shape, h)
    return float(np.sqrt(np.sum((img - model) ** 2) / np.sum(img * img)))


# --- (1) PSF EM ----------------------------------------------------------------------------------
def ngmix_em(ngmix, img, h, ngauss, sky_mode, tol, maxiter):
    n = img.shape[0]
    jac = ngmix.DiagonalJacobian(row=0.5 * (n - 1), col=0.5 * (n - 1), scale=h)
    V = np.clip(img, 0.0, None)
    if sky_mode == "tiny":
        sky = 1e-9 * V.max()
        obs = ngmix.Observation(V + sky, jacobian=jac)
    else:  # ngmix's default: prep_image picks the sky
        sky = None
        obs = ngmix.Observation(V.copy(), jacobian=jac)
    guess = em_start_gmix(ngmix, img, h, ngauss)
    fitter = ngmix.em.EMFitter(miniter=40, maxiter=maxiter, tol=tol)
    t0 = time.process_time()
    res = fitter.go(obs, guess, sky=sky)
    dt = time.process_time() - t0
    if res["flags"] and not res.has_gmix():
        return None, res, dt
    return res.get_gmix(), res, dt


def check_em(ngmix, tol, maxiter):
    rows, rows_img = [], []
    # warm-up (numba compilation of both codes)
    im0 = psf_image(LSST_K)
    fit_psf_mixture(im0, LSST_K.pixel_scale, 3)
    ngmix_em(ngmix, im0, LSST_K.pixel_scale, 3, "tiny", 1e-3, 50)
    fitted = {}
    for name, sv in PSF_CASES.items():
        img = psf_image(sv)
        h = sv.pixel_scale
        T_i, e1_i, e2_i, c_i = moments_of(*clipped_moments(img, h))
        for ng in (1, 3):
            t0 = time.process_time()
            sc = fit_psf_mixture(img, h, ng)
            t_sc = time.process_time() - t0
            fitted[(name, ng)] = sc
            T_s, (e1_s, e2_s), c_s = sc.T, sc.e, sc.centroid
            bf, bT = beyond_truncation(img, h, sc)
            rows_img.append((name, ng, "shapecube", f"{T_i:.6f}", f"{T_s / T_i - 1:+.1e}", f"{e1_s - e1_i:+.1e}",
                             f"{e2_s - e2_i:+.1e}", f"{np.max(np.abs(c_s - c_i)):.1e}", f"{sc.residual:.3e}",
                             sc.niter, f"{1e3 * t_sc:.0f}", f"{bf:.1e} / {bT:.1e}"))
            for mode in ("tiny", "default"):
                gm, res, t_ng = ngmix_em(ngmix, img, h, ng, mode, tol, maxiter)
                if gm is None:
                    rows.append((name, ng, mode, "failed: " + str(res.get("message"))) + ("",) * 7)
                    continue
                T_n, g1_n, g2_n, c_n = ngmix_moments(gm)
                pm = from_ngmix_gmix(gm)
                rows.append((name, ng, f"{mode} (sky {res['sky']:.1e})", f"{T_s:.6f}", f"{T_n / T_s - 1:+.1e}",
                             f"{g1_n - e1_s:+.1e}", f"{g2_n - e2_s:+.1e}", f"{np.max(np.abs(c_n - c_s)):.1e}",
                             f"{sc.residual:.3e} / {residual(img, h, pm):.3e}",
                             f"{sc.niter} / {res['numiter']}{' (maxiter)' if res['flags'] else ''}",
                             f"{1e3 * t_sc:.0f} / {1e3 * t_ng:.0f}"))
                if mode == "tiny":
                    rows_img.append((name, ng, "ngmix (tiny sky)", f"{T_i:.6f}", f"{T_n / T_i - 1:+.1e}",
                                     f"{g1_n - e1_i:+.1e}", f"{g2_n - e2_i:+.1e}", f"{np.max(np.abs(c_n - c_i)):.1e}",
                                     f"{residual(img, h, pm):.3e}", res["numiter"], f"{1e3 * t_ng:.0f}",
                                     "{:.1e} / {:.1e}".format(*beyond_truncation(img, h, pm))))
            print(f"  EM {name} n={ng} done", file=sys.stderr, flush=True)
    return rows, rows_img, fitted


# --- (2) log-posterior through the PSF mixture ----------------------------------------------------
def choose_galaxies(n, seed, pool=32):
    """compare_ngmix.choose_galaxies with the realistic PSFs (Kolmogorov LSST, Airy Euclid)."""
    from shapecube.sim.stamps import SimConfig

    return _choose_galaxies(n, seed, pool, config=SimConfig(lsst=LSST_K, euclid=EUCLID_A))


def ngmix_obs_psf(ngmix, image, weight, survey, psf: PsfMixture):
    """An ngmix Observation of one stamp (image x area, weight / area^2) with the mixture as its psf."""
    n = image.shape[0]
    h = survey.pixel_scale
    area = h * h
    jac = ngmix.DiagonalJacobian(row=0.5 * (n - 1), col=0.5 * (n - 1), scale=h)
    psf_gm = to_ngmix_gmix(ngmix, psf)
    psf_obs = ngmix.Observation(psf_gm.make_image((n, n), jacobian=jac), jacobian=jac, gmix=psf_gm)
    return ngmix.Observation(np.asarray(image, np.float64) * area, weight=np.asarray(weight, np.float64) / area**2,
                             jacobian=jac, psf=psf_obs)


def ngmix_obslist_psf(ngmix, images, weights, names, psfs):
    obs = [ngmix_obs_psf(ngmix, images[n], weights[n], SURVEYS[n], psfs[n]) for n in names]
    if len(obs) == 1:
        return obs[0]
    ol = ngmix.ObsList()
    for o in obs:
        ol.append(o)
    return ol


def ngmix_exact_logpost_psf(ngmix, obs_by_name, p_sc, prior, psfs, coeffs):
    """-chi^2/2 (ngmix's convolved GMix rendered with numpy exp) + ngmix's ln prior; the centre
    handed to ngmix's render is c + dbar (module docstring), the prior is at c."""
    pn = sc_to_ng(p_sc)
    try:
        lp = prior.get_lnprob_scalar(pn)
    except ngmix.GMixRangeError:
        return -np.inf
    chi2 = 0.0
    for n, obs in obs_by_name.items():
        dbar = psfs[n].centroid
        q = pn.copy()
        q[0] += dbar[1]
        q[1] += dbar[0]
        gm0 = ngmix_exp(ngmix, q, coeffs)
        m = gm0.convolve(obs.psf.gmix).make_image(obs.image.shape, jacobian=obs.jacobian, fast_exp=False)
        chi2 += float(np.sum(obs.weight * (obs.image - m) ** 2))
    return lp - 0.5 * chi2


def check_loglike(ngmix, gals, psfs, npts, seed):
    rng = np.random.default_rng(seed)
    prior = ngmix_prior(ngmix)
    cfg = FitConfig(psf_ngauss=3)
    rows = []
    for fit, names in FITS.items():
        acc = {k: [] for k in ("sc", "ng", "fit")}
        rel = {k: [] for k in acc}
        lps = []
        for g in gals:
            ims = {n: g["images"][n] for n in names}
            wts = {n: g["weights"][n] for n in names}
            ss = make_stampset(ims, wts, SURVEYS, cfg, psfs=psfs)
            pts = random_points(g, rng, npts)
            lp_sc = ss.log_posterior(pts)
            obs_by = {n: ngmix_obs_psf(ngmix, ims[n], wts[n], SURVEYS[n], psfs[n]) for n in names}
            fm = ngmix_fitmodel(ngmix, ngmix_obslist_psf(ngmix, ims, wts, names, psfs), pts[0], prior)
            for p, a in zip(pts, lp_sc):
                lps.append(a)
                for key, ref in (("sc", ngmix_exact_logpost_psf(ngmix, obs_by, p, prior, psfs, "shapecube")),
                                 ("ng", ngmix_exact_logpost_psf(ngmix, obs_by, p, prior, psfs, "ngmix")),
                                 ("fit", fm.calc_lnprob(sc_to_ng(p)))):
                    acc[key].append(abs(a - ref))
                    rel[key].append(abs(a - ref) / abs(ref))
        lps = np.array(lps)
        rows.append((fit, len(acc["sc"]), f"{lps.max():.3g} .. {lps.min():.3g}")
                    + tuple(f"{max(acc[k]):.1e} / {max(rel[k]):.1e}" for k in ("sc", "ng", "fit")))
    return rows


# --- (3) timing ----------------------------------------------------------------------------------
def ngmix_mixture_galaxy(ngmix, g, c, psfs, prior, seed):
    """CPU seconds of ngmix's three fits (LM + emcee) of galaxy g through the PSF mixtures."""
    from shapecube.fit.lm import start_point

    t0 = time.process_time()
    for names in FITS.values():
        ims = {n: g["images"][n] for n in names}
        wts = {n: g["weights"][n] for n in names}
        guess = start_point(make_stampset(ims, wts, SURVEYS, c, psfs=psfs), g["e_lensed"])
        ngmix_mcmc(ngmix, ngmix_obslist_psf(ngmix, ims, wts, names, psfs), guess, prior, c,
                   seed=[seed, g["index"], len(names)])
    return time.process_time() - t0


def shapecube_mixture_galaxy(g, c, psfs, seed):
    """CPU seconds of shapecube's three fits (``fit_one``) of galaxy g through the PSF mixtures."""
    from shapecube.fit.batch import fit_one

    t0 = time.process_time()
    for fit, names in FITS.items():
        fit_one({n: g["images"][n] for n in names}, {n: g["weights"][n] for n in names}, g["e_lensed"],
                g["index"], seed, fit, c, SURVEYS, psfs=psfs)
    return time.process_time() - t0


def timing(ngmix, gals, psfs, seed):
    prior = ngmix_prior(ngmix)
    cfg = FitConfig(psf_ngauss=3)
    load0 = os.getloadavg()[0]

    def ng_gal(g, c):
        return ngmix_mixture_galaxy(ngmix, g, c, psfs, prior, seed)

    def sc_gal(g, c):
        return shapecube_mixture_galaxy(g, c, psfs, seed)

    warm = cfg.replace(nwalkers=12, nburn=2, nsteps=2, thin=1)
    ng_gal(gals[0], warm)
    sc_gal(gals[0], warm)
    sc_gal(gals[0], warm.replace(sampler="stretch"))
    sc_gal(gals[0], warm.replace(sampler="stretch-da"))
    codes = {"ngmix": (ng_gal, cfg), "shapecube emcee": (sc_gal, cfg),
             "shapecube stretch": (sc_gal, cfg.replace(sampler="stretch")),
             "shapecube stretch-da": (sc_gal, cfg.replace(sampler="stretch-da"))}
    t = {k: [] for k in codes}
    for gi, g in enumerate(gals):
        for k, (f, c) in codes.items():
            t[k].append(f(g, c))
        print(f"  timing galaxy {gi}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in t.items()),
              file=sys.stderr, flush=True)
    return {k: np.array(v) for k, v in t.items()}, load0, os.getloadavg()[0]


def timing_both(ngmix, n, seed, psfs):
    """Item 7's two ratios in ONE run on the SAME galaxies: per galaxy, interleaved, ngmix and
    shapecube (emcee, stretch, stretch-da) on its paper-PSF stamps (round Gaussians, known exactly:
    ``compare_ngmix.ngmix_galaxy`` / ``shapecube_galaxy``) and on its realistic-PSF stamps through the
    3-Gaussian mixtures (``timing``'s fits); the order of the two PSF cases alternates per galaxy.
    Returns {(psf, code): array of CPU seconds per galaxy}."""
    from compare_ngmix import choose_galaxies as gaussian_galaxies
    from compare_ngmix import ngmix_galaxy, shapecube_galaxy

    gals_g = gaussian_galaxies(n, seed, pool=32)  # the same galaxies: same seed, pool and quantiles
    gals_m = choose_galaxies(n, seed)
    assert [g["index"] for g in gals_g] == [g["index"] for g in gals_m]
    prior = ngmix_prior(ngmix)
    cfg = FitConfig()
    cfg3 = FitConfig(psf_ngauss=3)
    samplers = {"shapecube emcee": "emcee", "shapecube stretch": "stretch", "shapecube stretch-da": "stretch-da"}

    def mixture_galaxy(g, c, code):
        if code == "ngmix":
            return ngmix_mixture_galaxy(ngmix, g, c, psfs, prior, seed)
        return shapecube_mixture_galaxy(g, c, psfs, seed)

    def gaussian_galaxy(g, c, code):
        if code == "ngmix":
            return ngmix_galaxy(ngmix, g, c, prior, seed)
        return shapecube_galaxy(g, c, seed)


    warm = dict(nwalkers=12, nburn=2, nsteps=2, thin=1)
    for code in ["ngmix", *samplers]:
        s = samplers.get(code, "emcee")
        gaussian_galaxy(gals_g[0], cfg.replace(sampler=s, **warm), code)
        mixture_galaxy(gals_m[0], cfg3.replace(sampler=s, **warm), code)
    t = {(psf, code): [] for psf in ("Gaussian", "mixture") for code in ["ngmix", *samplers]}
    for gi in range(n):
        cases = [("Gaussian", gals_g[gi], cfg, gaussian_galaxy), ("mixture", gals_m[gi], cfg3, mixture_galaxy)]
        for psf, g, c, f in cases if gi % 2 == 0 else cases[::-1]:
            for code in ["ngmix", *samplers]:
                t[psf, code].append(f(g, c.replace(sampler=samplers.get(code, "emcee")), code))
        print(f"  galaxy {gi}: " + ", ".join(f"{p} {k} {v[-1]:.2f} s" for (p, k), v in t.items()),
              file=sys.stderr, flush=True)
    return {k: np.array(v) for k, v in t.items()}, [g["index"] for g in gals_m]


def save_timing_both(path, t, seed, indices, load0):
    """Append one run's per-galaxy CPU seconds to a CSV (seed, galaxy, psf, code, seconds, load
    average at the start), so that runs can be pooled (``--pool``)."""
    new = not os.path.exists(path)
    with open(path, "a") as f:
        if new:
            f.write("seed,galaxy,psf,code,seconds,load0\n")
        for (psf, code), v in t.items():
            for gi, sec in zip(indices, v):
                f.write(f"{seed},{gi},{psf},{code},{sec:.6f},{load0:.2f}\n")


def load_timing_both(paths):
    """{(psf, code): seconds per (seed, galaxy)}, the galaxies in the same order for every key."""
    import csv

    rows = {}
    for path in paths:
        with open(path) as f:
            for r in csv.DictReader(f):
                rows[(r["psf"], r["code"]), (path, int(r["seed"]), int(r["galaxy"]))] = float(r["seconds"])
    keys = sorted({k for k, _ in rows})
    gals = sorted({g for _, g in rows})
    return {k: np.array([rows[k, g] for g in gals]) for k in keys}


def print_timing_both(t, load0, boot=2000):
    n = len(t["Gaussian", "ngmix"])
    rng = np.random.default_rng(1)
    idx = rng.integers(0, n, (boot, n))
    rows = []
    for code in [k for (p, k) in t if p == "Gaussian" and k != "ngmix"]:
        rg = t["Gaussian", "ngmix"].sum() / t["Gaussian", code].sum()
        rm = t["mixture", "ngmix"].sum() / t["mixture", code].sum()
        bg = t["Gaussian", "ngmix"][idx].sum(1) / t["Gaussian", code][idx].sum(1)
        bm = t["mixture", "ngmix"][idx].sum(1) / t["mixture", code][idx].sum(1)
        rows.append((code.removeprefix("shapecube "), f"{t['Gaussian', code].mean():.3f}",
                     f"{t['mixture', code].mean():.3f}", f"{rg:.1f}", f"{rm:.1f}",
                     f"{rm / rg:.3f} ± {np.std(bm / bg):.3f}"))
    where = (f"in one run; load average {load0:.2f} -> {os.getloadavg()[0]:.2f}" if load0 is not None
             else "pooled over the runs given")
    print(f"\n### Item 7: the same {n} galaxies with the paper's Gaussian PSFs and with 3-Gaussian "
          f"mixtures of the realistic PSFs, {where}\n")
    print(f"ngmix s per galaxy: Gaussian {t['Gaussian', 'ngmix'].mean():.2f}, mixture {t['mixture', 'ngmix'].mean():.2f} "
          f"(x{t['mixture', 'ngmix'].sum() / t['Gaussian', 'ngmix'].sum():.2f})\n")
    print(md_table(["sampler", "shapecube s / galaxy, Gaussian", "mixture", "ratio ngmix / shapecube, Gaussian",
                    "mixture", "mixture / Gaussian ratio (± bootstrap over galaxies)"], rows))


# --- main ----------------------------------------------------------------------------------------
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ngmix-path", default=None)
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--points", type=int, default=4)
    ap.add_argument("--seed", type=int, default=20190101)
    ap.add_argument("--em-tol", type=float, default=1e-12)
    ap.add_argument("--em-maxiter", type=int, default=20000)
    ap.add_argument("--timing", action="store_true", help="only (3): whole-galaxy CPU time with 3-Gaussian PSFs")
    ap.add_argument("--with-gaussian", action="store_true",
                    help="with --timing: also the same galaxies with the paper's Gaussian PSFs, interleaved (item 7's "
                         "two ratios in one run)")
    ap.add_argument("--save", default=None, help="with --with-gaussian: append the per-galaxy seconds to this CSV")
    ap.add_argument("--pool", nargs="+", default=None,
                    help="print the --with-gaussian table over the galaxies of these CSVs (--save) and stop")
    args = ap.parse_args(argv)
    if args.pool:
        print_timing_both(load_timing_both(args.pool), None)
        return
    ngmix = import_ngmix(args.ngmix_path)
    print(f"ngmix {ngmix.__version__} from {os.path.dirname(ngmix.__file__)}, commit {ngmix_commit(args.ngmix_path)}")
    print(f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, load average {os.getloadavg()[0]:.2f}; "
          f"NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}")
    psfs = {s: fit_psf_mixture(psf_image(sv), sv.pixel_scale, 3) for s, sv in SURVEYS.items()}
    if args.timing and args.with_gaussian:
        load0 = os.getloadavg()[0]
        t, indices = timing_both(ngmix, args.n or 2, args.seed, psfs)
        if args.save:
            save_timing_both(args.save, t, args.seed, indices, load0)
        print_timing_both(t, load0)
        return
    if args.timing:
        n = args.n or 2
        gals = choose_galaxies(n, args.seed)
        t, l0, l1 = timing(ngmix, gals, psfs, args.seed)
        print(f"\n### (3) CPU seconds per galaxy, 3-Gaussian PSFs (three fits; LM + 50 walkers x (300 + 200)); "
              f"load average {l0:.2f} -> {l1:.2f}\n")
        print(md_table(["code", "s per galaxy (mean)", "per galaxy", "ratio ngmix / code (totals)"],
                       [(k, f"{v.mean():.2f}", ", ".join(f"{x:.2f}" for x in v), f"{t['ngmix'].sum() / v.sum():.1f}")
                        for k, v in t.items()]))
        return

    print(f"\n### (1) PSF EM: shapecube fit_psf_mixture (tol 1e-8) vs ngmix EMFitter (tol {args.em_tol:g}, "
          f"maxiter {args.em_maxiter}), same start\n")
    rows, rows_img, _ = check_em(ngmix, args.em_tol, args.em_maxiter)
    print(md_table(["PSF", "n", "ngmix sky", "T shapecube (arcsec^2)", "T ng / T sc - 1", "g1 ng - e1 sc",
                    "g2 ng - e2 sc", "max abs(centroid ng - sc) (arcsec)", "residual sc / ng", "iterations sc / ng",
                    "CPU ms sc / ng"], rows))
    print("\nAgainst the image's own (clipped, unweighted) moments, which an exact EM M step keeps:\n")
    print(md_table(["PSF", "n", "code", "T image", "T / T image - 1", "d e1", "d e2", "max abs(d centroid)",
                    "residual", "iterations", "CPU ms",
                    "image beyond chi^2=25 of all Gaussians: flux / sum I r^2"], rows_img))

    n = args.n or 6
    gals = choose_galaxies(n, args.seed)
    # round: the mixtures fitted to the fitter's PSF images; sheared + shifted: fitted to sheared
    # PSFs and moved off the stamp centre by hand, so that the covariance order (Ixx, Ixy, Iyy) ->
    # (irr, irc, icc) and the centre mapping c -> c + dbar are tested too (the stamps are the same)
    shift = np.array([0.013, -0.021])
    sheared = {"lsst": LSST_K.replace(psf_e1=0.05, psf_e2=-0.03), "euclid": EUCLID_A.replace(psf_e1=-0.04, psf_e2=0.06)}
    psfs_sh = {}
    for s, sv in sheared.items():
        p = fit_psf_mixture(psf_image(sv), sv.pixel_scale, 3)
        psfs_sh[s] = PsfMixture(p.weights, p.centres + shift, p.covariances, p.residual, p.niter, p.converged, p.flags)
    for label, ps in (("round PSFs (LSST kolmogorov, Euclid airy)", psfs),
                      ("sheared (LSST g = (+0.05, -0.03), Euclid g = (-0.04, +0.06)) and shifted by (+0.013, -0.021)\" "
                       "PSF mixtures", psfs_sh)):
        print(f"\n### (2) log-posterior of the exp model through 3-Gaussian PSF mixtures: {label}; {n} galaxies x "
              f"{args.points} random points, noisy simulated stamps\n")
        for s, p in ps.items():
            print(f"- {s}: weights {np.array2string(p.weights, precision=4)}, T {p.T:.5f}, e ({p.e[0]:+.2e}, "
                  f"{p.e[1]:+.2e}), centroid dbar ({p.centroid[0]:+.1e}, {p.centroid[1]:+.1e})\", "
                  f"residual {p.residual:.2e}, {p.niter} EM iterations")
        rows = check_loglike(ngmix, gals, ps, args.points, seed=3)
        print()
        print(md_table(["fit", "points", "lnP range", "(1) ngmix exact, sc coeffs: max abs / max rel",
                        "(2) ngmix exact, ngmix coeffs: max abs / max rel",
                        "(3) ngmix calc_lnprob (centre not shifted by dbar): max abs / max rel"], rows))

if __name__ == "__main__":
    main()
