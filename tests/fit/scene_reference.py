"""Small blended scenes drawn directly with GalSim, the independent reference of the detection
tests (tests/fit/test_detect.py) and of benchmarks/detect_completeness.py.

A scene is a list of exponential galaxies, each (x, y, flux, hlr, g1, g2): position in arcsec
from the stamp centre (x along the columns, y along the rows), total flux in F0, half-light
radius (arcsec) and reduced shear. Each survey's stamp is drawn as the cube draws its stamps:
the sum of the galaxies convolved with ``galsim_psf(survey, survey.psf_fwhm)``, with the pixel
response, centred on the stamp centre, in surface brightness (F0 / arcsec^2), and Gaussian noise
of the survey's sky-only weight, ``electrons_per_flux_unit^2 / sky_electrons``.
"""

from __future__ import annotations

import galsim
import numpy as np

from shapecube.sim.psf import galsim_psf


def survey_sigma(survey) -> float:
    """The noise per pixel (F0 / arcsec^2) of a stamp of ``survey``."""
    return float(np.sqrt(survey.sky_electrons) / survey.electrons_per_flux_unit)


def mag_flux(mag) -> np.ndarray:
    """Total flux (F0) of an AB magnitude (F0 is the flux of AB 24)."""
    return 10.0 ** (-0.4 * (np.asarray(mag, dtype=np.float64) - 24.0))


def noiseless_scene(survey, galaxies) -> np.ndarray:
    """The scene's noiseless stamp [n, n] (F0 / arcsec^2)."""
    n, h = survey.stamp_size, survey.pixel_scale
    image = galsim.ImageD(n, n, scale=h)
    psf = galsim_psf(survey, survey.psf_fwhm)
    for x, y, flux, hlr, g1, g2 in galaxies:
        gal = galsim.Exponential(half_light_radius=hlr, flux=flux).shear(g1=g1, g2=g2).shift(x, y)
        galsim.Convolve(gal, psf).drawImage(image=image, add_to_image=True, method="auto")
    return image.array / (h * h)


def noisy_scene(survey, galaxies, rng, noiseless=None):
    """(image, weight) of the scene with Gaussian noise from ``rng`` (a numpy Generator)."""
    clean = noiseless_scene(survey, galaxies) if noiseless is None else noiseless
    sigma = survey_sigma(survey)
    return clean + rng.normal(0.0, sigma, clean.shape), np.full(clean.shape, sigma**-2)
