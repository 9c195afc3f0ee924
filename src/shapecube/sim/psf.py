"""The point-spread function each survey's stamps are drawn with (paper 2.1; docs/decisions.md#psf).

The paper draws every stamp with a round Gaussian PSF (Table 1), which stays the default
(``Survey.psf_profile = "gaussian"``) and keeps the stamps' bits. The other profiles
(``Survey.psf_profile``):

* ``"moffat"``: a Moffat profile of index ``psf_beta`` (2.5 by default, as in the metadetect
  simulations of Sheldon & Huff 2017, ApJ 841, 24, and Sheldon et al. 2020, ApJ 902, 138) and
  FWHM ``psf_fwhm``.
* ``"kolmogorov"``: a ground-based PSF, Kolmogorov turbulence (Fried 1966; the long-exposure
  profile of GalSim's ``Kolmogorov``) convolved with the diffraction pattern of the telescope: an
  Airy disk of aperture ``psf_diam_m`` with central obscuration ``psf_obscuration`` at the
  wavelength ``psf_lam_nm`` (``galsim.OpticalPSF`` with ``psf_nstruts`` spider struts when
  ``psf_nstruts > 0``). The atmosphere's FWHM is solved so that the TOTAL FWHM is ``psf_fwhm``
  (the quoted seeing is the delivered FWHM, atmosphere and optics together).
* ``"airy"``: a space PSF, the same obscured Airy (or ``OpticalPSF``) convolved with a Gaussian
  of FWHM ``psf_jitter_fwhm`` for pointing jitter and charge diffusion. Its size follows from
  the optics and the jitter (``psf_fwhm`` is then not used: the recorded total FWHM is what was
  drawn); with ``psf_jitter_fwhm = None`` the jitter is instead solved so that the total FWHM is
  ``psf_fwhm``. Euclid VIS: 1.2 m, obscuration 0.33, 725 nm, 3 struts in the SHE simulations;
  in flight the VIS PSF has a FWHM of about 0.16" (Euclid Collaboration: Cropper et al. 2025, A&A
  697, A2; Euclid Quick Data Release Q1 VIS processing, arXiv:2503.15303), which the 0.10" jitter
  Gaussian reproduces (0.15" before the pixel).

Every profile may be given the ellipticity (``psf_e1``, ``psf_e2``): a GalSim shear of the
round profile by the reduced shear g = (a-b)/(a+b), the convention of the cube's ``e_true``;
the shear keeps the area, so the FWHM refers to the round profile. Every profile whose size is
``psf_fwhm`` may vary from galaxy to galaxy (``psf_fwhm_scatter``: the sigma of ln FWHM, a
log-normal scatter about the median ``psf_fwhm``, as the seeing varies between exposures); galaxy
i's FWHM in survey S comes from the stream ``galaxy_seed(seed, i, "psf:S")`` alone.

"FWHM" of a profile is measured here from its radial profile (the azimuthal mean for a profile
with struts), computed as the Hankel transform of its Fourier transform along lines through the
origin of k space (GalSim's ``drawKImage``): exact up to the quadrature, free of pixel sampling.

Costs: an ``OpticalPSF`` takes ~0.5 s to build and a FWHM solve tabulates the total FWHM over the
free component's FWHM once (~1-2 s per optics); both are cached per distinct parameter tuple
(``functools.lru_cache``), so a process pays them once.
"""

from __future__ import annotations

import functools
import math

import galsim
import numpy as np

from shapecube.errors import ConfigError
from shapecube.sim.seeds import galaxy_rng
from shapecube.sim.survey import FWHM_TO_SIGMA, Survey

__all__ = ["galsim_psf", "psf_image", "psf_fwhm_draws", "nominal_psf_fwhm", "profile_fwhm", "free_component_fwhm"]

#: points of the k-space line of :func:`profile_fwhm` (from k = 0 to twice the profile's maxk)
_NK = 4000
#: directions (over [0, pi)) of the k-space lines averaged for a profile with struts
_N_ANGLES_STRUTS = 6
#: the free component's FWHM is tabulated over [_TABLE_RANGE[0], _TABLE_RANGE[1]] times the
#: optics' own FWHM, on _TABLE_POINTS log-spaced values
_TABLE_RANGE = (0.05, 400.0)
_TABLE_POINTS = 64


# --- measuring a FWHM -------------------------------------------------------------------------

def profile_fwhm(obj: galsim.GSObject, n_angles: int = 1) -> float:
    """The FWHM (arcsec) of ``obj``'s azimuthally averaged radial profile, from its Fourier
    transform: I(r) = (1/2 pi) int K(k) J0(k r) k dk with K the mean of ``n_angles`` lines
    through k = 0 (1 suffices for a round profile). Twice the radius where I(r) = I(0) / 2."""
    from scipy.optimize import brentq
    from scipy.special import j0

    kmax = 2.0 * obj.maxk
    dk = kmax / _NK
    kline = np.zeros(_NK)
    for j in range(n_angles):
        line = obj.rotate(math.pi * j / n_angles * galsim.radians) if j else obj
        kim = line.drawKImage(nx=2 * _NK, ny=2, scale=dk)
        kline += kim.array[1, _NK:].real  # row y = 0, columns kx = 0 .. kmax - dk
    kline /= n_angles
    k = np.arange(_NK) * dk
    w = k * dk
    w[-1] *= 0.5

    def profile(r):
        return float(np.dot(kline * w, j0(k * r)))

    half = 0.5 * profile(0.0)
    r_hi = 1.0 / obj.maxk
    while profile(r_hi) > half:
        r_hi *= 2.0
    return 2.0 * brentq(lambda r: profile(r) - half, 0.0, r_hi, xtol=1e-12, rtol=1e-12)


# --- the components ---------------------------------------------------------------------------

@functools.lru_cache(maxsize=16)
def _optics(lam_nm: float, diam_m: float, obscuration: float, nstruts: int) -> galsim.GSObject:
    """The telescope's diffraction pattern (arcsec): an obscured Airy, or an ``OpticalPSF``
    with ``nstruts`` struts (GalSim's default strut thickness, 5% of the diameter)."""
    if nstruts:
        return galsim.OpticalPSF(lam=lam_nm, diam=diam_m, obscuration=obscuration, nstruts=nstruts)
    return galsim.Airy(lam=lam_nm, diam=diam_m, obscuration=obscuration)


def _free(family: str, fwhm: float) -> galsim.GSObject:
    """The component whose FWHM sets the total: the atmosphere or the jitter Gaussian."""
    return galsim.Kolmogorov(fwhm=fwhm) if family == "kolmogorov" else galsim.Gaussian(fwhm=fwhm)


@functools.lru_cache(maxsize=16)
def _total_fwhm_table(family: str, lam_nm: float, diam_m: float, obscuration: float, nstruts: int):
    """(optics FWHM, ln free FWHM grid, ln total FWHM grid): the total FWHM of free (x) optics
    over the free component's FWHM x, the table the solve inverts."""
    optics = _optics(lam_nm, diam_m, obscuration, nstruts)
    n_angles = _N_ANGLES_STRUTS if nstruts else 1
    f_opt = profile_fwhm(optics, n_angles)
    x = f_opt * np.geomspace(*_TABLE_RANGE, _TABLE_POINTS)
    total = np.array([profile_fwhm(galsim.Convolve(_free(family, xi), optics), n_angles) for xi in x])
    if not np.all(np.diff(total) > 0):
        raise RuntimeError(f"the total FWHM of {family} (x) optics is not monotonic in the free FWHM")
    return f_opt, np.log(x), np.log(total)


def free_component_fwhm(family: str, total_fwhm, lam_nm: float, diam_m: float, obscuration: float,
                        nstruts: int = 0):
    """The FWHM (arcsec) of the free component (``family`` "kolmogorov": the atmosphere;
    "gaussian": the jitter) whose convolution with the optics has the FWHM ``total_fwhm``
    (scalar or array). Monotone cubic interpolation of the cached table in ln-ln; refuses a total
    the optics alone exceed."""
    from scipy.interpolate import PchipInterpolator

    f_opt, ln_x, ln_total = _total_fwhm_table(family, float(lam_nm), float(diam_m), float(obscuration), int(nstruts))
    t = np.log(np.asarray(total_fwhm, dtype=np.float64))
    if np.any(t < ln_total[0]) or np.any(t > ln_total[-1]):
        raise ConfigError(f"a total PSF FWHM of {np.min(np.exp(t)):.4g}-{np.max(np.exp(t)):.4g}\" is outside what "
                          f"{family} (x) the optics (FWHM {f_opt:.4g}\" alone) can reach "
                          f"({math.exp(ln_total[0]):.4g}-{math.exp(ln_total[-1]):.4g}\")")
    out = np.exp(PchipInterpolator(ln_total, ln_x)(t))
    return float(out) if out.ndim == 0 else out


# --- one survey's PSF -------------------------------------------------------------------------

def _optics_of(survey: Survey) -> tuple:
    return (float(survey.psf_lam_nm), float(survey.psf_diam_m), float(survey.psf_obscuration), int(survey.psf_nstruts))


@functools.lru_cache(maxsize=64)
def nominal_psf_fwhm(survey: Survey) -> float:
    """The median total FWHM (arcsec) of the survey's PSF, before the pixel: ``psf_fwhm`` (read
    as the FWHM of the Gaussian of sigma ``psf_sigma`` where ``psf_width_is = "sigma"``), or for
    an "airy" PSF with a given jitter the FWHM of optics (x) jitter, measured."""
    if survey.psf_profile == "airy" and survey.psf_jitter_fwhm is not None:
        obj = galsim.Convolve(_optics(*_optics_of(survey)), galsim.Gaussian(fwhm=survey.psf_jitter_fwhm))
        return profile_fwhm(obj, _N_ANGLES_STRUTS if survey.psf_nstruts else 1)
    return survey.psf_fwhm if survey.psf_width_is == "fwhm" else survey.psf_sigma / FWHM_TO_SIGMA


@functools.lru_cache(maxsize=256)
def galsim_psf(survey: Survey, fwhm: float | None = None) -> galsim.GSObject:
    """The survey's true PSF (flux 1, arcsec) with total FWHM ``fwhm`` (arcsec; None: the
    nominal :func:`nominal_psf_fwhm`), sheared to (``psf_e1``, ``psf_e2``). An "airy" PSF with a
    given ``psf_jitter_fwhm`` has one size, whatever ``fwhm``.

    The nominal size is taken from the survey exactly (``Gaussian(sigma=psf_sigma)`` for the
    default), so that the default stamps keep the bits they had before the profiles existed."""
    profile = survey.psf_profile
    nominal = fwhm is None or fwhm == nominal_psf_fwhm(survey)
    fwhm = nominal_psf_fwhm(survey) if fwhm is None else float(fwhm)
    if not (math.isfinite(fwhm) and fwhm > 0):
        raise ConfigError(f"Survey {survey.name!r}: a PSF FWHM must be a positive number, got {fwhm!r}")
    if profile == "gaussian":
        psf = galsim.Gaussian(sigma=survey.psf_sigma if nominal else fwhm * FWHM_TO_SIGMA)
    elif profile == "moffat":
        psf = galsim.Moffat(beta=survey.psf_beta, fwhm=fwhm)
    elif profile == "kolmogorov":
        atmosphere = free_component_fwhm("kolmogorov", fwhm, *_optics_of(survey))
        psf = galsim.Convolve(galsim.Kolmogorov(fwhm=atmosphere), _optics(*_optics_of(survey)))
    elif profile == "airy":
        jitter = survey.psf_jitter_fwhm
        if jitter is None:
            jitter = free_component_fwhm("gaussian", fwhm, *_optics_of(survey))
        psf = galsim.Convolve(_optics(*_optics_of(survey)), galsim.Gaussian(fwhm=jitter))
    else:  # Survey refuses it; kept for a Survey built around its validation
        raise ConfigError(f"Survey {survey.name!r}: unknown psf_profile {profile!r}")
    if survey.psf_e1 or survey.psf_e2:
        psf = psf.shear(g1=survey.psf_e1, g2=survey.psf_e2)
    return psf


def psf_fwhm_draws(survey: Survey, seed: int, index) -> np.ndarray:
    """Per-galaxy total PSF FWHM (arcsec, float64 [n]) of the galaxies ``index`` of a run of master
    ``seed``: the nominal FWHM times exp(psf_fwhm_scatter * z), z ~ N(0, 1) from galaxy i's
    stream ``"psf:<survey name>"`` (no draw at all when the scatter is 0)."""
    index = np.asarray(index, dtype=np.int64)
    out = np.full(index.shape, nominal_psf_fwhm(survey), dtype=np.float64)
    if survey.psf_fwhm_scatter:
        z = np.array([galaxy_rng(seed, int(i), f"psf:{survey.name}").standard_normal() for i in index])
        out = out * np.exp(survey.psf_fwhm_scatter * z)
    return out


#: the oversampled PSF image's rendering (``psf_image``)
_OVERSAMPLED_GSPARAMS = galsim.GSParams(maxk_threshold=1e-5)


def psf_image(survey: Survey, fwhm: float | None = None, oversample: int = 1, size: int | None = None) -> np.ndarray:
    """The PSF as the fitter sees it (float64 [size, size], unit sum): the true PSF convolved
    with the survey's pixel (``pixel_scale`` arcsec), sampled every ``pixel_scale / oversample``
    arcsec, centred like the stamps (on the image's centre: between the four central pixels of an
    even-sized image). ``size`` defaults to ``stamp_size * oversample``. ``oversample = 1`` is the
    stamps' own drawing (GalSim's method "auto"), in double precision."""
    if not (isinstance(oversample, (int, np.integer)) and oversample >= 1):
        raise ConfigError(f"psf_image: oversample must be an integer >= 1, got {oversample!r}")
    size = int(size) if size is not None else survey.stamp_size * int(oversample)
    psf = galsim_psf(survey, fwhm)
    scale = survey.pixel_scale / oversample
    if oversample == 1:
        im = psf.drawImage(nx=size, ny=size, scale=scale, method="auto", dtype=np.float64)
    else:
        # the FFT's k range to where the profile falls to 1e-5 of its peak (GalSim's default 1e-3
        # rings around a narrow PSF's pixel-sharp edges: negative pixels of -1.6e-5 of the peak
        # over the whole image for the paper's 0.06" Euclid PSF, which EM clips to 0, +9.5% in its
        # fitted variance); no change for Airy or Kolmogorov PSFs, no cost
        im = galsim.Convolve(psf, galsim.Pixel(survey.pixel_scale), gsparams=_OVERSAMPLED_GSPARAMS).drawImage(
            nx=size, ny=size, scale=scale, method="no_pixel", dtype=np.float64)
    return im.array / im.array.sum()
