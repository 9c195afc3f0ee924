"""Fitting (paper 2.2): settings and flags (``config``: ``FitConfig``), the Levenberg-Marquardt
start (``lm``), the MCMC (``mcmc``, over ``samplers``), catalogue combination (``catcomb``), one
galaxy and a batch (``batch``), K blended galaxies fitted at once (``multi``: ``fit_group``), the cube's fit stage (``cube``: ``xr.map_blocks``), the PSF as a
Gaussian mixture fitted to its image (``psf``: ``fit_psf_mixture``); the Gaussian-mixture engine
underneath (``gmix``)."""

from shapecube.fit.batch import fit_galaxies, fit_one
from shapecube.fit.config import FitConfig
from shapecube.fit.cube import fit_cube
from shapecube.fit.multi import fit_group
from shapecube.fit.psf import fit_psf_mixture

__all__ = ["FitConfig", "fit_cube", "fit_galaxies", "fit_group", "fit_one", "fit_psf_mixture"]
