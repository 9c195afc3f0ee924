"""The point-spread function each survey's stamps are drawn with (paper Table 1: a round Gaussian)."""

from __future__ import annotations

import galsim

from shapecube.sim.survey import Survey


def galsim_psf(survey: Survey) -> galsim.GSObject:
    return galsim.Gaussian(sigma=survey.psf_sigma)
