"""Simulation (paper 2.1): the truth catalogue (``population``), the surveys (``survey``, Table 1;
``depth``, the zero points that reach a stated depth), the PSF (``psf``), the per-galaxy random
streams (``seeds``) and the GalSim stamps of the lazy cube (``stamps``: ``simulate``)."""

from shapecube.sim.stamps import SimConfig, simulate
from shapecube.sim.survey import EUCLID, LSST, Survey

__all__ = ["EUCLID", "LSST", "SimConfig", "Survey", "simulate"]
