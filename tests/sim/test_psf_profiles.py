"""The PSF profiles of shapecube.sim.psf (issue 21): sizes, shapes, the seeing scatter, the PSF
image the fitter will see, the refusals, and the default's bits.

References are independent of the code under test: FWHMs are measured on finely sampled images
(GalSim's ``Image.calculateFWHM`` and a numpy half-maximum radius), shapes with GalSim's adaptive
moments (``FindAdaptiveMom``), the scatter against the log-normal it should be.
"""

import json

import galsim
import numpy as np
import pytest

import shapecube as sc
from shapecube import settings
from shapecube.errors import ConfigError
from shapecube.sim.drawing import draw_stamp, galaxy_profile
from shapecube.sim.psf import galsim_psf, nominal_psf_fwhm, psf_fwhm_draws, psf_image
from shapecube.sim.stamps import SimConfig, simulate

LSST, EUCLID = sc.LSST, sc.EUCLID


def _fine(obj, fwhm, per_fwhm=60, extent=8.0):
    """``obj`` without pixel, sampled ``per_fwhm`` times per FWHM over ``extent`` FWHMs."""
    scale = fwhm / per_fwhm
    n = int(extent * per_fwhm) // 2 * 2
    return obj.drawImage(nx=n, ny=n, scale=scale, method="no_pixel")


def _half_max_diameter(im):
    """Twice the radius at which the azimuthally binned profile falls to half its peak (numpy)."""
    a = im.array
    n = a.shape[0]
    c = 0.5 * (n - 1)
    y, x = np.indices(a.shape)
    r = np.hypot(x - c, y - c) * im.scale
    edges = np.arange(0.0, r.max(), 0.5 * im.scale)
    idx = np.digitize(r.ravel(), edges)
    count = np.bincount(idx, None, len(edges) + 1)
    keep = count > 0
    prof = np.bincount(idx, a.ravel(), len(edges) + 1)[keep] / count[keep]
    rc = np.bincount(idx, r.ravel(), len(edges) + 1)[keep] / count[keep]
    half = 0.5 * prof[0]
    j = int(np.argmax(prof < half))
    return 2.0 * np.interp(half, [prof[j], prof[j - 1]], [rc[j], rc[j - 1]])


@pytest.mark.parametrize("survey,fwhm", [
    (LSST, 0.7), (LSST.replace(psf_profile="moffat"), 0.7), (LSST.replace(psf_profile="moffat", psf_beta=4.0), 0.55),
    (LSST.replace(psf_profile="kolmogorov"), 0.7), (LSST.replace(psf_profile="kolmogorov"), 0.45),
    (LSST.replace(psf_profile="kolmogorov", psf_nstruts=4), 0.6),
    (EUCLID.replace(psf_profile="airy", psf_jitter_fwhm=None, psf_fwhm=0.17), 0.17),
    (EUCLID.replace(psf_profile="gaussian", psf_fwhm=0.06), 0.06),
])
def test_drawn_fwhm_is_the_requested(survey, fwhm):
    psf = galsim_psf(survey, fwhm)
    im = _fine(psf, fwhm)
    assert im.calculateFWHM() == pytest.approx(fwhm, rel=0.01)
    assert _half_max_diameter(im) == pytest.approx(fwhm, rel=0.01)


@pytest.mark.parametrize("diam,fwhm", [(8.36, 0.8), (8.36, 0.45), (2.0, 0.3)])
def test_kolmogorov_solve_is_tight(diam, fwhm):
    """The atmosphere is solved so that the total is psf_fwhm: the obscured Airy's wings widen
    the core by ~1% even at 8.36 m, more where lambda/D is larger (2 m: 0.077")."""
    from shapecube.sim.psf import free_component_fwhm

    s = LSST.replace(psf_profile="kolmogorov", psf_diam_m=diam)
    assert _fine(galsim_psf(s, fwhm), fwhm, per_fwhm=60).calculateFWHM() == pytest.approx(fwhm, rel=2e-3)
    atmosphere = free_component_fwhm("kolmogorov", fwhm, s.psf_lam_nm, diam, s.psf_obscuration)
    naive = galsim.Convolve(galsim.Kolmogorov(fwhm=fwhm), galsim.Airy(lam=s.psf_lam_nm, diam=diam, obscuration=0.61))
    assert atmosphere < 0.995 * fwhm
    assert _fine(naive, fwhm, per_fwhm=60).calculateFWHM() > 1.005 * fwhm


def test_euclid_airy_has_the_in_flight_size():
    """Optics (1.2 m, 0.33, 725 nm) x the 0.10" jitter: ~0.15" before the pixel, ~0.16-0.17" with
    it (Cropper et al. 2025; arXiv:2503.15303); the recorded FWHM is the one drawn."""
    s = EUCLID.replace(psf_profile="airy")
    fwhm = nominal_psf_fwhm(s)
    assert 0.14 < fwhm < 0.16
    assert _fine(galsim_psf(s), fwhm).calculateFWHM() == pytest.approx(fwhm, rel=0.01)
    with_pixel = galsim.Convolve(galsim_psf(s), galsim.Pixel(s.pixel_scale))
    assert 0.155 < _fine(with_pixel, fwhm).calculateFWHM() < 0.18
    # struts (the SHE simulations' OpticalPSF) barely change it
    assert nominal_psf_fwhm(s.replace(psf_nstruts=3)) == pytest.approx(fwhm, rel=0.02)
    # with a given jitter, psf_fwhm does not set the size
    assert nominal_psf_fwhm(s.replace(psf_fwhm=0.3)) == fwhm


@pytest.mark.parametrize("survey", [LSST, LSST.replace(psf_profile="moffat"), LSST.replace(psf_profile="kolmogorov"),
                                    EUCLID.replace(psf_profile="airy")])
def test_psf_ellipticity_is_the_reduced_shear(survey):
    g = (0.06, -0.04)
    s = survey.replace(psf_e1=g[0], psf_e2=g[1])
    fwhm = nominal_psf_fwhm(s)
    shape = _fine(galsim_psf(s), fwhm, per_fwhm=20).FindAdaptiveMom().observed_shape
    assert (shape.g1, shape.g2) == pytest.approx(g, abs=1e-3)
    # the shear keeps the area: the round profile's FWHM is the recorded one
    assert nominal_psf_fwhm(s) == nominal_psf_fwhm(survey)


def test_default_psf_keeps_its_bits():
    assert galsim_psf(LSST) == galsim.Gaussian(sigma=LSST.psf_sigma)
    assert galsim_psf(LSST, LSST.psf_fwhm) == galsim.Gaussian(sigma=LSST.psf_sigma)
    sig = EUCLID.replace(psf_width_is="sigma")
    assert galsim_psf(sig, nominal_psf_fwhm(sig)) == galsim.Gaussian(sigma=sig.psf_fwhm)
    gal = galaxy_profile(0.4, 1.0, 0.2, np.array([0.1, 0.15]), LSST.electrons(22.0))
    old = galsim.Convolve(gal, galsim.Gaussian(sigma=LSST.psf_sigma)).drawImage(nx=32, ny=32, scale=0.2, method="auto")
    rng = galsim.BaseDeviate(7)
    old.addNoise(galsim.PoissonNoise(rng, sky_level=LSST.sky_electrons))
    np.testing.assert_array_equal(draw_stamp(LSST, gal, 7)[0], old.array)


def test_seeing_scatter_is_log_normal_and_seeded():
    s = LSST.replace(psf_fwhm_scatter=0.15)
    n = 4000
    f = psf_fwhm_draws(s, 5, np.arange(n))
    ln = np.log(f / 0.7)
    assert ln.std(ddof=1) == pytest.approx(0.15, abs=3 * 0.15 / np.sqrt(2 * n))
    assert ln.mean() == pytest.approx(0.0, abs=3 * 0.15 / np.sqrt(n))
    from scipy import stats

    assert stats.kstest(ln / 0.15, "norm").pvalue > 1e-3
    # per galaxy: any subset, in any order, gives the same values; another seed others
    idx = np.array([3999, 17, 2, 1000])
    np.testing.assert_array_equal(psf_fwhm_draws(s, 5, idx), f[idx])
    assert not np.array_equal(psf_fwhm_draws(s, 6, idx), f[idx])
    # no scatter: no draw, the nominal FWHM
    np.testing.assert_array_equal(psf_fwhm_draws(LSST, 5, idx), np.full(4, 0.7))


def test_cube_records_the_psf_and_redraws_it():
    cfg = SimConfig(lsst=LSST.replace(psf_profile="kolmogorov", psf_fwhm_scatter=0.1, psf_e1=0.02),
                    euclid=EUCLID.replace(psf_profile="airy", psf_e2=-0.01))
    cube = simulate(5, seed=4, chunk=3, config=cfg).compute()
    base = simulate(5, seed=4, chunk=3).compute()
    for name in ("lsst", "euclid"):
        assert cube[f"psf_fwhm_{name}"].attrs["units"] == "arcsec"
        assert cube[f"psf_e_{name}"].dims == ("galaxy", "component")
    np.testing.assert_array_equal(cube.psf_fwhm_lsst.values, psf_fwhm_draws(cfg.lsst, 4, np.arange(5)))
    assert len(np.unique(cube.psf_fwhm_lsst.values)) == 5
    np.testing.assert_array_equal(cube.psf_e_lsst.values, np.tile([0.02, 0.0], (5, 1)))
    np.testing.assert_array_equal(cube.psf_e_euclid.values, np.tile([0.0, -0.01], (5, 1)))
    np.testing.assert_array_equal(base.psf_fwhm_lsst.values, np.full(5, 0.7))
    np.testing.assert_array_equal(base.psf_fwhm_euclid.values, np.full(5, 0.06))
    # the truth is unchanged; the stamps are not
    np.testing.assert_array_equal(cube.e_lensed.values, base.e_lensed.values)
    assert not np.array_equal(cube.image_lsst.values, base.image_lsst.values)
    # the recorded settings + the per-galaxy FWHM redraw stamp 3 bit for bit
    rec = SimConfig.from_dict(json.loads(cube.attrs["simulation_config"]))
    k = 3
    gal = galaxy_profile(cube["size"].values[k], cube.sersic_n.values[k], float(np.hypot(*cube.e_true.values[k])),
                         cube.e_lensed.values[k], rec.lsst.electrons(cube.mag.values[k]))
    from shapecube.sim.seeds import galaxy_seed

    noisy, _ = draw_stamp(rec.lsst, gal, galaxy_seed(4, k, "noise:lsst"),
                          psf=galsim_psf(rec.lsst, float(cube.psf_fwhm_lsst.values[k])))
    np.testing.assert_array_equal((noisy / rec.lsst.electrons_per_flux_unit).astype(np.float32),
                                  cube.image_lsst.values[k])


@pytest.mark.parametrize("survey", [LSST, LSST.replace(psf_profile="kolmogorov", psf_e1=0.03),
                                    EUCLID.replace(psf_profile="airy")])
def test_psf_image(survey):
    one = psf_image(survey)
    assert one.shape == (survey.stamp_size,) * 2 and one.sum() == pytest.approx(1.0, abs=1e-12)
    ref = galsim_psf(survey).drawImage(nx=survey.stamp_size, ny=survey.stamp_size, scale=survey.pixel_scale,
                                       method="auto", dtype=np.float64).array
    np.testing.assert_allclose(one, ref / ref.sum(), rtol=1e-14, atol=0)
    # oversampled by 3 (odd: every third sample falls on a native pixel centre): the same function,
    # to the accuracy of GalSim's FFTs (folding and maxk thresholds 5e-3, 1e-3)
    three = psf_image(survey, oversample=3)
    assert three.shape == (3 * survey.stamp_size,) * 2 and three.sum() == pytest.approx(1.0, abs=1e-12)
    on_centres = three[1::3, 1::3]
    np.testing.assert_allclose(on_centres / on_centres.sum(), one, rtol=0, atol=1e-3 * one.max())
    assert not np.allclose(three[0::3, 0::3] / three[0::3, 0::3].sum(), one, rtol=0, atol=1e-2 * one.max())
    # centred like the stamps: at the image centre
    c = np.arange(3 * survey.stamp_size) - 0.5 * (3 * survey.stamp_size - 1)
    assert abs((three.sum(0) * c).sum()) < 1e-3 and abs((three.sum(1) * c).sum()) < 1e-3
    assert psf_image(survey, size=10).shape == (10, 10)


def test_psf_image_is_the_stamps_psf():
    """A point source drawn as a stamp is psf_image, up to the flux."""
    s = LSST.replace(psf_profile="moffat", psf_e2=0.05)
    point = galsim.DeltaFunction(flux=1.0)
    stamp, _ = draw_stamp(s, point, None, psf=galsim_psf(s, 0.65))  # drawn in float32, as the stamps
    np.testing.assert_allclose(stamp / stamp.sum(), psf_image(s, 0.65), rtol=0, atol=1e-6 * stamp.max() / stamp.sum())


@pytest.mark.parametrize("item,key", [
    ("lsst.psf_profile=gauss", "lsst.psf_profile"),
    ("lsst.psf_beta=1.0", "lsst.psf_beta"),
    ("euclid.psf_obscuration=1.0", "euclid.psf_obscuration"),
    ("lsst.psf_nstruts=-1", "lsst.psf_nstruts"),
    ("lsst.psf_lam_nm=-5", "lsst.psf_lam_nm"),
    ("euclid.psf_jitter_fwhm=0", "euclid.psf_jitter_fwhm"),
    ("lsst.psf_e1=1.2", "lsst.psf_e1"),
    ("lsst.psf_fwhm_scatter=-0.1", "lsst.psf_fwhm_scatter"),
])
def test_bad_psf_settings_name_the_key(item, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        settings.resolve(settings.parse_set([item]))


def test_psf_refusals():
    with pytest.raises(ConfigError, match="psf_fwhm_scatter"):
        EUCLID.replace(psf_profile="airy", psf_fwhm_scatter=0.1)
    EUCLID.replace(psf_profile="airy", psf_jitter_fwhm=None, psf_fwhm_scatter=0.1)  # solved jitter: allowed
    with pytest.raises(ConfigError, match="psf_lam_nm"):
        LSST.replace(psf_profile="kolmogorov", psf_lam_nm=None)
    with pytest.raises(ConfigError, match="psf_e1, psf_e2"):
        LSST.replace(psf_e1=0.8, psf_e2=0.8)
    # a total the optics alone exceed
    with pytest.raises(ConfigError, match="outside"):
        galsim_psf(EUCLID.replace(psf_profile="airy", psf_jitter_fwhm=None, psf_fwhm=0.1))
    # old records (no PSF fields) read back as the default Gaussian
    d = LSST.to_dict()
    for k in [k for k in d if k.startswith("psf_") and k != "psf_fwhm" and k != "psf_width_is"]:
        del d[k]
    assert sc.Survey.from_dict(d) == LSST
