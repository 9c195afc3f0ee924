"""The fitting engine (paper section 2.2; docs/decisions.md#model, #mcmc, #catalogue-combination): Levenberg-Marquardt then emcee,
for LSST alone, Euclid alone and the joint-pixel fit, plus the catalogue combination.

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
   (run as ``ensemble.LeanEnsembleSampler``: emcee's sampler with its per-step Python overhead
   cut, bit-identical chains, see ``shapecube.ensemble``) — one numba call per half-step for all walkers (``StampSet.log_prob_fn``: the log-posterior with the model
   truncated at a noise-scaled level that provably changes the log-likelihood by at most
   MCMC_LOGL_TOL = 1e-3, see ``gmix.kernels``; LM, s2n and ``log_posterior`` use the exact
   model); walkers drawn from Normal(LM point, LM covariance) with the
   per-galaxy Generator ``galaxy_rng(master_seed, index, "mcmc:<method>[:<repeat>]")``, walkers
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

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigError
from .gmix import F_MAX, MODELS, T_MAX, StampSet
from .seeds import galaxy_rng
from .survey import EUCLID, LSST

__all__ = [
    "FIT_METHODS",
    "FLAG_BAD_INPUT",
    "FLAG_LM_AT_BOUND",
    "FLAG_LM_COV_BAD",
    "FLAG_LM_FAILED",
    "FLAG_LOW_ACCEPTANCE",
    "FLAG_MCMC_FAILED",
    "FLAG_NAMES",
    "FLAG_NONFINITE",
    "FLAG_STUCK_WALKERS",
    "METHODS",
    "FitConfig",
    "catcomb",
    "decode_flags",
    "fit_galaxies",
    "fit_one",
    "lm_fit",
    "log_posterior",
    "make_stampset",
    "stamp_ok",
    "SAMPLERS",
    "mcmc_stream",
    "run_mcmc",
    "start_point",
]

log = logging.getLogger(__name__)

METHODS = ("lsst", "euclid", "catcomb", "jointpix")
#: the three pixel fits and the surveys each uses
FIT_METHODS = {"lsst": ("lsst",), "euclid": ("euclid",), "jointpix": ("lsst", "euclid")}

# --- fit flags (bits of the int32 fit_flags) ----------------------------------------------------
FLAG_BAD_INPUT = 1 << 0  #: NaN/inf pixels or weights, negative or all-zero weights, no signal: not fitted
FLAG_LM_FAILED = 1 << 1  #: LM did not converge / non-finite: MCMC started from the start point
FLAG_LM_COV_BAD = 1 << 2  #: LM covariance not positive definite: walkers from a small ball
FLAG_LM_AT_BOUND = 1 << 3  #: LM optimum outside the hard prior, projected onto its boundary
FLAG_LOW_ACCEPTANCE = 1 << 4  #: mean acceptance of the sampling phase < config.min_acceptance
FLAG_STUCK_WALKERS = 1 << 5  #: some walker accepted no move in the sampling phase
FLAG_NONFINITE = 1 << 6  #: a non-finite result (e, e_err, T, F)
FLAG_MCMC_FAILED = 1 << 7  #: the sampler raised; outputs NaN

FLAG_NAMES = {
    FLAG_BAD_INPUT: "BAD_INPUT",
    FLAG_LM_FAILED: "LM_FAILED",
    FLAG_LM_COV_BAD: "LM_COV_BAD",
    FLAG_LM_AT_BOUND: "LM_AT_BOUND",
    FLAG_LOW_ACCEPTANCE: "LOW_ACCEPTANCE",
    FLAG_STUCK_WALKERS: "STUCK_WALKERS",
    FLAG_NONFINITE: "NONFINITE",
    FLAG_MCMC_FAILED: "MCMC_FAILED",
}

#: penalty weight (per unit distance outside the hard prior) in the LM residuals
LM_PENALTY = 1e6
#: |e| of the LM projection onto the unit disk, and of the start-point clip
E_MAX_LM = 1.0 - 1e-6
E_MAX_START = 0.99
#: the start T is clipped to [T_START_FLOOR_PIXELS * pixel_area (largest of the stamps),
#: T_START_MAX]: from T << pixel area the model is a spike between pixel centres, its
#: derivatives vanish and LM wanders off to |e| -> 1 (measured: Euclid starts at T < 0.005
#: arcsec^2 fail, >= 0.01 converge to the same optimum as T = 1 or 10).
T_START_FLOOR_PIXELS = 2.0
T_START_MAX = 100.0

SAMPLERS = ("emcee", "stretch")

#: bound on |log-likelihood - exact log-likelihood| of the model truncation used by the MCMC
#: (``StampSet.log_posterior(tol)``, proof in ``gmix.kernels``): a change of at most
#: exp(2 MCMC_LOGL_TOL) - 1 = 0.2% in any acceptance ratio, far below the Monte Carlo noise.
MCMC_LOGL_TOL = 1e-3

_OUTPUT_KEYS_F = ("e_err", "s2n", "T", "T_err", "F", "F_err", "acceptance")


def decode_flags(flags: int) -> list[str]:
    """Names of the bits set in ``flags``."""
    return [name for bit, name in FLAG_NAMES.items() if int(flags) & bit]


def mcmc_stream(method: str, repeat: int = 0) -> str:
    """Name of the MCMC random stream of ``method`` (``repeat`` > 0 for Gelman-Rubin repeats)."""
    return "mcmc:" + method + (f":{int(repeat)}" if repeat else "")


@dataclass(frozen=True)
class FitConfig:
    """Fitting settings (defaults: the paper's). All values validated on construction.

    nwalkers, nburn, nsteps, thin: emcee walkers, burn-in steps, stored steps, thinning of the
    chain for e_err. pixel_response: add pixel_scale^2/12 to the PSF variance. model: "exp" or
    "gauss". repeat: mixed into the MCMC seed stream (Gelman-Rubin repeats). lm_max_nfev,
    lm_ftol, lm_xtol: least_squares settings. min_acceptance: FLAG_LOW_ACCEPTANCE threshold.
    stretch_a: the stretch-move scale a. sampler: "emcee" (emcee.EnsembleSampler, vectorised:
    the paper's/ngmix's sampler, default; run through ``ensemble.LeanEnsembleSampler``, which
    gives stock emcee's chains bit for bit) or "stretch" (our numba implementation of the same
    Goodman & Weare stretch move, ``gmix.kernels.stretch_run``: the same algorithm without
    emcee's Python per step, ~0.05 s per run even when lean; different random streams, hence
    other chains).

    Limits (a ConfigError names the field otherwise): nwalkers an even integer >= 12 (twice the
    6 parameters, as emcee's stretch move needs, and even for its red-blue half-steps); nburn
    >= 0; nsteps >= 1; 1 <= thin <= nsteps; repeat >= 0; lm_max_nfev >= 10; lm_ftol, lm_xtol > 0;
    0 <= min_acceptance < 1; stretch_a > 1; model in MODELS; sampler in SAMPLERS.
    """

    nwalkers: int = 50
    nburn: int = 300
    nsteps: int = 200
    thin: int = 10
    pixel_response: bool = False
    model: str = "exp"
    repeat: int = 0
    lm_max_nfev: int = 2000
    lm_ftol: float = 1e-10
    lm_xtol: float = 1e-10
    min_acceptance: float = 0.1
    stretch_a: float = 2.0
    sampler: str = "emcee"

    def __post_init__(self):
        def _int(name, lo):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ConfigError(f"FitConfig.{name} must be an integer >= {lo}, got {v!r}")
            object.__setattr__(self, name, int(v))

        def _pos(name, allow_zero=False):
            v = getattr(self, name)
            ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
            ok = ok and math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
            if not ok:
                raise ConfigError(f"FitConfig.{name} must be a {'non-negative' if allow_zero else 'positive'} "
                                  f"finite number, got {v!r}")
            object.__setattr__(self, name, float(v))

        _int("nwalkers", 12)
        if self.nwalkers % 2:
            raise ConfigError(f"FitConfig.nwalkers must be even (emcee's red-blue split), got {self.nwalkers}")
        _int("nburn", 0)
        _int("nsteps", 1)
        _int("thin", 1)
        if self.thin > self.nsteps:
            raise ConfigError(f"FitConfig.thin ({self.thin}) must not exceed nsteps ({self.nsteps})")
        _int("repeat", 0)
        _int("lm_max_nfev", 10)
        if not isinstance(self.pixel_response, (bool, np.bool_)):
            raise ConfigError(f"FitConfig.pixel_response must be a bool, got {self.pixel_response!r}")
        object.__setattr__(self, "pixel_response", bool(self.pixel_response))
        if self.model not in MODELS:
            raise ConfigError(f"FitConfig.model must be one of {sorted(MODELS)}, got {self.model!r}")
        _pos("lm_ftol")
        _pos("lm_xtol")
        _pos("min_acceptance", allow_zero=True)
        if self.min_acceptance >= 1:
            raise ConfigError(f"FitConfig.min_acceptance must be < 1, got {self.min_acceptance!r}")
        if self.sampler not in SAMPLERS:
            raise ConfigError(f"FitConfig.sampler must be one of {SAMPLERS}, got {self.sampler!r}")
        _pos("stretch_a")
        if self.stretch_a <= 1:
            raise ConfigError(f"FitConfig.stretch_a must be > 1, got {self.stretch_a!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FitConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"FitConfig: unknown field(s) {sorted(unknown)}")
        return cls(**d)

    def replace(self, **kw) -> FitConfig:
        names = {f.name for f in dataclasses.fields(self)}
        unknown = set(kw) - names
        if unknown:
            raise ConfigError(f"FitConfig: unknown field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **kw)


# --- problem set-up -------------------------------------------------------------------------------
def _default_surveys(surveys):
    return {"lsst": LSST, "euclid": EUCLID} if surveys is None else surveys


def stamp_ok(image, weight) -> bool:
    """Whether one stamp can be fitted: finite pixels and weights, weights >= 0, not all 0, and
    an image with signal (its weighted pixels not all equal: an all-zero or constant image holds
    no galaxy and no noise, and would "fit" to a zero flux)."""
    image = np.asarray(image)
    weight = np.asarray(weight)
    if image.ndim != 2 or weight.shape != image.shape:
        return False
    if not (np.all(np.isfinite(image)) and np.all(np.isfinite(weight))):
        return False
    if not (np.all(weight >= 0) and np.any(weight > 0)):
        return False
    seen = image[weight > 0]
    return bool(seen.max() > seen.min())


def make_stampset(images: dict, weights: dict, surveys: dict, config: FitConfig) -> StampSet:
    """A StampSet of one galaxy's stamps for the surveys named in ``images`` (dict order)."""
    names = list(images)
    return StampSet(
        [images[n] for n in names], [weights[n] for n in names],
        [surveys[n].pixel_scale for n in names], [surveys[n].psf_sigma for n in names],
        model=config.model, pixel_response=config.pixel_response,
    )


def start_point(ss: StampSet, e_start) -> np.ndarray:
    """The LM start (docs/decisions.md#start-point), see the module docstring."""
    e = np.asarray(e_start, dtype=np.float64).reshape(2)
    if not np.all(np.isfinite(e)):
        e = np.zeros(2)
    emod = math.hypot(e[0], e[1])
    if emod > E_MAX_START:
        e = e * (E_MAX_START / emod)
    Fs, Ts, floors = [], [], []
    for s, (ny, nx) in enumerate(ss.shapes):
        h = ss.pixel_scales[s]
        sl = slice(ss.offsets[s], ss.offsets[s + 1])
        d = ss.data[sl].reshape(ny, nx)
        w = ss.wts[sl].reshape(ny, nx)
        area = h * h
        flux = float(d.sum()) * area
        with np.errstate(divide="ignore"):
            var = np.where(w > 0, 1.0 / np.where(w > 0, w, 1.0), 0.0)
        fnoise = area * math.sqrt(float(var.sum()))
        x = (np.arange(nx) - 0.5 * (nx - 1)) * h
        y = (np.arange(ny) - 0.5 * (ny - 1)) * h
        tsum = float(d.sum())
        r2 = x[None, :] ** 2 + y[:, None] ** 2
        t_obs = float((d * r2).sum()) / tsum if tsum > 0 else np.nan
        psf_T = 2.0 * ss.geoms[s, 6]
        T = t_obs - psf_T
        if not np.isfinite(T):
            T = psf_T
        Fs.append(max(flux, fnoise, 1e-12))
        Ts.append(T)
        floors.append(T_START_FLOOR_PIXELS * area)
    T = min(max(float(np.mean(Ts)), max(floors)), T_START_MAX)
    return np.array([0.0, 0.0, e[0], e[1], T, float(np.mean(Fs))])


def _project(p):
    """Nearest point of the hard-prior support (|e| <= E_MAX_LM, T, F in [0, max]) and the
    distances outside (e, T, F)."""
    q = np.array(p, dtype=np.float64)
    emod = math.hypot(q[2], q[3])
    de = 0.0
    if emod > E_MAX_LM:
        de = emod - E_MAX_LM
        q[2:4] *= E_MAX_LM / emod
    dT = max(-q[4], q[4] - T_MAX, 0.0)
    q[4] = min(max(q[4], 0.0), T_MAX)
    dF = max(-q[5], q[5] - F_MAX, 0.0)
    q[5] = min(max(q[5], 0.0), F_MAX)
    return q, de, dT, dF


def _lm_residuals(ss: StampSet):
    npix = ss.npix
    sig_c = ss.prior[0]
    out = np.empty(npix + 5)

    def fun(p):
        if not np.all(np.isfinite(p)):
            out[:] = 1e100
            return out.copy()
        q, de, dT, dF = _project(p)
        ss.residuals(q, out)
        out[npix] = q[0] / sig_c
        out[npix + 1] = q[1] / sig_c
        out[npix + 2] = LM_PENALTY * de
        out[npix + 3] = LM_PENALTY * dT
        out[npix + 4] = LM_PENALTY * dF
        if not np.all(np.isfinite(out[:npix])):
            out[:npix] = 1e100
        return out.copy()

    return fun


def _jacobian(ss: StampSet, p):
    """Central-difference Jacobian of [sqrt(w)(d - m), c / sigma_c] at p (inside the support)."""
    npix = ss.npix
    steps = np.array([1e-5, 1e-5, 1e-6, 1e-6, 1e-6 * max(p[4], 1e-3), 1e-6 * max(p[5], 1e-12)])
    J = np.zeros((npix + 2, 6))
    for k in range(6):
        pp = p.copy()
        pm = p.copy()
        pp[k] += steps[k]
        pm[k] -= steps[k]
        if k == 4 and pm[4] < 0:  # one-sided at the T = 0 boundary
            pm[4] = p[4]
        if k in (2, 3):
            for v in (pp, pm):  # stay inside the disk
                emod = math.hypot(v[2], v[3])
                if emod >= 1:
                    v[2:4] *= (1 - 1e-12) / emod
        J[:npix, k] = (ss.residuals(pp) - ss.residuals(pm)) / (pp[k] - pm[k])
    J[npix, 0] = 1.0 / ss.prior[0]
    J[npix + 1, 1] = 1.0 / ss.prior[0]
    return J


def _lm_on_stampset(ss: StampSet, guess, config: FitConfig):
    """(params, cov, flags) of the LM fit of one StampSet from ``guess``."""
    from scipy.optimize import least_squares

    flags = 0
    fun = _lm_residuals(ss)
    try:
        res = least_squares(fun, guess, method="lm", x_scale="jac", ftol=config.lm_ftol,
                            xtol=config.lm_xtol, gtol=1e-12, max_nfev=config.lm_max_nfev)
        x = res.x
        ok = bool(res.status > 0) and bool(np.all(np.isfinite(x))) and bool(np.isfinite(res.cost))
        ok = ok and res.cost < 1e90
    except Exception as exc:  # noqa: BLE001 - a failed fit is flagged, never kills the batch
        log.warning("LM raised %r", exc)
        ok = False
        x = np.asarray(guess, dtype=np.float64)
    if not ok:
        return np.full(6, np.nan), np.full((6, 6), np.nan), FLAG_LM_FAILED
    q, de, dT, dF = _project(x)
    if de > 0 or dT > 0 or dF > 0:
        flags |= FLAG_LM_AT_BOUND
    if math.hypot(q[2], q[3]) >= 1.0 - 1e-9:  # keep the point strictly inside the disk
        q[2:4] *= (1.0 - 1e-6) / math.hypot(q[2], q[3])
    cov = np.full((6, 6), np.nan)
    try:
        J = _jacobian(ss, q)
        H = J.T @ J
        cov = np.linalg.inv(H)
        cov = 0.5 * (cov + cov.T)
        np.linalg.cholesky(cov)
        if not np.all(np.isfinite(cov)):
            raise np.linalg.LinAlgError("non-finite covariance")
    except (np.linalg.LinAlgError, ValueError):
        flags |= FLAG_LM_COV_BAD
        cov = np.full((6, 6), np.nan)
    return q, cov, flags


def lm_fit(images: dict, weights: dict, surveys: dict | None = None, e_start=(0.0, 0.0),
           config: FitConfig | None = None):
    """LM fit of ONE galaxy with any subset of surveys (``images``/``weights``: {name: 2-D}).
    Returns (params (6,), cov (6, 6), flags); NaN params and FLAG_LM_FAILED on failure,
    FLAG_BAD_INPUT (and NaN) for unusable stamps."""
    config = config or FitConfig()
    surveys = _default_surveys(surveys)
    if not all(stamp_ok(images[n], weights[n]) for n in images):
        return np.full(6, np.nan), np.full((6, 6), np.nan), FLAG_BAD_INPUT
    ss = make_stampset(images, weights, surveys, config)
    return _lm_on_stampset(ss, start_point(ss, e_start), config)


def log_posterior(params_batch, images: dict, weights: dict, surveys: dict | None = None,
                  config: FitConfig | None = None) -> np.ndarray:
    """(nw,) log-posterior (up to a constant; -inf outside the prior) of a (nw, 6) batch for one
    galaxy's stamps (any subset of surveys; joint when several)."""
    config = config or FitConfig()
    ss = make_stampset(images, weights, _default_surveys(surveys), config)
    return ss.log_posterior(params_batch)


# --- MCMC -----------------------------------------------------------------------------------------
def _ball_sigma(ss: StampSet, centre):
    h = min(ss.pixel_scales)
    return np.array([0.1 * h, 0.1 * h, 0.01, 0.01, 0.01 * max(centre[4], 0.01 * h * h),
                     0.01 * max(centre[5], 1e-12)])


def _initial_walkers(ss: StampSet, centre, cov, nwalkers, rng):
    """Walkers ~ Normal(centre, cov) (or a small ball if cov is None), redrawn outside the prior."""
    ndim = 6
    L = None
    if cov is not None:
        try:
            L = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            L = None
    if L is None:
        L = np.diag(_ball_sigma(ss, centre))
    p0 = centre + rng.standard_normal((nwalkers, ndim)) @ L.T
    bad = ~np.isfinite(ss.log_prior(p0))
    for _ in range(100):
        if not bad.any():
            break
        p0[bad] = centre + rng.standard_normal((int(bad.sum()), ndim)) @ L.T
        bad = ~np.isfinite(ss.log_prior(p0))
    if bad.any():  # fall back to a small ball
        Lb = np.diag(_ball_sigma(ss, centre))
        for _ in range(1000):
            p0[bad] = centre + rng.standard_normal((int(bad.sum()), ndim)) @ Lb.T
            bad = ~np.isfinite(ss.log_prior(p0))
            if not bad.any():
                break
    return p0


def run_mcmc(ss: StampSet, centre, cov, rng: np.random.Generator, config: FitConfig):
    """emcee sampling of one StampSet. Returns (chain (nsteps, nwalkers, 6), acceptance per walker
    during the sampling phase)."""
    p0 = _initial_walkers(ss, centre, cov, config.nwalkers, rng)
    if config.sampler == "stretch":
        from .gmix.kernels import stretch_run

        ntot = config.nburn + config.nsteps
        uz, uj, ua = (rng.random((ntot, config.nwalkers)) for _ in range(3))
        chain = np.empty((config.nsteps, config.nwalkers, 6))
        nacc = np.zeros(config.nwalkers, dtype=np.int64)
        stretch_run(p0, config.nburn, config.nsteps, config.stretch_a, uz, uj, ua, ss.data,
                    ss.wts, ss.geoms, ss.pk, ss.fk, ss.prior, MCMC_LOGL_TOL, chain, nacc)
        return chain, nacc / config.nsteps
    from .ensemble import run_emcee

    seed = rng.integers(0, 2**32, size=8, dtype=np.uint64).astype(np.uint32)
    chain, nacc = run_emcee(ss.log_prob_fn(MCMC_LOGL_TOL), p0, config.nburn, config.nsteps,
                            config.stretch_a, seed)
    acc = nacc / config.nsteps
    return chain, acc


def _empty_result(flags):
    r = {k: np.nan for k in _OUTPUT_KEYS_F}
    r["e"] = np.full(2, np.nan)
    r["e_lm"] = np.full(2, np.nan)
    r["fit_flags"] = int(flags)
    r["lm_params"] = np.full(6, np.nan)
    r["lm_cov"] = np.full((6, 6), np.nan)
    r["chain"] = None
    return r


def fit_one(images: dict, weights: dict, e_start, galaxy_index: int, master_seed: int,
            method: str, config: FitConfig | None = None, surveys: dict | None = None,
            return_chain: bool = False) -> dict[str, Any]:
    """LM + MCMC fit of one galaxy's stamps (``images``: {survey: 2-D}); ``method`` names the MCMC
    stream ("lsst", "euclid", "jointpix"). Never raises for bad data: returns flags and NaNs.
    Keys: e (2,), e_err, e_lm (2,), s2n, T, T_err, F, F_err, acceptance, fit_flags, lm_params,
    lm_cov, chain ((nsteps, nwalkers, 6) if return_chain else None)."""
    config = config or FitConfig()
    surveys = _default_surveys(surveys)
    if not all(stamp_ok(images[n], weights[n]) for n in images):
        return _empty_result(FLAG_BAD_INPUT)
    ss = make_stampset(images, weights, surveys, config)
    guess = start_point(ss, e_start)
    params, cov, flags = _lm_on_stampset(ss, guess, config)
    out = _empty_result(flags)
    out["lm_params"] = params
    out["lm_cov"] = cov
    if flags & FLAG_LM_FAILED:
        centre, mcov = _project(guess)[0], None
    else:
        centre = params
        mcov = None if flags & FLAG_LM_COV_BAD else cov
        out["e_lm"] = params[2:4].copy()
    rng = galaxy_rng(master_seed, int(galaxy_index), mcmc_stream(method, config.repeat))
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


def catcomb(e_l, e_err_l, s2n_l, e_e, e_err_e, s2n_e):
    """Catalogue combination (docs/decisions.md#catalogue-combination), array-friendly: e (..., 2), e_err (...), s2n (...).
    Returns (e, e_err, s2n)."""
    e_l = np.asarray(e_l, dtype=np.float64)
    e_e = np.asarray(e_e, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        wl = np.asarray(e_err_l, dtype=np.float64) ** -2
        we = np.asarray(e_err_e, dtype=np.float64) ** -2
        e = (wl[..., None] * e_l + we[..., None] * e_e) / (wl + we)[..., None]
        err = (wl + we) ** -0.5
    s2n = np.hypot(np.asarray(s2n_l, dtype=np.float64), np.asarray(s2n_e, dtype=np.float64))
    return e, err, s2n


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
                 galaxy_index: np.ndarray, master_seed: int, config: FitConfig | None = None,
                 surveys: dict | None = None, return_chains: bool = False,
                 progress: bool = False) -> dict[str, np.ndarray]:
    """images/weights: {"lsst": (n, 32, 32), "euclid": (n, 64, 64)} float arrays; e_start: (n, 2)
    true lensed e; galaxy_index: (n,) int global galaxy indices (for seeds); surveys default
    {"lsst": LSST, "euclid": EUCLID}.
    Returns arrays with method axis in METHODS order: "e" (n,4,2), "e_err" (n,4), "e_lm" (n,4,2),
    "s2n" (n,4), "T","T_err","F","F_err","acceptance" (n,4) float64, "fit_flags" (n,4) int32.
    If return_chains: also "chains": {method: (n, nsteps, nwalkers, 6)} for lsst, euclid,
    jointpix. Shapes/inconsistent inputs raise ConfigError before any fit; per-galaxy bad data
    (NaN pixels, zero weights) are flagged FLAG_BAD_INPUT with NaN outputs.
    """
    config = config or FitConfig()
    if not isinstance(config, FitConfig):
        raise ConfigError(f"fit_galaxies: config must be a FitConfig, got {type(config).__name__}")
    surveys = _default_surveys(surveys)
    n, e_start, galaxy_index = _check_batch(images, weights, e_start, galaxy_index, surveys)
    nm = len(METHODS)
    res = {
        "e": np.full((n, nm, 2), np.nan),
        "e_lm": np.full((n, nm, 2), np.nan),
        "fit_flags": np.zeros((n, nm), dtype=np.int32),
    }
    for k in _OUTPUT_KEYS_F:
        res[k] = np.full((n, nm), np.nan)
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
        for method, names in FIT_METHODS.items():
            ims = {s: images[s][g] for s in names}
            wts = {s: weights[s][g] for s in names}
            r = fit_one(ims, wts, e_start[g], int(galaxy_index[g]), master_seed, method, config,
                        surveys, return_chain=return_chains)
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
