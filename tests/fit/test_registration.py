"""The fits through each frame's known WCS (issue 21 item 3, docs/decisions.md#registration):
noiseless stamps of a galaxy drawn by GalSim in rotated, offset frames give back the true sky-frame
e in every method; a wrong assumed offset costs the joint fit; the PSF, fixed in the detector, is
rotated into the sky frame; the cube's registration reaches the fitter."""

import math

import galsim
import numpy as np
import pytest

from shapecube.fit import batch
from shapecube.fit.batch import fit_galaxies, moments_start
from shapecube.fit.config import FitConfig, make_stampset, wcs_jacobian
from shapecube.fit.cube import fit_block
from shapecube.fit.gmix.psfmix import PsfMixture
from shapecube.fit.lm import _lm_on_stampset, start_point
from shapecube.fit.psf import exact_gaussian_psf
from shapecube.schema import METHODS
from shapecube.sim.stamps import SimConfig, simulate
from shapecube.sim.survey import EUCLID, LSST

#: a Gaussian galaxy, fitted with the one-Gaussian model: the fit is exact up to the pixel (the
#: model's h^2 / 12 for GalSim's box)
E_TRUE = np.array([0.25, -0.12])
SIGMA, FLUX = 0.4, 100.0
CONFIG = FitConfig(model="gauss", pixel_response=True, nwalkers=12, nburn=2, nsteps=2, thin=1)
#: the frames: (theta, offset) per survey, sub-pixel offsets
FRAMES = {"lsst": (5.06, np.array([0.0616, 0.0031])), "euclid": (1.80, np.array([-0.0446, -0.0117]))}


def _surveys(psf_e=(0.0, 0.0)):
    return {"lsst": LSST.replace(psf_e1=psf_e[0], psf_e2=psf_e[1]),
            "euclid": EUCLID.replace(psf_e1=psf_e[0], psf_e2=psf_e[1])}


def _stamps(surveys, frames):
    """Noiseless stamps (F0 arcsec^-2) by GalSim: the galaxy rotated by -theta and shifted by the
    offset (arcsec) by hand; the PSF as the survey has it (unrotated, the detector's)."""
    ims, wts = {}, {}
    for s, sv in surveys.items():
        theta, off = frames[s]
        gal = galsim.Gaussian(sigma=SIGMA, flux=FLUX).shear(g1=E_TRUE[0], g2=E_TRUE[1])
        gal = gal.rotate(-theta * galsim.radians).shift(*off)
        psf = galsim.Gaussian(sigma=sv.psf_sigma).shear(g1=sv.psf_e1, g2=sv.psf_e2)
        n = sv.stamp_size
        ims[s] = galsim.Convolve(gal, psf).drawImage(nx=n, ny=n, scale=sv.pixel_scale).array / sv.pixel_scale**2
        wts[s] = np.full((n, n), 1e4)
    return ims, wts


def _lm(names, surveys, ims, wts, wcs, rotate_psf=True):
    psfs = {s: exact_gaussian_psf(surveys[s]) for s in names}
    if rotate_psf or wcs is None:
        ss = make_stampset({s: ims[s] for s in names}, {s: wts[s] for s in names}, surveys, CONFIG, psfs=psfs,
                           wcs=None if wcs is None else {s: wcs[s] for s in names})
    else:  # the PSF left in the detector frame: what the StampSet must not be given
        from shapecube.fit.gmix.stamps import StampSet

        ss = StampSet([ims[s] for s in names], [wts[s] for s in names], [surveys[s].pixel_scale for s in names],
                      psfs=[psfs[s] for s in names], model="gauss", pixel_response=True,
                      jacobians=[wcs_jacobian(surveys[s].pixel_scale, *wcs[s]) for s in names])
    p, _, flags = _lm_on_stampset(ss, start_point(ss, np.zeros(2)), CONFIG)
    assert flags == 0
    return p, float(np.sum(ss.residuals(p) ** 2))


METHOD_SURVEYS = {"lsst": ["lsst"], "euclid": ["euclid"], "jointpix": ["lsst", "euclid"]}


@pytest.mark.parametrize("psf_e", [(0.0, 0.0), (0.05, 0.03)], ids=["round-psf", "sheared-psf"])
@pytest.mark.parametrize("method", list(METHOD_SURVEYS))
def test_noiseless_fit_of_rotated_offset_stamps_recovers_the_sky_frame_e(method, psf_e):
    surveys = _surveys(psf_e)
    ims, wts = _stamps(surveys, FRAMES)
    p, _ = _lm(METHOD_SURVEYS[method], surveys, ims, wts, FRAMES)
    assert np.abs(p[2:4] - E_TRUE).max() < 1e-3, p
    np.testing.assert_allclose(p[:2], 0.0, atol=1e-3)  # the centre in the sky frame: the galaxy
    # without the WCS the same stamps give the frame's e, rotated: far off
    p_frame, _ = _lm(METHOD_SURVEYS[method], surveys, ims, wts, None)
    assert np.abs(p_frame[2:4] - E_TRUE).max() > 0.1


@pytest.mark.parametrize("method", ["lsst", "jointpix"])
def test_the_detector_frame_psf_must_be_rotated_into_the_sky_frame(method):
    """With a sheared PSF fixed in the detector, fitting through the unrotated PSF biases e."""
    surveys = _surveys((0.05, 0.03))
    ims, wts = _stamps(surveys, FRAMES)
    p, _ = _lm(METHOD_SURVEYS[method], surveys, ims, wts, FRAMES, rotate_psf=False)
    assert np.abs(p[2:4] - E_TRUE).max() > 2e-3


def test_psf_mixture_rotation_is_galsims():
    """PsfMixture.rotated against GalSim's rotation of a sheared Gaussian (its moments)."""
    mix = PsfMixture(np.array([0.7, 0.3]), np.array([[0.01, 0.0], [-0.02, 0.03]]),
                     np.array([[0.04, 0.01, 0.03], [0.09, -0.02, 0.05]]))
    theta = 0.9
    rot = mix.rotated(theta)
    g = complex(*mix.e)
    assert abs(complex(*rot.e) - g * np.exp(2j * theta)) < 1e-12
    assert abs(rot.T - mix.T) < 1e-14
    ref = galsim.Gaussian(sigma=0.2).shear(g1=0.1, g2=0.05).rotate(theta * galsim.radians)
    one = PsfMixture.gaussian(0.2)
    s = galsim.Shear(g1=0.1, g2=0.05)
    A = s.getMatrix()
    cov = 0.04 * A @ A.T
    sheared = PsfMixture(np.ones(1), np.zeros((1, 2)), np.array([[cov[0, 0], cov[0, 1], cov[1, 1]]]))
    got = sheared.rotated(theta)
    moments = ref.drawImage(nx=200, ny=200, scale=0.01, method="no_pixel").FindAdaptiveMom()
    assert abs(complex(*got.e) - complex(moments.observed_shape.g1, moments.observed_shape.g2)) < 1e-4
    np.testing.assert_allclose(one.rotated(theta).covariances, one.covariances, rtol=1e-14, atol=1e-18)


def test_a_registration_error_costs_the_joint_fit():
    """The fitter's offsets wrong by 0.05" per axis (one draw of the error model): the two stamps
    disagree on the centre, so the joint fit's chi^2 and |e - e_true| grow (numbers in
    docs/decisions.md#registration); a single survey just moves its centre."""
    surveys = _surveys()
    ims, wts = _stamps(surveys, FRAMES)
    rng = np.random.default_rng(3)
    wrong = {s: (theta, off + rng.normal(0.0, 0.05, 2)) for s, (theta, off) in FRAMES.items()}
    p0, chi0 = _lm(["lsst", "euclid"], surveys, ims, wts, FRAMES)
    p1, chi1 = _lm(["lsst", "euclid"], surveys, ims, wts, wrong)
    de0, de1 = np.abs(p0[2:4] - E_TRUE).max(), np.abs(p1[2:4] - E_TRUE).max()
    print(f"joint: chi2 {chi0:.3g} -> {chi1:.3g}, max |e - e_true| {de0:.2e} -> {de1:.2e}")
    assert chi1 > 100 * chi0 and de1 > 10 * de0 and de1 > 1e-3
    for s in ("lsst", "euclid"):  # one stamp alone: the error is a shift of its centre
        pa, chia = _lm([s], surveys, ims, wts, FRAMES)
        pb, chib = _lm([s], surveys, ims, wts, wrong)
        np.testing.assert_allclose(pb[2:4], pa[2:4], atol=1e-6)
        assert chib == pytest.approx(chia, rel=1e-3, abs=1e-3)


def test_moments_start_rotates_the_frames_shape_to_the_sky():
    surveys = _surveys()
    ims, _ = _stamps(surveys, FRAMES)
    aligned, _ = _stamps(surveys, {s: (0.0, np.zeros(2)) for s in surveys})
    for s in surveys:
        got = moments_start({s: ims[s]}, surveys, {s: FRAMES[s][0]})
        ref = moments_start({s: aligned[s]}, surveys)
        assert np.abs(got - ref).max() < 2e-3 and np.abs(moments_start({s: ims[s]}, surveys) - ref).max() > 0.05


def test_fit_galaxies_through_the_wcs_gives_the_sky_e_from_either_start():
    surveys = _surveys()
    ims, wts = _stamps(surveys, FRAMES)
    images = {s: ims[s][None] for s in surveys}
    weights = {s: wts[s][None] for s in surveys}
    wcs = {s: (np.array([FRAMES[s][0]]), FRAMES[s][1][None]) for s in surveys}
    for start in ("truth", "moments"):
        res = fit_galaxies(images, weights, np.zeros((1, 2)), np.array([0]), 1, config=CONFIG.replace(start=start),
                           surveys=surveys, wcs=wcs)
        for m in METHOD_SURVEYS:
            assert np.abs(res["e_lm"][0, METHODS.index(m)] - E_TRUE).max() < 1e-3, (start, m)


def test_the_cube_registration_reaches_the_fitter(monkeypatch):
    """fit_block hands the truth's rotation and ASSUMED offset to fit_galaxies; nothing for aligned frames."""
    seen = {}

    def spy(*args, **kw):
        seen["wcs"] = kw.get("wcs")
        raise RuntimeError("stop")

    monkeypatch.setattr(batch, "fit_galaxies", spy)
    config_json = '{"nwalkers": 12}'
    for cfg in (SimConfig(), SimConfig(registration="random", registration_error=0.05)):
        cube = simulate(2, seed=5, chunk=2, config=cfg)
        block = cube.compute()
        with pytest.raises(RuntimeError, match="stop"):
            fit_block(block, 5, config_json)
        if not cfg.registered:
            assert seen["wcs"] is None
            continue
        for s in ("lsst", "euclid"):
            theta, off = seen["wcs"][s]
            np.testing.assert_array_equal(theta, block[f"wcs_rotation_{s}"].values)
            np.testing.assert_array_equal(off, block[f"wcs_assumed_offset_{s}"].values)
            assert not np.array_equal(off, block[f"wcs_offset_{s}"].values)
    assert math.isfinite(float(block.wcs_rotation_lsst.values[0]))
