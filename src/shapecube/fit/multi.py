"""Group (multi-object) fits (docs/decisions.md#multi-object): K exp galaxies fitted at once to
the stamps of a blend, LM then MCMC, for LSST alone, Euclid alone and the joint-pixel fit, and
the catalogue combination of the two single-survey group fits, per object.

Model: the sum over the K objects of the single-object model (``gmix.models``; parameters
(c1, c2, e1, e2, T, F) per object, 6 K in all, object k in entries 6k ... 6k + 5), each
convolved with the stamp's PSF mixture and mapped through its Jacobian
(``gmix.multi``); log-likelihood -chi^2 / 2 over every stamp of the fit. Prior: the product of
the single-object prior (``gmix.prior.Prior``) over the objects, object k's centre prior
Normal(start_k, sigma_c) (about its start position, not the stamp centre). K = 1 with its start
at the stamp centre is the single-object fit, number for number (tested).

Per fit (``fit_group_method``):

1. Start (``group_start``): centres at the given start positions; e at the given values (or 0),
   clipped to |e| <= 0.99; T and F from each object's share of the stamps, every pixel given to
   its nearest start (a Voronoi split): F = the share's pixel sum times the pixel area (at least
   its noise level), T = the share's second moment about the start less the PSF's T, both the
   means over the fit's stamps, T clipped as the single-object start (``fit.lm.start_point``).
   Given T or F starts are used as they are.
2. LM (``group_lm``): scipy least_squares (method "lm") on sqrt(w) (d - m) and each object's
   prior residuals (``Prior.lm_residuals`` of its block, centre about its start: projection onto
   the hard prior with a penalty, as ``fit.lm``), at most lm_max_nfev x K evaluations (each
   Jacobian costs 6 K + 1). Covariance (J^T J)^-1 from the central-difference Jacobian at the
   optimum (``fit.lm``'s steps, per object).
3. MCMC (``fit.mcmc.run_mcmc`` on the ``GroupSet``): the ensemble sampler of ``config.sampler``
   (emcee or stretch; stretch-da runs as stretch) on 6 K dimensions with
   ``group_nwalkers(config.nwalkers, K)`` walkers (>= WALKERS_PER_DIM x 6 K), from
   Normal(LM point, LM covariance); the random stream ``"group:" + mcmc_stream(method)`` of the
   group's index.
4. Per object, the outputs of ``fit.batch.fit_one``: e (posterior mean), e_err (std of |e| of the
   thinned chain), e_lm, s2n (``GroupSet.s2n``: the neighbours' models subtracted), T, T_err, F,
   F_err, acceptance (the group's), fit_flags, lm_params (6,), lm_cov (the object's 6 x 6 block
   of the group's covariance), chain (nsteps, nwalkers, 6) if asked; plus "centre" (the posterior
   mean (c1, c2)).

Flags (``fit.config``): FLAG_GROUP_TOO_LARGE for every object of a group of K > K_MAX (not
fitted, NaN; the group is never dropped); FLAG_GROUP_FAILED on every object of a group whose fit
failed as a whole (with the reason's bit: BAD_INPUT, PSF_FAILED, LM_FAILED, MCMC_FAILED,
NONFINITE); group-level bits (LM_COV_BAD, LOW_ACCEPTANCE, STUCK_WALKERS) on every object;
LM_AT_BOUND, NONFINITE and FLAG_CENTRE_WANDERED (the LM or posterior-mean centre further than
WANDER_MAX from the start) per object. catcomb: per object, ``fit.catcomb.catcomb`` of its LSST
and Euclid group fits, flags OR-ed.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from shapecube.errors import ConfigError
from shapecube.fit.catcomb import catcomb
from shapecube.fit.config import (
    _OUTPUT_KEYS_F,
    E_MAX_LM,
    E_MAX_START,
    FIT_METHODS,
    FLAG_BAD_INPUT,
    FLAG_CENTRE_WANDERED,
    FLAG_GROUP_FAILED,
    FLAG_GROUP_TOO_LARGE,
    FLAG_LM_AT_BOUND,
    FLAG_LM_COV_BAD,
    FLAG_LM_FAILED,
    FLAG_LOW_ACCEPTANCE,
    FLAG_MCMC_FAILED,
    FLAG_NONFINITE,
    FLAG_PSF_FAILED,
    FLAG_STUCK_WALKERS,
    LM_PENALTY,
    T_START_FLOOR_PIXELS,
    T_START_MAX,
    FitConfig,
    _default_surveys,
    mcmc_stream,
    stamp_ok,
)
from shapecube.fit.gmix.models import pixel_coords
from shapecube.fit.gmix.multi import NPAR
from shapecube.fit.gmix.stamps import GroupSet, StampSet
from shapecube.fit.mcmc import run_mcmc
from shapecube.schema import METHODS
from shapecube.sim.seeds import galaxy_rng

__all__ = ["K_MAX", "WALKERS_PER_DIM", "WANDER_MAX", "fit_group", "fit_group_method", "group_arrays",
           "group_lm", "group_nwalkers", "group_stampset", "group_start"]

log = logging.getLogger("shapecube.fit")

#: the most objects of one group fit (docs/decisions.md#multi-object: the sampler is tested at
#: 6 K_MAX = 18 dimensions; its cost grows ~K^2); larger groups are flagged, not fitted
K_MAX = 3
#: an object whose fitted centre is further than this from its start (arcsec) is flagged
#: FLAG_CENTRE_WANDERED: its start was wrong, or it swapped places or merged with a neighbour
WANDER_MAX = 0.5
#: the group fit's walkers per dimension (at least; the affine-invariant stretch move needs
#: more walkers than 2 x ndim, docs/decisions.md#multi-object)
WALKERS_PER_DIM = 3


def group_nwalkers(nwalkers: int, nobj: int) -> int:
    """The walkers of a group fit of nobj objects: config's ``nwalkers`` or WALKERS_PER_DIM x 6 K,
    whichever is more (even: the red-blue halves)."""
    n = max(int(nwalkers), WALKERS_PER_DIM * NPAR * int(nobj))
    return n + (n % 2)


def group_stampset(images: dict, weights: dict, surveys: dict, psfs: dict, starts, config: FitConfig,
                   jacobians: dict | None = None) -> GroupSet:
    """The ``GroupSet`` of one group's stamps for the surveys named in ``images`` (dict order):
    each survey's PSF ``psfs[name]`` (a ``PsfMixture`` in the sky frame; None: the survey's round
    Gaussian of ``psf_sigma``), its Jacobian ``jacobians[name]`` ((J, o) or None, as
    ``StampSet``'s) and the K start positions ``starts`` ((K, 2) arcsec, sky frame)."""
    from shapecube.fit.gmix.psfmix import PsfMixture

    names = list(images)
    psfs = psfs or {}
    mix = [PsfMixture.gaussian(surveys[n].psf_sigma) if psfs.get(n) is None else psfs[n] for n in names]
    jac = None if jacobians is None else [jacobians.get(n) for n in names]
    ss = StampSet([images[n] for n in names], [weights[n] for n in names],
                  [surveys[n].pixel_scale for n in names], psfs=mix, model=config.model,
                  pixel_response=config.pixel_response, jacobians=jac)
    return GroupSet(ss, starts)


def _sky_coords(ss: StampSet, s: int):
    """(x, y) sky coordinates (arcsec) of stamp s's pixel centres, each (ny, nx)."""
    ny, nx = ss.shapes[s]
    from shapecube.fit.gmix.mixture import G_J, G_JAC, G_JO

    g = ss.geoms[s]
    if g[G_JAC] != 0.0:
        J = g[G_J:G_J + 4].reshape(2, 2)
        px = np.arange(nx) - 0.5 * (nx - 1)
        py = np.arange(ny) - 0.5 * (ny - 1)
        return (g[G_JO] + J[0, 0] * px[None, :] + J[0, 1] * py[:, None],
                g[G_JO + 1] + J[1, 0] * px[None, :] + J[1, 1] * py[:, None])
    h = ss.pixel_scales[s]
    x, y = pixel_coords(nx, h), pixel_coords(ny, h)
    return np.broadcast_to(x[None, :], (ny, nx)), np.broadcast_to(y[:, None], (ny, nx))


def group_start(gs: GroupSet, e_start=None, T_start=None, F_start=None) -> np.ndarray:
    """The LM start (6 K,) of a group (module docstring, step 1). e_start, T_start, F_start:
    optional (K, 2), (K,), (K,) starts (NaN entries, or None, estimated). For K = 1 and a start at
    the stamp centre the estimates are ``fit.lm.start_point``'s."""
    K = gs.nobj
    e = np.zeros((K, 2)) if e_start is None else np.array(e_start, dtype=np.float64).reshape(K, 2)
    e[~np.all(np.isfinite(e), axis=1)] = 0.0
    for k in range(K):
        emod = math.hypot(e[k, 0], e[k, 1])
        if emod > E_MAX_START:
            e[k] *= E_MAX_START / emod
    ss = gs.stamps
    Fs = np.empty((len(ss.shapes), K))
    Ts = np.empty((len(ss.shapes), K))
    floors = []
    for s, (ny, nx) in enumerate(ss.shapes):
        h = ss.pixel_scales[s]
        sl = slice(ss.offsets[s], ss.offsets[s + 1])
        d = ss.data[sl].reshape(ny, nx)
        w = ss.wts[sl].reshape(ny, nx)
        area = h * h
        with np.errstate(divide="ignore"):
            var = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
        x, y = _sky_coords(ss, s)
        r2 = np.stack([(x - gs.starts[k, 0]) ** 2 + (y - gs.starts[k, 1]) ** 2 for k in range(K)])
        owner = np.argmin(r2, axis=0)
        for k in range(K):
            dk = d if K == 1 else np.where(owner == k, d, 0.0)
            vk = var if K == 1 else np.where(owner == k, var, 0.0)
            flux = float(dk.sum()) * area
            fnoise = area * math.sqrt(float(vk.sum()))
            tsum = float(dk.sum())
            t_obs = float((dk * r2[k]).sum()) / tsum if tsum > 0 else np.nan
            T = t_obs - ss.psf_T[s]
            if not np.isfinite(T):
                T = ss.psf_T[s]
            Fs[s, k] = max(flux, fnoise, 1e-12)
            Ts[s, k] = T
        floors.append(T_START_FLOOR_PIXELS * area)
    T = np.array([min(max(float(np.mean(Ts[:, k])), max(floors)), T_START_MAX) for k in range(K)])
    F = np.array([float(np.mean(Fs[:, k])) for k in range(K)])
    for given, est in ((T_start, T), (F_start, F)):
        if given is not None:
            g = np.asarray(given, dtype=np.float64).reshape(K)
            est[np.isfinite(g)] = g[np.isfinite(g)]
    p = np.empty((K, NPAR))
    p[:, 0:2] = gs.starts
    p[:, 2:4] = e
    p[:, 4] = T
    p[:, 5] = F
    return p.ravel()


def _shift(p, starts, sign):
    """p (6 K,) with each object's centre moved by sign x its start (a copy)."""
    q = np.array(p, dtype=np.float64).reshape(-1, NPAR)
    q[:, :2] += sign * starts
    return q.ravel()


def _project(p, gs: GroupSet):
    """Per object ``Prior.project`` (centre about its start): (q (6 K,), at_bound (K,) bool)."""
    rel = _shift(p, gs.starts, -1.0).reshape(-1, NPAR)
    q = np.empty_like(rel)
    bound = np.zeros(gs.nobj, dtype=bool)
    for k in range(gs.nobj):
        q[k], de, dT, dF = gs.prior.project(rel[k], E_MAX_LM)
        bound[k] = de > 0 or dT > 0 or dF > 0
    return _shift(q.ravel(), gs.starts, 1.0), bound


def _lm_residuals(gs: GroupSet):
    npix = gs.npix
    K = gs.nobj
    prior = gs.prior
    out = np.empty(npix + 5 * K)
    q = np.empty(NPAR * K)

    def fun(p):
        if not np.all(np.isfinite(p)):
            out[:] = 1e100
            return out.copy()
        for k in range(K):
            rel = p[NPAR * k: NPAR * (k + 1)].copy()
            rel[:2] -= gs.starts[k]
            qk = prior.lm_residuals(rel, E_MAX_LM, LM_PENALTY, out[npix + 5 * k: npix + 5 * (k + 1)])
            qk[:2] += gs.starts[k]
            q[NPAR * k: NPAR * (k + 1)] = qk
        gs.residuals(q, out)
        if not np.all(np.isfinite(out[:npix])):
            out[:npix] = 1e100
        return out.copy()

    return fun


def _jacobian(gs: GroupSet, p):
    """Central-difference Jacobian of [sqrt(w)(d - m), (c_k - start_k) / sigma_c] at p (inside
    the support): ``fit.lm``'s steps and guards, per object."""
    npix = gs.npix
    K = gs.nobj
    J = np.zeros((npix + 2 * K, NPAR * K))
    e_max = gs.prior.e_max
    for k in range(K):
        b = NPAR * k
        steps = np.array([1e-5, 1e-5, 1e-6, 1e-6, 1e-6 * max(p[b + 4], 1e-3), 1e-6 * max(p[b + 5], 1e-12)])
        for i in range(NPAR):
            pp = p.copy()
            pm = p.copy()
            pp[b + i] += steps[i]
            pm[b + i] -= steps[i]
            if i == 4 and pm[b + 4] < 0:  # one-sided at the T = 0 boundary
                pm[b + 4] = p[b + 4]
            if i in (2, 3):
                for v in (pp, pm):  # stay inside the disk
                    emod = math.hypot(v[b + 2], v[b + 3])
                    if emod >= e_max:
                        v[b + 2: b + 4] *= e_max * (1 - 1e-12) / emod
            J[:npix, b + i] = (gs.residuals(pp) - gs.residuals(pm)) / (pp[b + i] - pm[b + i])
        J[npix + 2 * k, b] = gs.prior.centre_jacobian()
        J[npix + 2 * k + 1, b + 1] = gs.prior.centre_jacobian()
    return J


def group_lm(gs: GroupSet, guess, config: FitConfig):
    """(params (6 K,), cov (6 K, 6 K), flags (K,) int) of the group's LM fit from ``guess``
    (module docstring, step 2): NaN and FLAG_LM_FAILED for every object on failure,
    FLAG_LM_AT_BOUND per object, FLAG_LM_COV_BAD for every object."""
    from scipy.optimize import least_squares

    K = gs.nobj
    n = NPAR * K
    flags = np.zeros(K, dtype=np.int64)
    fun = _lm_residuals(gs)
    try:
        res = least_squares(fun, np.asarray(guess, dtype=np.float64), method="lm", x_scale="jac",
                            ftol=config.lm_ftol, xtol=config.lm_xtol, gtol=1e-12,
                            max_nfev=config.lm_max_nfev * K)
        x = res.x
        ok = bool(res.status > 0) and bool(np.all(np.isfinite(x))) and bool(np.isfinite(res.cost))
        ok = ok and res.cost < 1e90
    except Exception as exc:  # noqa: BLE001 - a failed fit is flagged, never kills the batch
        log.warning("group LM raised %r", exc)
        ok = False
    if not ok:
        return np.full(n, np.nan), np.full((n, n), np.nan), np.full(K, FLAG_LM_FAILED, dtype=np.int64)
    q, bound = _project(x, gs)
    flags[bound] |= FLAG_LM_AT_BOUND
    e_max = gs.prior.e_max
    for k in range(K):  # keep every object strictly inside the disk
        b = NPAR * k
        emod = math.hypot(q[b + 2], q[b + 3])
        if emod >= e_max - 1e-9:
            q[b + 2: b + 4] *= e_max * (1.0 - 1e-6) / emod
    cov = np.full((n, n), np.nan)
    try:
        J = _jacobian(gs, q)
        cov = np.linalg.inv(J.T @ J)
        cov = 0.5 * (cov + cov.T)
        np.linalg.cholesky(cov)
        if not np.all(np.isfinite(cov)):
            raise np.linalg.LinAlgError("non-finite covariance")
    except (np.linalg.LinAlgError, ValueError):
        flags |= FLAG_LM_COV_BAD
        cov = np.full((n, n), np.nan)
    return q, cov, flags


def _empty_object(flags):
    r = {k: np.nan for k in _OUTPUT_KEYS_F}
    r["e"] = np.full(2, np.nan)
    r["e_lm"] = np.full(2, np.nan)
    r["centre"] = np.full(2, np.nan)
    r["fit_flags"] = int(flags)
    r["lm_params"] = np.full(NPAR, np.nan)
    r["lm_cov"] = np.full((NPAR, NPAR), np.nan)
    r["chain"] = None
    return r


def _check_starts(starts):
    starts = np.array(starts, dtype=np.float64)
    if starts.ndim != 2 or starts.shape[1] != 2 or starts.shape[0] < 1:
        raise ConfigError(f"fit_group: starts must have shape (K, 2) with K >= 1, got {starts.shape}")
    if not np.all(np.isfinite(starts)):
        raise ConfigError("fit_group: starts must be finite (arcsec from the stamp centre)")
    return starts


def fit_group_method(images: dict, weights: dict, surveys: dict, psfs: dict | None, starts,
                     config: FitConfig, seed: int, group_index: int, method: str,
                     jacobians: dict | None = None, e_start=None, T_start=None, F_start=None,
                     return_chain: bool = False) -> list[dict]:
    """LM + MCMC group fit of the stamps ``images`` ({survey: 2-D}, the surveys of one pixel fit)
    with K objects from ``starts`` ((K, 2) arcsec); ``method`` names the MCMC stream. Returns a
    list of K per-object dicts (module docstring, step 4). Never raises for bad data: flags and
    NaN (K > K_MAX included)."""
    starts = _check_starts(starts)
    K = starts.shape[0]
    if K > K_MAX:
        return [_empty_object(FLAG_GROUP_TOO_LARGE) for _ in range(K)]
    if not all(stamp_ok(images[n], weights[n]) for n in images):
        return [_empty_object(FLAG_BAD_INPUT | FLAG_GROUP_FAILED) for _ in range(K)]
    if psfs is not None and any(psfs.get(n) is not None and psfs[n].flags for n in images):
        return [_empty_object(FLAG_PSF_FAILED | FLAG_GROUP_FAILED) for _ in range(K)]
    gs = group_stampset(images, weights, surveys, psfs, starts, config, jacobians)
    guess = group_start(gs, e_start, T_start, F_start)
    params, cov, lm_flags = group_lm(gs, guess, config)
    failed = bool(lm_flags[0] & FLAG_LM_FAILED)
    outs = [_empty_object(int(f) | (FLAG_GROUP_FAILED if failed else 0)) for f in lm_flags]
    for k, o in enumerate(outs):
        o["lm_params"] = params[NPAR * k: NPAR * (k + 1)].copy()
        o["lm_cov"] = cov[NPAR * k: NPAR * (k + 1), NPAR * k: NPAR * (k + 1)].copy()
        if not failed:
            o["e_lm"] = params[NPAR * k + 2: NPAR * k + 4].copy()
    if failed:
        centre, mcov = _project(guess, gs)[0], None
    else:
        centre = params
        mcov = None if lm_flags[0] & FLAG_LM_COV_BAD else cov
    cfg = config.replace(nwalkers=group_nwalkers(config.nwalkers, K))
    rng = galaxy_rng(seed, int(group_index), "group:" + mcmc_stream(method, config.repeat))
    try:
        chain, acc = run_mcmc(gs, centre, mcov, rng, cfg)
    except Exception as exc:  # noqa: BLE001 - a failed fit is flagged, never kills the batch
        log.warning("MCMC of group %s (%s) failed: %r", group_index, method, exc)
        for o in outs:
            o["fit_flags"] |= FLAG_MCMC_FAILED | FLAG_GROUP_FAILED
        return outs
    best = params if not failed else chain.reshape(-1, NPAR * K).mean(axis=0)
    s2n = gs.s2n(best)
    group_bits = 0
    if float(acc.mean()) < config.min_acceptance:
        group_bits |= FLAG_LOW_ACCEPTANCE
    if np.any(acc == 0):
        group_bits |= FLAG_STUCK_WALKERS
    for k, o in enumerate(outs):
        ck = chain[:, :, NPAR * k: NPAR * (k + 1)]
        flat = ck.reshape(-1, NPAR)
        o["e"] = flat[:, 2:4].mean(axis=0)
        o["centre"] = flat[:, 0:2].mean(axis=0)
        thinned = ck[:: config.thin].reshape(-1, NPAR)
        o["e_err"] = float(np.std(np.hypot(thinned[:, 2], thinned[:, 3])))
        o["T"] = float(flat[:, 4].mean())
        o["T_err"] = float(flat[:, 4].std())
        o["F"] = float(flat[:, 5].mean())
        o["F_err"] = float(flat[:, 5].std())
        o["acceptance"] = float(acc.mean())
        o["s2n"] = float(s2n[k])
        o["fit_flags"] |= group_bits
        vals = [o["e_err"], o["T"], o["F"], *o["e"]]
        if not np.all(np.isfinite(vals)):
            o["fit_flags"] |= FLAG_NONFINITE
        moved = [np.hypot(*(c - starts[k])) for c in (o["centre"], params[NPAR * k: NPAR * k + 2])]
        if any(m > WANDER_MAX for m in moved if np.isfinite(m)):
            o["fit_flags"] |= FLAG_CENTRE_WANDERED
        if return_chain:
            o["chain"] = ck.copy()
    if any(o["fit_flags"] & FLAG_NONFINITE for o in outs):
        for o in outs:
            o["fit_flags"] |= FLAG_GROUP_FAILED
    return outs


def fit_group(images: dict, weights: dict, surveys: dict | None, psfs: dict | None, starts,
              config: FitConfig | None = None, seed: int = 0, group_index: int = 0,
              jacobians: dict | None = None, e_start=None, T_start=None, F_start=None,
              return_chain: bool = False) -> dict[str, list[dict]]:
    """The group fits of one blend (module docstring): ``images``/``weights`` {"lsst": 2-D,
    "euclid": 2-D} (stamps centred on the same sky position), ``psfs`` {survey: ``PsfMixture``}
    in the sky frame (None or a missing entry: the survey's round Gaussian), ``starts`` (K, 2)
    the objects' start positions (arcsec from the stamp centre, sky frame: the detections),
    ``jacobians`` {survey: (J, o)} or None, ``e_start`` (K, 2), ``T_start``, ``F_start`` (K,)
    optional starts; ``group_index`` names the group's random streams with ``seed``.
    Returns {method: [K per-object dicts]} for "lsst", "euclid", "jointpix" (``fit_group_method``)
    and "catcomb" (per object, ``catcomb`` of the lsst and euclid results: e, e_err, s2n; flags
    OR-ed; the other outputs NaN). Shapes and starts are checked (ConfigError); bad data are
    flagged."""
    config = config or FitConfig()
    if not isinstance(config, FitConfig):
        raise ConfigError(f"fit_group: config must be a FitConfig, got {type(config).__name__}")
    surveys = _default_surveys(surveys)
    starts = _check_starts(starts)
    for name in ("lsst", "euclid"):
        if name not in images or name not in weights:
            raise ConfigError(f"fit_group: images and weights need a {name!r} entry")
        if np.shape(images[name]) != np.shape(weights[name]) or np.ndim(images[name]) != 2:
            raise ConfigError(f"fit_group: images[{name!r}] and weights[{name!r}] must be 2-D of one shape")
    out = {}
    for method, names in FIT_METHODS.items():
        out[method] = fit_group_method(
            {n: images[n] for n in names}, {n: weights[n] for n in names}, surveys, psfs, starts,
            config, seed, group_index, method,
            None if jacobians is None else {n: jacobians.get(n) for n in names},
            e_start, T_start, F_start, return_chain)
    comb = []
    for ol, oe in zip(out["lsst"], out["euclid"]):
        o = _empty_object(ol["fit_flags"] | oe["fit_flags"])
        e, err, s2n = catcomb(ol["e"], ol["e_err"], ol["s2n"], oe["e"], oe["e_err"], oe["s2n"])
        o["e"], o["e_err"], o["s2n"] = e, float(err), float(s2n)
        comb.append(o)
    out["catcomb"] = comb
    return out


def group_arrays(result: dict[str, list[dict]]) -> dict[str, np.ndarray]:
    """``fit_group``'s result as ``fit.batch.fit_galaxies``'s arrays, one row per object, the
    method axis in METHODS order: "e", "e_lm" (K, 4, 2), "e_err", "s2n", "T", "T_err", "F",
    "F_err", "acceptance" (K, 4), "fit_flags" (K, 4) int32."""
    K = len(result["lsst"])
    nm = len(METHODS)
    res = {"e": np.full((K, nm, 2), np.nan), "e_lm": np.full((K, nm, 2), np.nan),
           "fit_flags": np.zeros((K, nm), dtype=np.int32)}
    for key in _OUTPUT_KEYS_F:
        res[key] = np.full((K, nm), np.nan)
    for j, method in enumerate(METHODS):
        for k, o in enumerate(result[method]):
            res["e"][k, j] = o["e"]
            res["e_lm"][k, j] = o["e_lm"]
            res["fit_flags"][k, j] = o["fit_flags"]
            for key in _OUTPUT_KEYS_F:
                res[key][k, j] = o[key]
    return res
