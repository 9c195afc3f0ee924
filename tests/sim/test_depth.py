"""Named depth definitions of the zero point (shapecube.sim.depth): each reproduces its own
definition, S/N = 10 at AB 24.5 by its own measure."""

import numpy as np
import pytest

import shapecube as sc
from shapecube import settings as config
from shapecube.sim.depth import DEPTH_MAG, aperture_snr, depth_zeta, s2n_w_sample, with_depth
from shapecube.sim.drawing import draw_stamp, galaxy_profile
from shapecube.sim.survey import sky_electrons_per_pixel


def test_aperture_definition_is_the_builtin_zeta():
    """The built-in Euclid zeta is the "aperture" definition's value, and with it the FWHM 0.3"
    exponential has aperture S/N 10 at 24.5 (to the 5-digit rounding)."""
    assert sc.EUCLID.depth_definition == "aperture"
    assert depth_zeta(sc.EUCLID, "aperture") == sc.EUCLID.zeta
    assert float(aperture_snr(sc.EUCLID, DEPTH_MAG)) == pytest.approx(10.0, rel=1e-4)


def test_sky_definition():
    """zeta from the sky: the stated 114 e-/pixel per exposure is the cited VIS sky brightness
    seen with that zeta; for LSST it gives back Appendix A's zeta = 0.999."""
    euclid = with_depth(sc.EUCLID, "sky")
    assert euclid.depth_definition == "sky" and euclid.zeta != sc.EUCLID.zeta
    sky = sky_electrons_per_pixel(euclid.sky_brightness, euclid.zeta, euclid.mirror_diameter,
                                  euclid.exposure_time, euclid.pixel_scale)
    assert sky == pytest.approx(114.0, rel=1e-4)
    assert depth_zeta(sc.LSST, "sky") == pytest.approx(0.999, rel=1e-3)
    with pytest.raises(sc.ConfigError, match="sky_brightness"):
        depth_zeta(sc.EUCLID.replace(sky_brightness=None), "sky")


def test_s2n_w_definition():
    """With the "s2n_w" zeta the median weighted S/N sum(d m w)/sqrt(sum(m^2 w)) of the
    catalogue's galaxies at 24.5 is 10, recomputed here from the stamps as the simulation draws
    them (in stamp units, noiseless d = m, sky weights). A small sample (the 10 closest to 24.5)
    keeps it cheap."""
    n = 10
    zeta = depth_zeta(sc.EUCLID, "s2n_w", n_galaxies=n)
    euclid = sc.EUCLID.replace(zeta=zeta)
    sample = s2n_w_sample(n)
    assert np.all(np.abs(sample["mag"] - DEPTH_MAG) < 0.01)
    s2n = []
    epfu = euclid.electrons_per_flux_unit
    w = epfu**2 / euclid.sky_electrons
    for k in range(n):
        gal = galaxy_profile(sample["size"][k], sample["sersic_n"][k], sample["e_abs"][k], sample["e"][k],
                             float(euclid.electrons(DEPTH_MAG)))
        m = draw_stamp(euclid, gal, None)[0] / epfu
        s2n.append((m * m * w).sum() / np.sqrt((m * m * w).sum()))
    assert float(np.median(s2n)) == pytest.approx(10.0, rel=2e-4)


def test_definition_through_settings():
    """Setting a definition derives zeta; a zeta given directly wins and records 'given'."""
    sim, _ = config.resolve(config.parse_set(["euclid.depth_definition=sky"]))
    assert sim.euclid.zeta == depth_zeta(sc.EUCLID, "sky") and sim.euclid.depth_definition == "sky"
    sim, _ = config.resolve(config.parse_set(["euclid.depth_definition=sky", "euclid.zeta=3.0"]))
    assert sim.euclid.zeta == 3.0 and sim.euclid.depth_definition == "given"
    sim, _ = config.resolve({})
    assert sim.euclid == sc.EUCLID
    with pytest.raises(sc.ConfigError, match="euclid.depth_definition"):
        config.resolve(config.parse_set(["euclid.depth_definition=deep"]))
