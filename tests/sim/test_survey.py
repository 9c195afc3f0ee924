import math

import numpy as np
import pytest

import shapecube as sc
from shapecube.sim.depth import aperture_snr, euclid_depth_zeta
from shapecube.sim.population import load_default_catalogue
from shapecube.sim.survey import sky_electrons_per_pixel


def test_lsst_sky_from_appendix_a():
    # paper Appendix A: zeta = 0.999, m0 = 24, m_sky = 20.5, T = 30 s, D = 6.423 m, 0.2" pixels
    sky = sky_electrons_per_pixel(20.5, 0.999, 6.423, 30.0, 0.2)
    assert sky == pytest.approx(975.7, rel=1e-3)
    assert sc.LSST.area == pytest.approx(32.4, rel=1e-3)
    assert sc.LSST.sky_per_exposure == pytest.approx(sky, rel=1e-3)


def test_lsst_galaxy_electrons():
    m = np.array([20.0, 24.0, 25.2])
    s0 = 0.999 * math.pi * (6.423 / 2) ** 2
    expected = s0 * 30 * 540 * 10 ** (-0.4 * (m - 24))
    np.testing.assert_allclose(sc.LSST.electrons(m), expected, rtol=1e-12)


def test_common_flux_unit():
    # the rescaling makes an AB 24 source have total flux 1 F0 in both surveys
    for s in (sc.LSST, sc.EUCLID):
        assert s.electrons(24.0) / (s.electrons_per_flux_unit / s.pixel_area) == pytest.approx(1.0)


def test_euclid_depth():
    """The chosen zeta puts the Cropper et al. (2016) 10-sigma depth (FWHM 0.3" galaxy, 1.3"
    aperture) at AB 24.5: re-derived here, and the S/N curve crosses 10 within 0.01 mag."""
    assert euclid_depth_zeta() == pytest.approx(sc.EUCLID.zeta, rel=1e-3)
    mags = np.linspace(24.0, 25.0, 101)
    snr = aperture_snr(sc.EUCLID, mags)
    crossing = np.interp(10.0, snr[::-1], mags[::-1])
    assert abs(crossing - 24.5) < 0.01


def test_euclid_typical_galaxy_depth():
    """A typical galaxy at m ~ 24.5 (median size and Sersic index of the catalogue there) reaches
    S/N = 10 in the same aperture within 0.25 mag of 24.5: the tolerance is the depth's
    sensitivity to size (an FWHM 0.3" exponential vs the catalogue's median profile)."""
    cat = load_default_catalogue()
    sel = (cat.mag > 24.4) & (cat.mag < 24.6)
    hlr = float(np.median(cat.size[sel] * np.sqrt(cat.q[sel])))
    n = float(np.median(np.clip(cat.sersic_n[sel], 0.3, 6)))
    mags = np.linspace(23.5, 25.5, 201)
    snr = aperture_snr(sc.EUCLID, mags, hlr=hlr, sersic_n=round(n * 20) / 20)
    crossing = np.interp(10.0, snr[::-1], mags[::-1])
    assert abs(crossing - 24.5) < 0.25


@pytest.mark.parametrize("field,value", [("pixel_scale", 0.0), ("pixel_scale", -0.1), ("psf_fwhm", float("nan")),
                                         ("stamp_size", 0), ("zeta", -1.0), ("psf_width_is", "hwhm")])
def test_bad_survey_refused(field, value):
    with pytest.raises(sc.ConfigError, match=field):
        sc.LSST.replace(**{field: value})


def test_surveys_are_immutable():
    import dataclasses

    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.LSST.pixel_scale = 0.3
