"""Named depth definitions: the zeta (e-/(m^2 s) at AB ``m0``) that makes a survey reach a stated
depth, each derivation reproducible from the survey description alone.

The paper gives no Euclid VIS zero point (docs/decisions.md#surveys); it says the Euclid-like image reaches
"S/N = 10 at 24.5" (the VIS 10-sigma extended-source depth) and states a sky of 114 e-/pixel per
exposure. Those two statements can be read several ways, and each reading is one definition:

``"aperture"`` (the default of ``sc.EUCLID``)
    An exponential galaxy of FWHM 0.3", convolved with the PSF and pixelised, has S/N = 10 at
    AB 24.5 in a 1.3"-diameter aperture of the co-add, S / sqrt(S + N_pix sky): the definition
    of the VIS depth in Cropper et al. (2016, SPIE 9904, 99040Q).
    ``shapecube.sim.depth.euclid_depth_zeta`` solves it.
``"s2n_w"``
    The median ideal weighted S/N of the catalogue's galaxies at AB 24.5 is 10: s2n_w =
    sum(d m w) / sqrt(sum(m^2 w)) (the fitter's S/N, docs/decisions.md#fit-outputs) evaluated on the noiseless image
    (d = m), i.e. sqrt(sum(m^2 w)) with w = 1/sky (the default weights). The sample is the
    ``n_galaxies`` objects of the embedded COSMOS catalogue closest to 24.5 in magnitude (256:
    all within 0.005 mag of it), each drawn with its own size, Sersic index, axis ratio and
    orientation (no shear) at exactly AB 24.5. With the sky fixed in electrons, s2n_w is
    proportional to zeta, so zeta = 10 / median(s2n_w at zeta = 1). The fitted s2n_w of a noisy
    stamp scatters about this ideal value (by ~1), so "median fitted S/N = 10" and "median ideal
    S/N = 10" agree to that level at S/N 10.
``"sky"``
    The stated sky per pixel is the sky surface brightness ``sky_brightness`` observed with
    this zeta (paper eq. A1 solved for zeta): zeta = sky_per_exposure / (A T_exp
    10^(-0.4 (m_sky - m0)) pixel_area). For LSST (m_sky = 20.5) it gives back Appendix A's 0.999.
``"given"``
    zeta is a number given directly (LSST's Appendix A value, or any ``zeta`` setting).

Every derived zeta is rounded to 5 significant digits (a 4e-5 mag change at most), so a
definition gives the same number on any machine and the built-in ``sc.EUCLID.zeta = 2.5107`` *is*
the "aperture" value.
"""

from __future__ import annotations

import functools
import math
import warnings

import galsim
import numpy as np

from shapecube.errors import ConfigError
from shapecube.schema import pixel_centres
from shapecube.sim.psf import galsim_psf
from shapecube.sim.survey import DEPTH_DEFINITIONS, EUCLID, Survey

__all__ = ["DEPTH_MAG", "DEPTH_SNR", "depth_zeta", "with_depth", "ideal_s2n_w", "s2n_w_sample", "sky_zeta", "S2N_W_SAMPLE"]

#: the depth every definition aims at: S/N = DEPTH_SNR at AB DEPTH_MAG (Euclid's 10 sigma at 24.5)
DEPTH_MAG = 24.5
DEPTH_SNR = 10.0
#: galaxies of the embedded catalogue (closest to DEPTH_MAG) in the "s2n_w" definition's median
S2N_W_SAMPLE = 256
_SIGNIFICANT = 5


def _round(z: float) -> float:
    return float(f"{z:.{_SIGNIFICANT}g}")


def sky_zeta(survey: Survey) -> float:
    """zeta for which ``sky_brightness`` gives ``sky_per_exposure`` e-/pixel (unrounded)."""
    if survey.sky_brightness is None:
        raise ConfigError(f"{survey.name}.depth_definition = 'sky' needs {survey.name}.sky_brightness "
                          "(AB mag/arcsec^2), which is not set")
    per_zeta = survey.area * survey.exposure_time * 10.0 ** (-0.4 * (survey.sky_brightness - survey.m0)) \
        * survey.pixel_area
    return survey.sky_per_exposure / per_zeta


def s2n_w_sample(n_galaxies: int = S2N_W_SAMPLE) -> dict:
    """The "s2n_w" definition's galaxies: the ``n_galaxies`` rows of the embedded catalogue
    closest to DEPTH_MAG (stable order). Returns arrays size (arcsec, major axis), sersic_n
    (GalSim-clipped), e_abs, e (n, 2) (intrinsic, (a-b)/(a+b)) and mag."""
    from shapecube.sim.population import clip_sersic_n, load_default_catalogue

    cat = load_default_catalogue()
    rows = np.argsort(np.abs(cat.mag - DEPTH_MAG), kind="stable")[: int(n_galaxies)]
    e_abs = (1.0 - cat.q[rows]) / (1.0 + cat.q[rows])
    beta = cat.beta[rows]
    return {"size": cat.size[rows], "sersic_n": clip_sersic_n(cat.sersic_n[rows]), "e_abs": e_abs,
            "e": np.stack([e_abs * np.cos(2 * beta), e_abs * np.sin(2 * beta)], axis=1), "mag": cat.mag[rows]}


def ideal_s2n_w(survey: Survey, mag: float = DEPTH_MAG, n_galaxies: int = S2N_W_SAMPLE) -> np.ndarray:
    """Ideal s2n_w = sqrt(sum(m^2 w)) (w = 1 / sky variance) of the :func:`s2n_w_sample`
    galaxies drawn noiseless at magnitude ``mag`` in ``survey`` (its zeta); shape (n_galaxies,)."""
    unit = _s2n_w_per_zeta(survey.replace(zeta=1.0, depth_definition="given"), int(n_galaxies))
    return unit * survey.zeta * 10.0 ** (-0.4 * (mag - DEPTH_MAG))


@functools.lru_cache(maxsize=8)
def _s2n_w_per_zeta(survey: Survey, n_galaxies: int) -> np.ndarray:
    import galsim

    from shapecube.sim.drawing import draw_stamp, galaxy_profile

    if not survey.sky_electrons > 0:
        raise ConfigError(f"{survey.name}.depth_definition = 's2n_w' needs a sky above zero")
    sample = s2n_w_sample(n_galaxies)
    out = np.empty(len(sample["size"]))
    flux = float(survey.electrons(DEPTH_MAG))
    with warnings.catch_warnings():  # a few large n = 6 profiles need big (slow, exact) FFTs
        warnings.simplefilter("ignore", galsim.errors.GalSimFFTSizeWarning)
        for k in range(out.size):
            gal = galaxy_profile(sample["size"][k], sample["sersic_n"][k], sample["e_abs"][k], sample["e"][k], flux)
            model, _ = draw_stamp(survey, gal, None)
            out[k] = math.sqrt(float((model**2).sum()) / survey.sky_electrons)
    out.setflags(write=False)
    return out


def depth_zeta(survey: Survey, definition: str | None = None, n_galaxies: int = S2N_W_SAMPLE) -> float:
    """The zeta of ``definition`` (default: ``survey.depth_definition``) for this survey,
    rounded to 5 significant digits; "given" returns ``survey.zeta`` unchanged.
    n_galaxies: size of the "s2n_w" sample (the definition itself uses S2N_W_SAMPLE)."""
    from shapecube.sim.depth import euclid_depth_zeta

    definition = survey.depth_definition if definition is None else definition
    if definition not in DEPTH_DEFINITIONS:
        raise ConfigError(f"{survey.name}.depth_definition must be one of {DEPTH_DEFINITIONS}, got {definition!r}")
    if definition == "given":
        return survey.zeta
    if definition == "aperture":
        return _round(euclid_depth_zeta(survey, depth=DEPTH_MAG, snr=DEPTH_SNR))
    if definition == "sky":
        return _round(sky_zeta(survey))
    return _round(DEPTH_SNR / float(np.median(ideal_s2n_w(survey.replace(zeta=1.0), n_galaxies=n_galaxies))))


def with_depth(survey: Survey, definition: str) -> Survey:
    """``survey`` with ``depth_definition = definition`` and the zeta it defines."""
    return survey.replace(depth_definition=definition, zeta=depth_zeta(survey, definition))


#: Cropper et al. (2016) define the VIS depth for a galaxy of FWHM 0.3" in a 1.3" aperture.
DEPTH_GALAXY_FWHM = 0.3


DEPTH_APERTURE_DIAMETER = 1.3


def aperture_snr(survey: Survey, mag, galaxy_fwhm: float = DEPTH_GALAXY_FWHM,
                 aperture_diameter: float = DEPTH_APERTURE_DIAMETER, hlr: float | None = None, sersic_n: float = 1.0):
    """S/N of a circular-aperture flux of a round galaxy in the co-add: S / sqrt(S + N_pix sky).

    The galaxy is an exponential of the given FWHM (or a Sersic of half-light radius ``hlr``),
    convolved with the PSF and drawn with the pixel response; S = electrons in the pixels whose
    centres lie within the aperture; N_pix = their number. Array ``mag`` allowed.
    """
    if hlr is None:
        gal = galsim.Exponential(scale_radius=galaxy_fwhm / (2.0 * math.log(2.0)))
    else:
        gal = galsim.Sersic(n=sersic_n, half_light_radius=hlr)
    n = survey.stamp_size
    im = galsim.Convolve(gal, galsim_psf(survey)).drawImage(nx=n, ny=n, scale=survey.pixel_scale, method="auto").array
    c = pixel_centres(n, survey.pixel_scale)
    inside = np.hypot(c[None, :], c[:, None]) <= aperture_diameter / 2
    s = np.asarray(survey.electrons(np.asarray(mag, dtype=float))) * float(im[inside].sum())
    return s / np.sqrt(s + inside.sum() * survey.sky_electrons)


def euclid_depth_zeta(survey: Survey = EUCLID, depth: float = 24.5, snr: float = 10.0) -> float:
    """The zeta (e-/(m^2 s) at AB 24) for which ``aperture_snr`` of the depth galaxy is ``snr``
    at magnitude ``depth``: solves S^2 = snr^2 (S + N_pix sky) for S."""
    n = survey.stamp_size
    gal = galsim.Exponential(scale_radius=DEPTH_GALAXY_FWHM / (2.0 * math.log(2.0)))
    im = galsim.Convolve(gal, galsim_psf(survey)).drawImage(nx=n, ny=n, scale=survey.pixel_scale, method="auto").array
    c = pixel_centres(n, survey.pixel_scale)
    inside = np.hypot(c[None, :], c[:, None]) <= DEPTH_APERTURE_DIAMETER / 2
    b = inside.sum() * survey.sky_electrons
    s = 0.5 * (snr**2 + math.sqrt(snr**4 + 4 * snr**2 * b))
    total = s / float(im[inside].sum())
    return float(total) / (survey.area * survey.total_exposure * 10.0 ** (-0.4 * (depth - survey.m0)))
