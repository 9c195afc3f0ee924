"""One galaxy's fits and a batch of galaxies (paper section 2.2; docs/decisions.md#model, #mcmc,
#catalogue-combination): Levenberg-Marquardt then MCMC for LSST alone, Euclid alone and the
joint-pixel fit, plus the catalogue combination.

Per galaxy and fit (``fit_one``):

1. Start (docs/decisions.md#start-point): centre (0, 0); e at the true lensed value (clipped to |e| <= 0.99);
   F = sum(pixels) * pixel_area; T = discrete second moment of the pixels about the stamp
   centre minus the PSF's T; for a joint fit the F and T starts are the means over the stamps;
   T is then clipped to [2 pixel areas, 100 arcsec^2] (see T_START_FLOOR_PIXELS). A start F below the noise level of the flux sum
   (pixel_area * sqrt(sum 1/w)) is raised to that level.
2. LM (``lm_fit``): scipy.optimize.least_squares(method="lm") on the residuals sqrt(w) (d - m)
   plus the centre prior c_i / sigma_c. The hard priors (|e| < 1, 0 <= T <= 1e5,
   0 <= F <= 1e7) enter by projection with a penalty: outside the support the model is
   evaluated at the nearest allowed point and ``LM_PENALTY`` x (distance outside) is appended
   as an extra residual, so the objective is continuous and equals the posterior inside. The
   best point is projected onto the support (flag FLAG_LM_AT_BOUND if it had to be moved). Its
   covariance is (J^T J)^-1 with J the central-difference Jacobian of all residuals (prior
   rows included) at the best point.
3. MCMC: emcee.EnsembleSampler(nwalkers, 6, log_prob, vectorize=True) with its StretchMove
   (run by ``samplers.emcee_numba.run_emcee_stamps``: the run's random stream drawn up front as emcee
   draws it, the steps in numba, stock emcee's chains bit for bit, see ``shapecube.fit.samplers.emcee_numba``)
   on the batched log-posterior of all walkers of a half-step (``gmix.logpost_batch``, as
   ``StampSet.log_prob_fn`` hands it to emcee itself: the log-posterior with the model
   truncated at a noise-scaled level that provably changes the log-likelihood by at most
   MCMC_LOGL_TOL = 1e-3, see ``gmix.likelihood``; LM, s2n and ``log_posterior`` use the exact
   model); walkers drawn from Normal(LM point, LM covariance) with the
   per-galaxy Generator ``galaxy_rng(seed, index, "mcmc:<method>[:<repeat>]")``, walkers
   outside the prior redrawn (up to 100 rounds, then a small ball); emcee's RandomState seeded
   from the same Generator, so results are bit-reproducible and independent of batching.
   nburn burn-in steps, then nsteps stored steps.
4. Outputs: e = posterior mean of (e1, e2) over the post-burn-in chain (all walkers and steps);
   e_err = std (ddof=0) of |e| over the chain thinned to every ``thin``-th step (docs/decisions.md#fit-outputs; the
   true spread, not ngmix 1.x's off-by-one cov slice); T, F, T_err, F_err: mean and std over
   the post-burn-in chain; acceptance: mean acceptance fraction of the sampling phase;
   s2n = sum(d m w) / sqrt(sum(m^2 w)) at the LM point (at the posterior mean if LM failed);
   e_lm: the LM point's e.

Catalogue combination (docs/decisions.md#catalogue-combination): w = e_err^-2, e = (wL eL + wE eE) / (wL + wE),
e_err = (wL + wE)^-1/2, s2n = sqrt(s2nL^2 + s2nE^2); e_lm, T, T_err, F, F_err, acceptance are
NaN; flags are OR-ed.
"""

from __future__ import annotations

import functools
import logging
from typing import Any

import numpy as np

from shapecube.errors import ConfigError
from shapecube.fit.catcomb import catcomb
from shapecube.fit.config import (
    _OUTPUT_KEYS_F,
    FIT_METHODS,
    FLAG_BAD_INPUT,
    FLAG_LM_COV_BAD,
    FLAG_LM_FAILED,
    FLAG_LOW_ACCEPTANCE,
    FLAG_MCMC_FAILED,
    FLAG_NONFINITE,
    FLAG_PSF_FAILED,
    FLAG_STUCK_WALKERS,
    FitConfig,
    _default_surveys,
    make_stampset,
    mcmc_stream,
    stamp_ok,
)
from shapecube.fit.lm import _lm_on_stampset, _project, start_point
from shapecube.fit.mcmc import run_mcmc
from shapecube.fit.psf import PSF_PARAMS, fitter_psf, packed_mixture, psf_sampling, star_image
from shapecube.schema import METHODS
from shapecube.sim.seeds import galaxy_rng

__all__ = ["fit_galaxies", "fit_one", "galaxy_psfs", "moments_start", "psf_outputs", "star_stream"]

log = logging.getLogger(__name__)


def _empty_result(flags):
    r = {k: np.nan for k in _OUTPUT_KEYS_F}
    r["e"] = np.full(2, np.nan)
    r["e_lm"] = np.full(2, np.nan)
    r["fit_flags"] = int(flags)
    r["lm_params"] = np.full(6, np.nan)
    r["lm_cov"] = np.full((6, 6), np.nan)
    r["chain"] = None
    return r


def fit_one(images: dict, weights: dict, e_start, galaxy_index: int, seed: int,
            method: str, config: FitConfig | None = None, surveys: dict | None = None,
            return_chain: bool = False, psfs: dict | None = None, wcs: dict | None = None) -> dict[str, Any]:
    """LM + MCMC fit of one galaxy's stamps (``images``: {survey: 2-D}); ``method`` names the MCMC
    stream ("lsst", "euclid", "jointpix"); ``psfs``: {survey: ``PsfMixture``} the model
    convolves with (default: each survey's round Gaussian of ``psf_sigma``), in each survey's
    pixel frame; ``wcs``: None or {survey: (theta, assumed offset)}, each frame's known WCS
    (``make_stampset``: the galaxy's centre and e are then in the sky frame); ``e_start``: the
    start's ellipticity (None: the stamps' adaptive moments, :func:`moments_start`). Never raises
    for bad data: returns flags and NaNs. Keys: e (2,), e_err, e_lm (2,), s2n, T, T_err, F,
    F_err, acceptance, fit_flags, lm_params, lm_cov, chain ((nsteps, nwalkers, 6) if
    return_chain else None)."""
    config = config or FitConfig()
    surveys = _default_surveys(surveys)
    if not all(stamp_ok(images[n], weights[n]) for n in images):
        return _empty_result(FLAG_BAD_INPUT)
    if psfs is not None and any(psfs[n].flags for n in images):
        return _empty_result(FLAG_PSF_FAILED)
    if e_start is None:
        e_start = moments_start(images, surveys, None if wcs is None else {n: wcs[n][0] for n in images})
    ss = make_stampset(images, weights, surveys, config, psfs=psfs,
                       wcs=None if wcs is None else {n: wcs[n] for n in images})
    guess = start_point(ss, e_start)
    params, cov, flags = _lm_on_stampset(ss, guess, config)
    out = _empty_result(flags)
    out["lm_params"] = params
    out["lm_cov"] = cov
    if flags & FLAG_LM_FAILED:
        centre, mcov = _project(guess, ss.prior)[0], None
    else:
        centre = params
        mcov = None if flags & FLAG_LM_COV_BAD else cov
        out["e_lm"] = params[2:4].copy()
    rng = galaxy_rng(seed, int(galaxy_index), mcmc_stream(method, config.repeat))
    try:
        chain, acc = run_mcmc(ss, centre, mcov, rng, config)
    except Exception as exc:  # noqa: BLE001 - a failed fit is flagged, never kills the batch
        log.warning("MCMC of galaxy %s (%s) failed: %r", galaxy_index, method, exc)
        out["fit_flags"] |= FLAG_MCMC_FAILED
        return out
    flat = chain.reshape(-1, 6)
    out["e"] = flat[:, 2:4].mean(axis=0)
    thinned = chain[:: config.thin].reshape(-1, 6)
    out["e_err"] = float(np.std(np.hypot(thinned[:, 2], thinned[:, 3])))
    out["T"] = float(flat[:, 4].mean())
    out["T_err"] = float(flat[:, 4].std())
    out["F"] = float(flat[:, 5].mean())
    out["F_err"] = float(flat[:, 5].std())
    out["acceptance"] = float(acc.mean())
    best = params if not (flags & FLAG_LM_FAILED) else flat.mean(axis=0)
    out["s2n"] = ss.s2n(best)
    if out["acceptance"] < config.min_acceptance:
        out["fit_flags"] |= FLAG_LOW_ACCEPTANCE
    if np.any(acc == 0):
        out["fit_flags"] |= FLAG_STUCK_WALKERS
    vals = [out["e_err"], out["T"], out["F"], *out["e"]]
    if not np.all(np.isfinite(vals)):
        out["fit_flags"] |= FLAG_NONFINITE
    if return_chain:
        out["chain"] = chain
    return out


def moments_start(images: dict, surveys: dict, rotations: dict | None = None) -> np.ndarray:
    """A start ellipticity a pipeline can use (``FitConfig.start = "moments"``): the mean over the
    stamps of the observed (PSF-convolved) shape g of their adaptive moments (GalSim HSM, as
    ngmix's guessers start from), clipped to |e| <= 0.99 by the start point; (0, 0) where HSM
    fails on every stamp. Biased round by the PSF, which LM then removes. ``rotations``: None or
    {survey: theta}, the angle of each frame's pixel grid against the sky (rad): the shape
    measured in the frame is turned into the sky's, g_sky = g_frame exp(2 i theta)."""
    import galsim

    shapes = []
    for name, image in images.items():
        im = galsim.ImageD(np.ascontiguousarray(image, dtype=np.float64), scale=surveys[name].pixel_scale)
        res = im.FindAdaptiveMom(strict=False)
        if res.moments_status == 0:
            g = complex(res.observed_shape.g1, res.observed_shape.g2)
            if rotations is not None:
                g *= np.exp(2j * float(rotations[name]))
            shapes.append((g.real, g.imag))
    return np.mean(shapes, axis=0) if shapes else np.zeros(2)


@functools.lru_cache(maxsize=512)
def _noiseless_psf(survey, fwhm, ngauss: int, oversample: int):
    return fitter_psf(survey, fwhm, ngauss, oversample)


@functools.lru_cache(maxsize=64)
def _psf_image(survey, fwhm, oversample: int):
    """``sim.psf.psf_image`` once per distinct PSF in a process (float32, what the cube stores)."""
    from shapecube.sim.psf import psf_image

    return psf_image(survey, fwhm, oversample=oversample).astype(np.float32)


def star_stream(survey: str) -> str:
    """Name of the random stream of a galaxy's PSF star in ``survey`` (``FitConfig.psf_s2n``)."""
    return f"psf_star:{survey}"


def _star(name, survey, fwhm, galaxy_index, seed, config):
    """The noisy star of galaxy ``galaxy_index`` in survey ``name`` (float64): the true PSF image
    plus noise from the galaxy's own stream, so any chunking draws the same star."""
    from shapecube.sim.psf import psf_image

    rng = galaxy_rng(seed, galaxy_index, star_stream(name))
    return star_image(psf_image(survey, fwhm, oversample=psf_sampling(survey, config.psf_oversample)),
                      config.psf_s2n, rng)


def galaxy_psfs(surveys: dict, psf_fwhm: dict | None, g: int, galaxy_index: int, seed: int,
                config: FitConfig) -> dict:
    """{survey: (PsfMixture, quality)} of galaxy ``g`` of a batch (``shapecube.fit.psf.fitter_psf``):
    its PSF of FWHM ``psf_fwhm[survey][g]`` (None: the survey's nominal). Noiseless
    (``config.psf_s2n`` = 0): fitted once per distinct PSF in a process (cached). From a noisy
    star (psf_s2n > 0): fitted per galaxy and survey, the star's noise drawn from
    ``galaxy_rng(seed, galaxy_index, star_stream(survey))`` (independent of ``config.repeat``:
    the star is data, like the stamps' noise)."""
    out = {}
    for name in ("lsst", "euclid"):
        fwhm = None if psf_fwhm is None or psf_fwhm.get(name) is None else float(psf_fwhm[name][g])
        if config.psf_s2n > 0:
            rng = galaxy_rng(seed, galaxy_index, star_stream(name))
            out[name] = fitter_psf(surveys[name], fwhm, config.psf_ngauss, config.psf_oversample,
                                   s2n=config.psf_s2n, rng=rng)
        else:
            out[name] = _noiseless_psf(surveys[name], fwhm, config.psf_ngauss, config.psf_oversample)
    return out


def psf_outputs(n: int, ngauss: int) -> dict:
    """The per-galaxy PSF record of a batch with a fitted mixture (``schema.psf_fit_variables``), NaN-filled."""
    out = {}
    for name in ("lsst", "euclid"):
        out[f"psf_model_{name}"] = np.full((n, ngauss, len(PSF_PARAMS)), np.nan)
        out[f"psf_flags_{name}"] = np.zeros(n, dtype=np.int32)
        out[f"psf_residual_{name}"] = np.full(n, np.nan)
        out[f"psf_T_err_{name}"] = np.full(n, np.nan)
        out[f"psf_e_err_{name}"] = np.full((n, 2), np.nan)
    return out


def batch_results(n: int) -> dict:
    """A batch's per-method result arrays (``fit_galaxies``'s), NaN-filled, flags 0."""
    nm = len(METHODS)
    res = {"e": np.full((n, nm, 2), np.nan), "e_lm": np.full((n, nm, 2), np.nan),
           "fit_flags": np.zeros((n, nm), dtype=np.int32)}
    for k in _OUTPUT_KEYS_F:
        res[k] = np.full((n, nm), np.nan)
    return res


def psf_records(n: int, config: FitConfig, surveys: dict) -> dict:
    """A batch's PSF record arrays for ``config`` (NaN-filled): ``psf_outputs`` with a fitted
    mixture, and the PSF images with ``psf_images``; empty for the exact Gaussian."""
    out = psf_outputs(n, config.psf_ngauss) if config.psf_ngauss else {}
    if config.psf_images:
        for s in ("lsst", "euclid"):
            side = surveys[s].stamp_size * psf_sampling(surveys[s], config.psf_oversample)
            out[f"psf_image_{s}"] = np.full((n, side, side), np.nan, dtype=np.float32)
    return out


def recorded_psfs(res: dict, g: int, surveys: dict, psf_fwhm: dict | None, galaxy_index: int, seed: int,
                  config: FitConfig) -> dict:
    """Galaxy ``g``'s PSF models ({survey: PsfMixture}, ``galaxy_psfs``), their record (with a
    fitted mixture) written into row g of ``res`` (``psf_records``)."""
    models = galaxy_psfs(surveys, psf_fwhm, g, galaxy_index, seed, config)
    if config.psf_ngauss:
        for s, (mix, (flags, resid, t_err, e_err)) in models.items():
            res[f"psf_model_{s}"][g] = packed_mixture(mix, config.psf_ngauss)
            res[f"psf_flags_{s}"][g] = flags
            res[f"psf_residual_{s}"][g] = resid
            res[f"psf_T_err_{s}"][g] = t_err
            res[f"psf_e_err_{s}"][g] = e_err
            if config.psf_images:
                fwhm = None if psf_fwhm is None else float(psf_fwhm[s][g])
                if config.psf_s2n > 0:  # the star the mixture was fitted to (redrawn from its stream)
                    res[f"psf_image_{s}"][g] = _star(s, surveys[s], fwhm, galaxy_index, seed, config)
                else:
                    res[f"psf_image_{s}"][g] = _psf_image(surveys[s], fwhm, psf_sampling(surveys[s], config.psf_oversample))
    return {s: m[0] for s, m in models.items()}


# --- batch ----------------------------------------------------------------------------------------
def _check_batch(images, weights, e_start, galaxy_index, surveys):
    for name in ("lsst", "euclid"):
        if name not in images or name not in weights:
            raise ConfigError(f"fit_galaxies: images and weights need a {name!r} entry")
        if name not in surveys:
            raise ConfigError(f"fit_galaxies: surveys needs a {name!r} entry")
    n = None
    for name in ("lsst", "euclid"):
        im = np.asarray(images[name])
        wt = np.asarray(weights[name])
        N = surveys[name].stamp_size
        if im.ndim != 3 or im.shape[1:] != (N, N):
            raise ConfigError(f"fit_galaxies: images[{name!r}] must have shape (n, {N}, {N}), got {im.shape}")
        if wt.shape != im.shape:
            raise ConfigError(f"fit_galaxies: weights[{name!r}] shape {wt.shape} != images shape {im.shape}")
        if n is None:
            n = im.shape[0]
        elif im.shape[0] != n:
            raise ConfigError(f"fit_galaxies: lsst and euclid hold different numbers of galaxies "
                              f"({n} vs {im.shape[0]})")
    e_start = np.asarray(e_start, dtype=np.float64)
    if e_start.shape != (n, 2):
        raise ConfigError(f"fit_galaxies: e_start must have shape ({n}, 2), got {e_start.shape}")
    galaxy_index = np.asarray(galaxy_index)
    if galaxy_index.shape != (n,) or not np.issubdtype(galaxy_index.dtype, np.integer):
        raise ConfigError(f"fit_galaxies: galaxy_index must be an integer array of shape ({n},), "
                          f"got {galaxy_index.dtype} {galaxy_index.shape}")
    return n, e_start, galaxy_index


def fit_galaxies(images: dict[str, np.ndarray], weights: dict[str, np.ndarray], e_start: np.ndarray,
                 galaxy_index: np.ndarray, seed: int, config: FitConfig | None = None,
                 surveys: dict | None = None, return_chains: bool = False,
                 progress: bool = False, psf_fwhm: dict | None = None,
                 wcs: dict | None = None) -> dict[str, np.ndarray]:
    """images/weights: {"lsst": (n, 32, 32), "euclid": (n, 64, 64)} float arrays; e_start: (n, 2)
    true lensed e; galaxy_index: (n,) int global galaxy indices (for seeds); surveys default
    {"lsst": LSST, "euclid": EUCLID}.
    Returns arrays with method axis in METHODS order: "e" (n,4,2), "e_err" (n,4), "e_lm" (n,4,2),
    "s2n" (n,4), "T","T_err","F","F_err","acceptance" (n,4) float64, "fit_flags" (n,4) int32.
    If return_chains: also "chains": {method: (n, nsteps, nwalkers, 6)} for lsst, euclid,
    jointpix. Shapes/inconsistent inputs raise ConfigError before any fit; per-galaxy bad data
    (NaN pixels, zero weights) are flagged FLAG_BAD_INPUT with NaN outputs.
    psf_fwhm: {survey: (n,) total PSF FWHM of each galaxy (arcsec), the truth's ``psf_fwhm_S``}
    (None: every galaxy has the survey's nominal PSF). The fits convolve with the PSF model of
    ``config.psf_ngauss`` (``galaxy_psfs``); with a fitted mixture (psf_ngauss >= 1) the result
    also holds each galaxy's PSF record (``psf_outputs``), and a PSF that could not be fitted
    flags the methods that use its survey FLAG_PSF_FAILED (NaN outputs, never another PSF).
    ``config.start = "moments"``: e_start is ignored, the fits start from ``moments_start``.
    wcs: None (every frame aligned with the sky, the galaxy at the stamp centres) or {survey:
    (theta (n,), offset (n, 2))}, each galaxy's frame rotation (rad) and the offset the fitter
    assumes (arcsec; the truth's ``wcs_rotation_S``, ``wcs_assumed_offset_S``): the fits then go
    through those Jacobians (``make_stampset``), e in the sky frame.
    """
    config = config or FitConfig()
    if not isinstance(config, FitConfig):
        raise ConfigError(f"fit_galaxies: config must be a FitConfig, got {type(config).__name__}")
    surveys = _default_surveys(surveys)
    n, e_start, galaxy_index = _check_batch(images, weights, e_start, galaxy_index, surveys)
    res = {**batch_results(n), **psf_records(n, config, surveys)}
    chains = None
    if return_chains:
        chains = {m: np.full((n, config.nsteps, config.nwalkers, 6), np.nan) for m in FIT_METHODS}
    it = range(n)
    if progress:
        try:
            from tqdm.auto import tqdm

            it = tqdm(it, desc="fit", unit="gal")
        except ImportError:  # pragma: no cover
            pass
    mi = {m: METHODS.index(m) for m in METHODS}
    for g in it:
        # the exact Gaussian of psf_ngauss = 0 is the round PSF of psf_sigma itself at the nominal
        # size (bit for bit), so every configuration goes through the same PSF models
        psfs = recorded_psfs(res, g, surveys, psf_fwhm, int(galaxy_index[g]), seed, config)
        start = None if config.start == "moments" else e_start[g]
        for method, names in FIT_METHODS.items():
            ims = {s: images[s][g] for s in names}
            wts = {s: weights[s][g] for s in names}
            frames = None if wcs is None else {s: (float(wcs[s][0][g]), wcs[s][1][g]) for s in names}
            r = fit_one(ims, wts, start, int(galaxy_index[g]), seed, method, config,
                        surveys, return_chain=return_chains, psfs=psfs, wcs=frames)
            j = mi[method]
            res["e"][g, j] = r["e"]
            res["e_lm"][g, j] = r["e_lm"]
            res["fit_flags"][g, j] = r["fit_flags"]
            for k in _OUTPUT_KEYS_F:
                res[k][g, j] = r[k]
            if return_chains and r["chain"] is not None:
                chains[method][g] = r["chain"]
        jl, je, jc = mi["lsst"], mi["euclid"], mi["catcomb"]
        e, err, s2n = catcomb(res["e"][g, jl], res["e_err"][g, jl], res["s2n"][g, jl],
                              res["e"][g, je], res["e_err"][g, je], res["s2n"][g, je])
        res["e"][g, jc] = e
        res["e_err"][g, jc] = err
        res["s2n"][g, jc] = s2n
        res["fit_flags"][g, jc] = res["fit_flags"][g, jl] | res["fit_flags"][g, je]
    if return_chains:
        res["chains"] = chains
    return res
