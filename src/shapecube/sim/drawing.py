"""One galaxy's pixels (paper 2.1; docs/decisions.md#stamps): its GalSim profile
(``galaxy_profile``), the PSF-convolved source drawn into pixels (``draw_source``), the survey's
noise on a drawn image (``add_noise``) and, from them, an isolated stamp (``draw_stamp``). The
isolated stamps of ``shapecube.sim.stamps`` and the scene tiles of ``shapecube.sim.scenes`` are
drawn with these.

Each galaxy is a GalSim Sersic profile with the catalogue's index and half-light radius, given
the lensed ellipticity, convolved with the survey's PSF (the paper's circular Gaussian by
default; the profiles of ``shapecube.sim.psf`` otherwise, with the galaxy's own FWHM where the
seeing varies) and drawn with the pixel response. Noise is Poisson on the electrons of galaxy +
sky; the sky is subtracted.

Drawing method per survey (``Survey.draw_method``): LSST-like stamps by FFT (the 0.7" PSF keeps
the FFT small: 1-4 ms); Euclid-like stamps by photon shooting, whose cost is bounded for every
Sersic index (an FFT with the 0.06" PSF explodes for n = 6: seconds and GBs), and which produces
the source's Poisson noise exactly; the sky's Poisson noise is added to it.
"""

from __future__ import annotations

import math

import galsim
import numpy as np

from shapecube.errors import ConfigError
from shapecube.sim.psf import galsim_psf
from shapecube.sim.survey import Survey

__all__ = ["SIZE_CONVENTIONS", "galaxy_profile", "draw_source", "add_noise", "draw_stamp"]

#: How the catalogue's major-axis half-light radius is given to GalSim (see galaxy_profile).
SIZE_CONVENTIONS = ("circularised", "major_axis")


def galaxy_profile(size: float, sersic_n: float, e_true_abs: float, e_lensed, flux: float,
                   size_convention: str = "circularised") -> galsim.GSObject:
    """The lensed Sersic galaxy, with total ``flux``.

    ``size`` is the catalogue's half-light radius along the major axis. size_convention
    "circularised" (the default, GalSim's COSMOS convention): Sersic(n, half_light_radius =
    size * sqrt(q)), whose sheared image has ``size`` as its major-axis radius; "major_axis":
    ``size`` given to GalSim as the (circular) half_light_radius unchanged, so that the sheared
    galaxy is 1/sqrt(q) larger along its major axis (a reading of the paper, docs/decisions.md).
    The circular profile is sheared to the intrinsic shape and the lensing shear then acts on
    it; the composition of the two shears is a shear to e_lensed plus a rotation, invisible on
    the circular profile, so the lensed galaxy is the circular profile sheared directly to
    e_lensed.
    """
    if size_convention not in SIZE_CONVENTIONS:
        raise ConfigError(f"size_convention must be one of {SIZE_CONVENTIONS}, got {size_convention!r}")
    q = (1.0 - e_true_abs) / (1.0 + e_true_abs)
    hlr = float(size) * (math.sqrt(q) if size_convention == "circularised" else 1.0)
    gal = galsim.Sersic(n=float(sersic_n), half_light_radius=hlr, flux=float(flux))
    return gal.shear(g1=float(e_lensed[0]), g2=float(e_lensed[1]))


def draw_source(obj: galsim.GSObject, size: int, scale: float, method: str, rng=None, offset=None) -> galsim.Image:
    """The PSF-convolved ``obj`` (flux in electrons) drawn into ``size`` x ``size`` pixels of
    ``scale`` arcsec: "phot" shoots its photons with ``rng`` (the source's Poisson noise), "auto"
    draws it noiseless (GalSim's choice, an FFT here). offset: None (centred on the image's true
    centre; no offset argument at all, the call the aligned stamps were recorded with) or (dx, dy)
    in pixels (``drawImage(offset=...)``; x along the columns, y along the rows)."""
    where = {} if offset is None else {"offset": galsim.PositionD(float(offset[0]), float(offset[1]))}
    if method == "phot":
        return obj.drawImage(nx=size, ny=size, scale=scale, method="phot", rng=rng, **where)
    return obj.drawImage(nx=size, ny=size, scale=scale, method="auto", **where)


def add_noise(image: galsim.Image, rng: galsim.BaseDeviate, sky: float, method: str) -> np.ndarray:
    """The noisy electrons with the sky subtracted (float64 [y, x]) of a drawn ``image``.

    method "phot": ``image`` holds shot photons, which carry the source's Poisson noise: the sky's,
    Poisson(sky) - sky per pixel, is added. "fft": ``image`` holds noiseless electrons and becomes
    Poisson(image + sky) - sky (GalSim's PoissonNoise, in place). ``sky``: electrons per pixel."""
    if method == "phot":
        sky_im = galsim.ImageD(image.array.shape[1], image.array.shape[0], scale=image.scale)
        sky_im.addNoise(galsim.PoissonNoise(rng, sky_level=sky))  # Poisson(sky) - sky
        return image.array.astype(np.float64) + sky_im.array
    if method == "fft":
        image.addNoise(galsim.PoissonNoise(rng, sky_level=sky))  # Poisson(image + sky) - sky
        return image.array.astype(np.float64)
    raise ConfigError(f"draw method must be 'fft' or 'phot', got {method!r}")


def draw_stamp(
    survey: Survey,
    galaxy: galsim.GSObject,
    seed: int | None,
    method: str | None = None,
    need_noiseless: bool = False,
    psf: galsim.GSObject | None = None,
    offset=None,
):
    """Draw one stamp in electrons.

    galaxy: profile with flux in electrons; seed: noise seed (None -> noiseless FFT drawing);
    method: override ``survey.draw_method``; psf: the PSF (default: the survey's nominal
    ``galsim_psf(survey)``); offset: None (the profile at the stamp's true centre) or (dx, dy),
    the profile's centre in pixels from it (GalSim's ``drawImage(offset=...)``; x along the
    columns, y along the rows). Returns (noisy electrons with the sky subtracted, noiseless
    electrons or None), both float64 arrays [y, x].
    """
    n = survey.stamp_size
    h = survey.pixel_scale
    obj = galsim.Convolve(galaxy, galsim_psf(survey) if psf is None else psf)
    method = method or survey.draw_method
    if seed is None:
        im = draw_source(obj, n, h, "auto", offset=offset)
        return im.array.astype(np.float64), im.array.astype(np.float64)
    rng = galsim.BaseDeviate(int(seed))
    sky = survey.sky_electrons
    noiseless = None
    if method == "phot":
        noisy = add_noise(draw_source(obj, n, h, "phot", rng, offset), rng, sky, "phot")
        if need_noiseless:
            noiseless = draw_source(obj, n, h, "auto", offset=offset).array.astype(np.float64)
    elif method == "fft":
        im = draw_source(obj, n, h, "auto", offset=offset)
        noiseless = im.array.astype(np.float64).copy()
        noisy = add_noise(im, rng, sky, "fft")
    else:
        raise ConfigError(f"draw method must be 'fft' or 'phot', got {method!r}")
    return noisy, noiseless
