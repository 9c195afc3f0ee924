"""LSST-like and Euclid-like instrument descriptions (paper Table 1) and the flux model.

Fluxes follow the paper's Appendix A: a source of AB magnitude ``m`` gives
``s = s0 * T * 10**(-0.4 * (m - m0))`` electrons in an exposure of ``T`` seconds, with
``s0 = zeta * A`` (``A`` the collecting area of the effective mirror diameter). The sky per pixel
is the same formula with the sky surface brightness times the pixel area.

The common flux unit of the stamps ("F0") is the flux of an AB magnitude ``m0 = 24`` source: a
stamp pixel holds surface brightness in F0 per square arcsecond, obtained from electrons by
dividing by ``s0 * T_total * pixel_area``. The same galaxy therefore has the same total flux
``F = 10**(-0.4 (m - 24))`` F0 in both surveys, as the joint-pixel fit requires.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass

from shapecube.errors import ConfigError

__all__ = ["Survey", "LSST", "EUCLID", "SURVEY_NAMES", "DEPTH_DEFINITIONS", "PSF_PROFILES", "FWHM_TO_SIGMA", "sky_electrons_per_pixel"]

#: sigma = FWHM * FWHM_TO_SIGMA for a Gaussian.
FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))

#: How a survey's zeta is obtained (``shapecube.sim.depth``): given as a number, or derived so that
#: the survey reaches S/N 10 at AB 24.5 in a 1.3" aperture ("aperture"), the median ideal s2n_w of
#: the catalogue's galaxies at 24.5 is 10 ("s2n_w"), or the sky per pixel matches the sky
#: brightness ("sky").
DEPTH_DEFINITIONS = ("given", "aperture", "s2n_w", "sky")

#: The PSF profiles a survey's stamps may be drawn with (``shapecube.sim.psf``).
PSF_PROFILES = ("gaussian", "moffat", "kolmogorov", "airy")


def sky_electrons_per_pixel(
    m_sky: float, zeta: float, diameter: float, exposure: float, pixel_scale: float, m0: float = 24.0
) -> float:
    """Sky electrons per pixel in one exposure (paper eq. A1).

    m_sky: sky surface brightness (AB mag / arcsec^2); zeta: e-/(m^2 s) for an ``m0`` source;
    diameter: effective mirror diameter (m); exposure (s); pixel_scale (arcsec/pixel).
    """
    area = math.pi * (diameter / 2.0) ** 2
    return zeta * area * exposure * 10.0 ** (-0.4 * (m_sky - m0)) * pixel_scale**2


@dataclass(frozen=True)
class Survey:
    """An immutable description of one survey's imaging (paper Table 1).

    Attributes (units): name; pixel_scale (arcsec/pixel); stamp_size (pixels per side);
    psf_fwhm (arcsec, the circular Gaussian PSF's "width", see ``psf_width_is``);
    mirror_diameter (m); n_exposures; exposure_time (s per exposure);
    sky_per_exposure (e-/pixel per exposure); zeta (e-/(m^2 s) for an AB ``m0`` source);
    m0 (AB mag); psf_width_is ("fwhm" or "sigma": how ``psf_fwhm`` is read, docs/decisions.md#surveys);
    draw_method (GalSim drawing: "fft" or "phot", see ``simulate``);
    depth_definition: how ``zeta`` was obtained, one of :data:`DEPTH_DEFINITIONS`: "given"
    (a number, e.g. LSST's Appendix A value) or a named depth definition ("aperture", "s2n_w",
    "sky") from which ``shapecube.sim.depth.with_depth`` derives zeta; the Survey records it and does
    not re-derive zeta itself (``shapecube.settings`` does when the definition is set);
    sky_brightness: sky surface brightness (AB mag / arcsec^2) behind ``sky_per_exposure``, used
    by the "sky" definition (None: not known).

    The PSF (``shapecube.sim.psf``, docs/decisions.md#psf): psf_profile, one of
    :data:`PSF_PROFILES` ("gaussian", the paper's, is the default; every profile is allowed for
    both surveys: "kolmogorov" is meant for the ground, "airy" for space); psf_beta (the Moffat
    index); psf_lam_nm (nm), psf_diam_m (m, the aperture that diffracts: not the effective
    ``mirror_diameter`` of the photometry), psf_obscuration (linear fraction), psf_nstruts: the
    optics of "kolmogorov" and "airy"; psf_jitter_fwhm (arcsec): the Gaussian of "airy" (None:
    solved so that the total FWHM is psf_fwhm); psf_e1, psf_e2: the PSF's reduced shear g;
    psf_fwhm_scatter: sigma of ln FWHM from galaxy to galaxy (0: the same PSF for all).
    """

    name: str
    pixel_scale: float
    stamp_size: int
    psf_fwhm: float
    mirror_diameter: float
    n_exposures: int
    exposure_time: float
    sky_per_exposure: float
    zeta: float
    m0: float = 24.0
    psf_width_is: str = "fwhm"
    draw_method: str = "fft"
    depth_definition: str = "given"
    sky_brightness: float | None = None
    psf_profile: str = "gaussian"
    psf_beta: float = 2.5
    psf_lam_nm: float | None = None
    psf_diam_m: float | None = None
    psf_obscuration: float = 0.0
    psf_nstruts: int = 0
    psf_jitter_fwhm: float | None = None
    psf_e1: float = 0.0
    psf_e2: float = 0.0
    psf_fwhm_scatter: float = 0.0

    def __post_init__(self):
        for field in ("pixel_scale", "psf_fwhm", "mirror_diameter", "exposure_time", "zeta"):
            value = getattr(self, field)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value > 0):
                raise ConfigError(f"Survey {self.name!r}: {field} must be a positive number, got {value!r}")
        if not (isinstance(self.stamp_size, numbers.Integral) and self.stamp_size >= 4):
            raise ConfigError(f"Survey {self.name!r}: stamp_size must be an integer >= 4, got {self.stamp_size!r}")
        if not (isinstance(self.n_exposures, numbers.Integral) and self.n_exposures >= 1):
            raise ConfigError(f"Survey {self.name!r}: n_exposures must be an integer >= 1, got {self.n_exposures!r}")
        if not (math.isfinite(self.sky_per_exposure) and self.sky_per_exposure >= 0):
            raise ConfigError(f"Survey {self.name!r}: sky_per_exposure must be >= 0, got {self.sky_per_exposure!r}")
        if self.psf_width_is not in ("fwhm", "sigma"):
            raise ConfigError(f"Survey {self.name!r}: psf_width_is must be 'fwhm' or 'sigma', got {self.psf_width_is!r}")
        if self.draw_method not in ("fft", "phot"):
            raise ConfigError(f"Survey {self.name!r}: draw_method must be 'fft' or 'phot', got {self.draw_method!r}")
        if self.depth_definition not in DEPTH_DEFINITIONS:
            raise ConfigError(f"Survey {self.name!r}: depth_definition must be one of {DEPTH_DEFINITIONS}, "
                              f"got {self.depth_definition!r}")
        if self.sky_brightness is not None and not (
                isinstance(self.sky_brightness, numbers.Real) and math.isfinite(self.sky_brightness)):
            raise ConfigError(f"Survey {self.name!r}: sky_brightness must be a finite number (AB mag/arcsec^2) "
                              f"or None, got {self.sky_brightness!r}")
        self._check_psf()

    def _check_psf(self):
        """The PSF fields (``shapecube.sim.psf``): each refusal names its field."""
        def bad(field, must):
            return ConfigError(f"Survey {self.name!r}: {field} must be {must}, got {getattr(self, field)!r}")

        def real(value):
            return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)

        if self.psf_profile not in PSF_PROFILES:
            raise bad("psf_profile", f"one of {PSF_PROFILES}")
        if not (real(self.psf_beta) and self.psf_beta > 1.1):
            raise bad("psf_beta", "a number > 1.1 (GalSim's untruncated Moffat)")
        optics = self.psf_profile in ("kolmogorov", "airy")
        for field in ("psf_lam_nm", "psf_diam_m"):
            value = getattr(self, field)
            if value is None and optics:
                raise bad(field, f"set (a positive number) for psf_profile {self.psf_profile!r}")
            if value is not None and not (real(value) and value > 0):
                raise bad(field, "a positive number or None")
        if not (real(self.psf_obscuration) and 0 <= self.psf_obscuration < 1):
            raise bad("psf_obscuration", "a number in [0, 1)")
        if not (isinstance(self.psf_nstruts, numbers.Integral) and not isinstance(self.psf_nstruts, bool)
                and self.psf_nstruts >= 0):
            raise bad("psf_nstruts", "an integer >= 0")
        if self.psf_jitter_fwhm is not None and not (real(self.psf_jitter_fwhm) and self.psf_jitter_fwhm > 0):
            raise bad("psf_jitter_fwhm", "a positive number (arcsec) or None")
        for field in ("psf_e1", "psf_e2"):
            if not real(getattr(self, field)):
                raise bad(field, "a finite number")
        if not math.hypot(self.psf_e1, self.psf_e2) < 1:
            raise ConfigError(f"Survey {self.name!r}: psf_e1, psf_e2 must have |g| < 1, got "
                              f"({self.psf_e1!r}, {self.psf_e2!r})")
        if not (real(self.psf_fwhm_scatter) and self.psf_fwhm_scatter >= 0):
            raise bad("psf_fwhm_scatter", "a number >= 0 (the sigma of ln FWHM)")
        if self.psf_fwhm_scatter and self.psf_profile == "airy" and self.psf_jitter_fwhm is not None:
            raise ConfigError(f"Survey {self.name!r}: psf_fwhm_scatter must be 0 for psf_profile 'airy' with a given "
                              "psf_jitter_fwhm (the optics and the jitter fix the size; set psf_jitter_fwhm = none to "
                              "solve it from psf_fwhm)")

    # --- geometry -----------------------------------------------------------------------
    @property
    def psf_sigma(self) -> float:
        """The PSF Gaussian's sigma (arcsec)."""
        return self.psf_fwhm * FWHM_TO_SIGMA if self.psf_width_is == "fwhm" else self.psf_fwhm

    @property
    def psf_T(self) -> float:
        """The PSF's T = Irr + Icc = 2 sigma^2 (arcsec^2)."""
        return 2.0 * self.psf_sigma**2

    @property
    def pixel_area(self) -> float:
        """arcsec^2 per pixel."""
        return self.pixel_scale**2

    @property
    def stamp_side(self) -> float:
        """The stamp's angular side (arcsec)."""
        return self.stamp_size * self.pixel_scale

    # --- photometry ---------------------------------------------------------------------
    @property
    def area(self) -> float:
        """Collecting area (m^2) of the effective mirror diameter."""
        return math.pi * (self.mirror_diameter / 2.0) ** 2

    @property
    def s0(self) -> float:
        """Electrons per second from a source of AB magnitude m0."""
        return self.zeta * self.area

    @property
    def total_exposure(self) -> float:
        """Total exposure time (s) of the co-add."""
        return self.n_exposures * self.exposure_time

    @property
    def sky_electrons(self) -> float:
        """Total sky (e-/pixel) of the co-add."""
        return self.n_exposures * self.sky_per_exposure

    def electrons(self, mag):
        """Total electrons of a source of AB magnitude ``mag`` in the co-add (array-friendly)."""
        return self.s0 * self.total_exposure * 10.0 ** (-0.4 * (mag - self.m0))

    @property
    def electrons_per_flux_unit(self) -> float:
        """Electrons per pixel for a surface brightness of 1 F0 / arcsec^2: the stamp rescaling
        (stamp = electrons / electrons_per_flux_unit)."""
        return self.s0 * self.total_exposure * self.pixel_area

    @property
    def zero_point_ab(self) -> float:
        """AB magnitude giving 1 e-/s."""
        return self.m0 + 2.5 * math.log10(self.s0)

    def replace(self, **changes) -> Survey:
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Survey:
        """The inverse of ``to_dict``. Fields missing from ``d`` (records written before the field
        existed) take the value of the built-in survey of the same name, which is what such a
        run used, else the field's default."""
        base = SURVEYS.get(d.get("name"))
        if base is not None:
            d = {**base.to_dict(), **d}
        return cls(**d)


#: LSST-like i band (paper Table 1 and Appendix A; zeta, m0 from Jones 2017 via the paper).
LSST = Survey(
    name="lsst",
    pixel_scale=0.2,
    stamp_size=32,
    psf_fwhm=0.7,
    mirror_diameter=6.423,
    n_exposures=540,
    exposure_time=30.0,
    sky_per_exposure=975.7,
    zeta=0.999,
    m0=24.0,
    draw_method="fft",
    depth_definition="given",
    sky_brightness=20.5,  # i band, Appendix A (with zeta = 0.999 it gives the 975.7 e-/pixel)
    # the optics of psf_profile = "kolmogorov": Rubin's 8.36 m primary with a 0.61 linear central
    # obscuration (the values of issue 21; Ivezic et al. 2019, ApJ 873, 111, describe the 8.4 m primary
    # of 6.4 m effective diameter), at 750 nm, the middle of the i band (~690-820 nm); the spider is left
    # out (thin vanes change the core little)
    psf_lam_nm=750.0,
    psf_diam_m=8.36,
    psf_obscuration=0.61,
)

#: Euclid VIS zero point. The paper gives none (docs/decisions.md#surveys). We choose zeta such that a
#: galaxy of FWHM 0.3" (convolved with the 0.06" PSF) at AB 24.5 reaches S/N = 10 in a 1.3"
#: diameter aperture in the 3 x 565 s co-add with the paper's sky of 114 e-/pixel/exposure:
#: the definition of the VIS 10-sigma extended-source depth in Cropper et al. (2016, SPIE 9904,
#: 99040Q; repeated in Euclid Collaboration: Cropper et al. 2025, A&A 697, A2). The value is
#: derived (and re-derived in the tests) by ``shapecube.sim.depth.euclid_depth_zeta``; it
#: corresponds to an AB zero point of 25.00 for 1 e-/s (``Survey.zero_point_ab``). The galaxy
#: profile for 'FWHM 0.3"' is our choice: an exponential disk of that FWHM.
EUCLID_ZETA = 2.5107  # e-/(m^2 s) at AB 24 (AB zero point 25.00 for 1 e-/s); tests/test_survey.py

#: VIS sky (zodiacal light) surface brightness for the "sky" depth definition, AB mag/arcsec^2:
#: the level of the VIS background away from the ecliptic used in Euclid's survey planning,
#: ~22.3-22.4 in the VIS band (Euclid Collaboration: Borlaff et al. 2022, A&A 657, A92, sect. 2,
#: model the VIS background at L2; see docs/configuration.md for how the number was chosen and
#: its uncertainty). Only ``depth_definition = "sky"`` uses it.
EUCLID_SKY_BRIGHTNESS = 22.33

EUCLID = Survey(
    name="euclid",
    pixel_scale=0.1,
    stamp_size=64,
    psf_fwhm=0.06,
    mirror_diameter=1.13,
    n_exposures=3,
    exposure_time=565.0,
    sky_per_exposure=114.0,
    zeta=EUCLID_ZETA,
    m0=24.0,
    draw_method="phot",
    depth_definition="aperture",
    sky_brightness=EUCLID_SKY_BRIGHTNESS,
    # the optics of psf_profile = "airy": the 1.2 m primary, central obscuration 0.33, at 725 nm (the
    # middle of the VIS band, 550-900 nm), as the Euclid SHE simulations' OpticalPSF (which adds 3 struts:
    # psf_nstruts = 3); the 0.10" Gaussian for jitter and charge diffusion brings the total to ~0.15"
    # before the pixel, the in-flight VIS PSF of ~0.16" with it (Cropper et al. 2025, A&A 697, A2;
    # arXiv:2503.15303)
    psf_lam_nm=725.0,
    psf_diam_m=1.2,
    psf_obscuration=0.33,
    psf_jitter_fwhm=0.10,
)

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
#: the surveys of a run, in the order of their variables and loops
SURVEY_NAMES = tuple(SURVEYS)
