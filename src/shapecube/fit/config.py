"""Settings and flags of the fitting engine: ``FitConfig``, the ``fit_flags`` bits, the
constants the fits share, and the set-up of one galaxy's problem (``stamp_ok``,
``make_stampset``). The engine itself: ``shapecube.fit.lm`` (the Levenberg-Marquardt start),
``shapecube.fit.mcmc`` (the sampling) and ``shapecube.fit.batch`` (one galaxy, a batch, catalogue
combination)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from shapecube.errors import ConfigError
from shapecube.fit.gmix.models import MODELS
from shapecube.fit.gmix.psfmix import PsfMixture
from shapecube.fit.gmix.stamps import StampSet
from shapecube.sim.survey import EUCLID, LSST

__all__ = ["FIT_METHODS", "FLAG_BAD_INPUT", "FLAG_CENTRE_WANDERED", "FLAG_GROUP_FAILED", "FLAG_GROUP_TOO_LARGE", "FLAG_LM_AT_BOUND", "FLAG_LM_COV_BAD", "FLAG_LM_FAILED", "FLAG_LOW_ACCEPTANCE", "FLAG_MCMC_FAILED", "FLAG_NAMES", "FLAG_NONFINITE", "FLAG_PSF_FAILED", "FLAG_STUCK_WALKERS", "MCMC_LOGL_TOL", "SAMPLERS", "FitConfig", "decode_flags", "make_stampset", "mcmc_stream", "stamp_ok"]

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
FLAG_PSF_FAILED = 1 << 8  #: the PSF model of a stamp could not be fitted (``psf_flags_S``): not fitted, NaN
# the group (multi-object) fits' bits (``shapecube.fit.multi``, docs/decisions.md#multi-object)
FLAG_GROUP_TOO_LARGE = 1 << 9  #: the group has more than multi.K_MAX objects: not fitted, NaN (never dropped)
FLAG_CENTRE_WANDERED = 1 << 10  #: the object's fitted centre is > multi.WANDER_MAX from its start (swapped/merged?)
FLAG_GROUP_FAILED = 1 << 11  #: the group's fit failed as a whole (bad input, LM or MCMC failure, a non-finite object)
FLAG_UNDETECTED = 1 << 12  #: blended scenes, detection "sep": the galaxy is not detected at its stamp's centre: not fitted

FLAG_NAMES = {
    FLAG_BAD_INPUT: "BAD_INPUT",
    FLAG_LM_FAILED: "LM_FAILED",
    FLAG_LM_COV_BAD: "LM_COV_BAD",
    FLAG_LM_AT_BOUND: "LM_AT_BOUND",
    FLAG_LOW_ACCEPTANCE: "LOW_ACCEPTANCE",
    FLAG_STUCK_WALKERS: "STUCK_WALKERS",
    FLAG_NONFINITE: "NONFINITE",
    FLAG_MCMC_FAILED: "MCMC_FAILED",
    FLAG_PSF_FAILED: "PSF_FAILED",
    FLAG_GROUP_TOO_LARGE: "GROUP_TOO_LARGE",
    FLAG_CENTRE_WANDERED: "CENTRE_WANDERED",
    FLAG_GROUP_FAILED: "GROUP_FAILED",
    FLAG_UNDETECTED: "UNDETECTED",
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

SAMPLERS = ("emcee", "stretch", "stretch-da")
#: where the fits start their ellipticity (docs/decisions.md#start-point): the true lensed value
#: (the paper's shortcut) or the adaptive moments of the stamps (what a pipeline can do)
STARTS = ("truth", "moments")
#: how a blended scene's galaxy is fitted (``shapecube.fit.blends``): "none", its stamp as one
#: object (the paper's fit; neighbours ignored), or "multi", the group around it at once
DEBLENDS = ("none", "multi")
#: where a blended scene's objects come from: "forced" (the true positions) or "sep" (detection)
DETECTIONS = ("forced", "sep")
#: Gaussians of a fitted PSF mixture (``shapecube.fit.psf.fit_psf_mixture``); 0 = the true PSF as
#: one Gaussian (exact for a Gaussian profile, the paper's reading; refused for other profiles)
PSF_NGAUSS_MAX = 5

#: bound on |log-likelihood - exact log-likelihood| of the model truncation used by the MCMC
#: (``StampSet.log_posterior(tol)``, proof in ``gmix.likelihood``): a change of at most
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
    the paper's/ngmix's sampler, default; run by ``samplers.emcee_numba.run_emcee_stamps``, which gives
    stock emcee's chains bit for bit with no Python per step), "stretch" (our numba
    implementation of the same Goodman & Weare stretch move, ``samplers.stretch.stretch_run``:
    the same algorithm, different random streams, hence other chains; now as fast) or
    "stretch-da" (that move with delayed acceptance, ``samplers.stretch.stretch_da_run``: a cheap
    surrogate screens the proposals, the same posterior with ~60% of the likelihood
    evaluations; its acceptance counts moves accepted at both stages, ~0.48 against ~0.51;
    docs/decisions.md#mcmc).

    Limits (a ConfigError names the field otherwise): nwalkers an even integer >= 12 (twice the
    6 parameters, as emcee's stretch move needs, and even for its red-blue half-steps); nburn
    >= 0; nsteps >= 1; 1 <= thin <= nsteps; repeat >= 0; lm_max_nfev >= 10; lm_ftol, lm_xtol > 0;
    0 <= min_acceptance < 1; stretch_a > 1; model in MODELS; sampler in SAMPLERS.

    The PSF the fits convolve with (docs/decisions.md#psf-model): psf_ngauss = 0 (default, the
    paper's): the true PSF, known exactly as one Gaussian (only for ``psf_profile = "gaussian"``
    surveys; ``shapecube.fit.psf.fitter_psf`` refuses any other); 1 ... 5: a mixture of that
    many Gaussians fitted by EM to the PSF's image (pixel-convolved, sampled every
    pixel_scale / psf_oversample arcsec; psf_oversample "auto" (default): per survey, the least
    sampling that resolves its PSF, ``shapecube.fit.psf.psf_sampling``, an integer: that for
    both, a PSF it does not resolve flagged): psf_s2n = 0 (default) the noiseless image, > 0 a
    noisy star of that matched-filter S/N per galaxy and survey (its noise from the galaxy's
    stream ``psf_star:S``, so any chunking draws the same star; fitted as the mixture plus a flat
    background, ``shapecube.fit.psf.fit_star_mixture``; needs psf_ngauss >= 1; the PSF errors
    it brings are measured in docs/decisions.md#psf-model); psf_images: also
    store each of those PSF images in the cube (``psf_image_S``, float32; ~150 KiB per galaxy
    for Euclid oversampled by 4).
    start: "truth" (the paper's) or "moments" (adaptive moments of the stamps, STARTS).
    deblend, detection: blended scenes only (``shapecube.fit.blends``, DEBLENDS, DETECTIONS):
    "none" (each stamp one object, neighbours ignored) or "multi" (the group around the galaxy
    fitted at once); the objects from the "forced" true positions or "sep" detection.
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
    psf_ngauss: int = 0
    psf_oversample: int | str = "auto"
    psf_images: bool = False
    psf_s2n: float = 0.0
    start: str = "truth"
    deblend: str = "none"
    detection: str = "forced"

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
        _int("psf_ngauss", 0)
        if self.psf_ngauss > PSF_NGAUSS_MAX:
            raise ConfigError(f"FitConfig.psf_ngauss must be 0 ... {PSF_NGAUSS_MAX}, got {self.psf_ngauss}")
        if self.psf_oversample != "auto":
            if isinstance(self.psf_oversample, (str, bool)):
                raise ConfigError(f"FitConfig.psf_oversample must be 'auto' or an integer >= 1, "
                                  f"got {self.psf_oversample!r}")
            _int("psf_oversample", 1)
        if not isinstance(self.psf_images, (bool, np.bool_)):
            raise ConfigError(f"FitConfig.psf_images must be a bool, got {self.psf_images!r}")
        object.__setattr__(self, "psf_images", bool(self.psf_images))
        if self.psf_images and self.psf_ngauss == 0:
            raise ConfigError("FitConfig.psf_images stores the PSF images the mixtures are fitted to: "
                              "it needs psf_ngauss >= 1")
        _pos("psf_s2n", allow_zero=True)
        if self.psf_s2n > 0 and self.psf_ngauss == 0:
            raise ConfigError(f"FitConfig.psf_s2n = {self.psf_s2n:g} fits the PSF model to a noisy star: "
                              "it needs psf_ngauss >= 1 (the exact Gaussian of psf_ngauss = 0 is not fitted)")
        if self.start not in STARTS:
            raise ConfigError(f"FitConfig.start must be one of {STARTS}, got {self.start!r}")
        if self.deblend not in DEBLENDS:
            raise ConfigError(f"FitConfig.deblend must be one of {DEBLENDS}, got {self.deblend!r}")
        if self.detection not in DETECTIONS:
            raise ConfigError(f"FitConfig.detection must be one of {DETECTIONS}, got {self.detection!r}")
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


def wcs_jacobian(pixel_scale: float, theta: float, offset) -> tuple[np.ndarray, np.ndarray]:
    """The (J, o) of ``StampSet(..., jacobians=...)`` for a frame whose pixel grid of ``pixel_scale``
    (arcsec) is rotated counter-clockwise by ``theta`` (rad) against the sky and on which the galaxy
    sits at ``offset`` (dx, dy; arcsec along the frame's pixel axes) from the stamp centre
    (``shapecube.sim.stamps.wcs_truth``), the sky frame's origin at the galaxy.

    Pixel p (from the stamp centre) lies h p - offset from the galaxy in the frame, which is
    R(theta) (h p - offset) on the sky (the frame sees the sky rotated by -theta): J = h R(theta),
    o = -R(theta) offset. Aligned (theta = 0, offset = 0): J = h I, o = 0, the default grid.
    """
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    return float(pixel_scale) * R, -(R @ np.asarray(offset, dtype=np.float64).reshape(2))


def make_stampset(images: dict, weights: dict, surveys: dict, config: FitConfig, psfs: dict | None = None,
                  wcs: dict | None = None) -> StampSet:
    """A StampSet of one galaxy's stamps for the surveys named in ``images`` (dict order), through
    ``psfs`` ({survey: ``PsfMixture``}, in each survey's pixel frame) or, without it, each survey's
    round Gaussian of ``psf_sigma``. ``wcs``: None (every grid aligned with the sky, the galaxy at
    the centre) or {survey: (theta, offset)}, each frame's rotation and the offset the fitter
    assumes (``wcs_jacobian``): the stamps get those Jacobians, and their PSFs, fixed in the
    detector, are rotated by theta into the sky frame where the model is convolved."""
    names = list(images)
    common = dict(model=config.model, pixel_response=config.pixel_response)
    if wcs is not None:
        common["jacobians"] = [wcs_jacobian(surveys[n].pixel_scale, *wcs[n]) for n in names]
        psfs = {n: (PsfMixture.gaussian(surveys[n].psf_sigma) if psfs is None else psfs[n]).rotated(wcs[n][0])
                for n in names}
    if psfs is None:
        return StampSet([images[n] for n in names], [weights[n] for n in names],
                        [surveys[n].pixel_scale for n in names], [surveys[n].psf_sigma for n in names], **common)
    return StampSet([images[n] for n in names], [weights[n] for n in names],
                    [surveys[n].pixel_scale for n in names], psfs=[psfs[n] for n in names], **common)


