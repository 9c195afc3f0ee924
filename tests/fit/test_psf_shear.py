"""Paired +/- shear regression with realistic PSFs fitted as Gaussian mixtures.

The design is that of the metacalibration / metadetect shear tests (Sheldon & Huff 2017, ApJ
841, 24; Sheldon et al. 2020, ApJ 902, 138): every galaxy is drawn twice, sheared by +g and by
-g, and the shear response is read from the difference of the two fits, which cancels
everything even in g (the intrinsic shape, and here also any additive bias); the galaxies come
in rotated sets so that the intrinsic shapes cancel in the mean.

The stamps. Bright exponential galaxies (``galsim.Exponential``, half-light radius HLR = 0.8"
before shearing, magnitude 20) drawn WITHOUT noise (``draw_stamp(survey, galaxy, seed=None)``)
through

* LSST with ``psf_profile = "kolmogorov"`` (0.7" total FWHM: Kolmogorov (x) obscured Airy of
  8.36 m at 750 nm), 32 x 32 pixels of 0.2";
* Euclid with ``psf_profile = "airy"`` (obscured 1.2 m Airy at 725 nm (x) the 0.10" jitter
  Gaussian: ~0.15" FWHM), 64 x 64 pixels of 0.1".

The stamps are divided by ``electrons_per_flux_unit`` (the package's stamp unit) and get the
constant sky-only weight epfu^2 / sky_electrons, which only scales chi^2. The package's "exp"
model (a 6-Gaussian approximation of the exponential) is fitted by the Levenberg-Marquardt
maximum-posterior fit alone (``fit.lm._lm_on_stampset``, no MCMC: noiseless stamps make this a
test of the model and the PSF model, not of the sampler), started from the true lensed
ellipticity, through the PSF mixture ``fit.psf.fitter_psf(survey, None, ngauss)``: EM fitted to
the pixel-convolved PSF image at the automatic sampling (``psf_sampling``: LSST's own grid, the
Airy Euclid PSF oversampled 2x), so ``pixel_response = False``, once per survey. Methods: "lsst", "euclid" and "jointpix" (both stamps in one StampSet, lsst first).

Shear and intrinsic shape. The intrinsic ellipticity e_int (|e| uniform in [0.2, 0.3], angle
uniform; numpy seed fixed) is applied first and the shear second:
``Exponential(...).shear(e_int).shear(g)``; the true lensed ellipticity is then
``galsim.Shear(g) + galsim.Shear(e_int)`` (GalSim's sum applies its RIGHT operand first; the
other order is a different shear, off by O(g |e|^2)), which equals
``shapecube.sim.population.lens(e_int, g)``; the fit's e is the package's (a-b)/(a+b)
ellipticity, the same as GalSim's reduced shear g.

Rotations. For the reduced-shear ellipticity e' = (e + g) / (1 + conj(g) e) the response of e'_1
to g_1 is 1 - Re(e^2) = 1 - |e|^2 cos(4 phi) to first order: a 90-degree rotation (e -> -e)
leaves e^2 unchanged, so a +/- shear pair of e and -e alone keeps an orientation-dependent
response of +-|e|^2 ~ 0.06 per pair. Each intrinsic shape is therefore used in a ring of four:
e, -e (the 90-degree rotation) and +-i e (45 and 135 degrees), over which e and e^2 both average
to zero, so that

    m = < (e1(+g) - e1(-g)) / (2 g) > - 1

over the ring has expectation 0 for an unbiased fit up to O(g^2 |e|^2) ~ 1e-5. The error of m is
the scatter of the per-ring m over the rings / sqrt(number of rings) (small here: the stamps
are noiseless, so the scatter is only that of the bias with the galaxy's shape).

Additive leakage: both PSFs are given psf_e1 = 0.05, no shear is applied, and
c = < e1_fit - e1_true > over the rings, alpha = c / psf_e1.

Measured (this file, 4 rings = 16 galaxies; benchmarks/RESULTS.md): with 3 Gaussians
m = +2.4e-4 +- 0.4e-5 (lsst), +3.7e-4 +- 0.9e-4 (euclid), +5.1e-4 +- 1.0e-5 (jointpix) along
g1, and +3.5e-4, +4.1e-4, +6.2e-4 along g2 (the slow variant, 8 rings); alpha = 3.7e-3 (lsst),
9.0e-3 (euclid), 3.7e-3 (jointpix), each +- 8e-5. With ONE Gaussian the LSST Kolmogorov PSF
through its least-squares Gaussian (``fit_psf_gaussian``, the adaptive moments) gives m =
-0.059 +- 0.001 and alpha = 0.060 (Euclid's Airy -0.044 and 0.046, jointpix -0.057 and 0.058):
the Gaussian follows the core and the wings are left out, so the galaxy is deconvolved too
little (EM's one Gaussian, the image's unweighted moments, which the wings inflate to ~2x the
adaptive size, had m = +0.22, ~+1.0 at HLR = 0.5"). The Euclid 3-Gaussian bias grows for smaller galaxies
(m ~ -7e-3 at HLR = 0.5", -1e-2 at 0.3"; 5 Gaussians: -1.4e-3 and -3e-3): the limit of three
Gaussians for the Airy, hence resolved 0.8" galaxies here. Runtime ~8 s of tests (2 shared
cores), the slow variant 5 s more.
"""

from __future__ import annotations

import galsim
import numpy as np
import pytest

from shapecube.fit.config import FIT_METHODS, FitConfig, make_stampset
from shapecube.fit.lm import _lm_on_stampset, start_point
from shapecube.fit.psf import fitter_psf
from shapecube.sim.drawing import draw_stamp
from shapecube.sim.population import lens
from shapecube.sim.survey import EUCLID, LSST

SHEAR = 0.02
HLR = 0.8  # arcsec, half-light radius of the round exponential before shearing
MAG = 20.0
N_RINGS = 4  # rings of 4 rotations: 16 galaxies, 32 stamps per survey and shear component
PSF_E1 = 0.05
SEED = 20240611
#: bounds asserted (module docstring): |m| < max(M_TOL, 3 sigma_m); |alpha| < ALPHA_TOL, about
#: 2x the largest measured |alpha| (Euclid's 9.0e-3, error 8e-5; at HLR 0.5" it is 1.3e-2)
M_TOL = 3e-3
ALPHA_TOL = 0.02

CONFIG = FitConfig()  # LM settings and the "exp" model; pixel_response False (the PSF image has the pixel)


def _surveys(psf_e1=0.0):
    return {"lsst": LSST.replace(psf_profile="kolmogorov", psf_e1=psf_e1),
            "euclid": EUCLID.replace(psf_profile="airy", psf_e1=psf_e1)}


def _psfs(surveys, ngauss):
    """The fitter's PSF models (each unflagged)."""
    out = {}
    for name, survey in surveys.items():
        psf, quality = fitter_psf(survey, None, ngauss)
        assert quality[0] == 0, (name, ngauss, quality)
        out[name] = psf
    return out


def _rings(n_rings=N_RINGS, seed=SEED):
    """(n_rings, 4, 2) intrinsic ellipticities: e, -e, i e, -i e per ring."""
    rng = np.random.default_rng(seed)
    out = np.empty((n_rings, 4, 2))
    for k in range(n_rings):
        emod, phi = rng.uniform(0.2, 0.3), rng.uniform(0.0, np.pi)
        e = emod * np.array([np.cos(2 * phi), np.sin(2 * phi)])
        out[k] = (e, -e, (-e[1], e[0]), (e[1], -e[0]))
    return out


def _lensed(e_int, g):
    """True lensed ellipticity: e_int first, then g (checked against ``lens``)."""
    s = galsim.Shear(g1=g[0], g2=g[1]) + galsim.Shear(g1=e_int[0], g2=e_int[1])
    e = np.array([s.g1, s.g2])
    np.testing.assert_allclose(e, lens(np.asarray(e_int)[None], np.asarray(g)[None])[0], rtol=0, atol=1e-12)
    return e


def _stamps(surveys, e_int, g):
    images, weights = {}, {}
    for name, survey in surveys.items():
        epfu = survey.electrons_per_flux_unit
        gal = galsim.Exponential(half_light_radius=HLR, flux=survey.electrons(MAG))
        gal = gal.shear(g1=e_int[0], g2=e_int[1]).shear(g1=g[0], g2=g[1])
        electrons, _ = draw_stamp(survey, gal, seed=None)  # noiseless
        images[name] = electrons / epfu
        weights[name] = np.full(electrons.shape, epfu**2 / survey.sky_electrons)
    return images, weights


def _fit_e(images, weights, surveys, psfs, method, e_start):
    names = FIT_METHODS[method]
    ss = make_stampset({n: images[n] for n in names}, {n: weights[n] for n in names}, surveys, CONFIG,
                       psfs=psfs)
    params, _, flags = _lm_on_stampset(ss, start_point(ss, e_start), CONFIG)
    assert flags == 0 and np.all(np.isfinite(params)), (method, flags, params)
    return params[2:4]


def _mean_err(x):
    x = np.asarray(x)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size))


def measure_m(surveys, psfs, methods, component=0, n_rings=N_RINGS):
    """{method: (m, sigma_m)} from +/- shear pairs along ``component`` (0: g1, 1: g2)."""
    per_ring = {m: np.zeros(n_rings) for m in methods}
    for k, ring in enumerate(_rings(n_rings)):
        for e_int in ring:
            diff = {m: 0.0 for m in methods}
            for sign in (1, -1):
                g = np.zeros(2)
                g[component] = sign * SHEAR
                e_true = _lensed(e_int, g)
                images, weights = _stamps(surveys, e_int, g)
                for m in methods:
                    diff[m] += sign * _fit_e(images, weights, surveys, psfs, m, e_true)[component]
            for m in methods:
                per_ring[m][k] += (diff[m] / (2 * SHEAR) - 1.0) / len(ring)
    return {m: _mean_err(v) for m, v in per_ring.items()}


def measure_alpha(surveys, psfs, methods, n_rings=N_RINGS):
    """{method: (alpha, sigma_alpha)}: unsheared galaxies through PSFs of e1 = PSF_E1."""
    per_ring = {m: np.zeros(n_rings) for m in methods}
    for k, ring in enumerate(_rings(n_rings)):
        for e_int in ring:
            e_true = _lensed(e_int, (0.0, 0.0))
            images, weights = _stamps(surveys, e_int, (0.0, 0.0))
            for m in methods:
                per_ring[m][k] += (_fit_e(images, weights, surveys, psfs, m, e_true)[0] - e_true[0]) / len(ring)
    return {m: tuple(v / PSF_E1 for v in _mean_err(c)) for m, c in per_ring.items()}


@pytest.fixture(scope="module")
def surveys():
    return _surveys()


@pytest.fixture(scope="module")
def psfs3(surveys):
    return _psfs(surveys, 3)


@pytest.fixture(scope="module")
def m3(surveys, psfs3):
    return measure_m(surveys, psfs3, tuple(FIT_METHODS))


def test_three_gaussian_psfs_recover_shear(m3):
    print("\nm (g1, 3 Gaussians):", {k: f"{v[0]:+.2e} +- {v[1]:.1e}" for k, v in m3.items()})
    for method, (m, err) in m3.items():
        assert err < 1e-3, (method, m, err)  # the test has the power to see a few 1e-3
        assert abs(m) < max(M_TOL, 3 * err), (method, m, err)


def test_three_gaussian_psf_leakage():
    surveys = _surveys(PSF_E1)
    alpha = measure_alpha(surveys, _psfs(surveys, 3), tuple(FIT_METHODS))
    print("\nalpha (psf_e1 = 0.05, 3 Gaussians):", {k: f"{v[0]:+.2e} +- {v[1]:.1e}" for k, v in alpha.items()})
    for method, (a, err) in alpha.items():
        assert abs(a) < ALPHA_TOL, (method, a, err)


def test_one_gaussian_psf_is_caught(surveys, m3):
    """Control: the same LSST Kolmogorov stamps through ONE Gaussian (the least-squares one, which
    follows the core and leaves the wings out: the PSF model is too small, the galaxies come out
    rounder) give a far larger, negative m (measured -0.059 +- 0.001; beside ngmix 2.4.2 the
    issue's -8e-2)."""
    m1, err1 = measure_m(surveys, _psfs(surveys, 1), ("lsst",))["lsst"]
    print(f"\nm (g1, LSST, 1 Gaussian): {m1:+.2e} +- {err1:.1e}")
    assert m1 < -max(10 * M_TOL, 3 * err1, 10 * abs(m3["lsst"][0])), (m1, err1, m3["lsst"])


@pytest.mark.slow
def test_three_gaussian_psfs_recover_shear_g2_more_rings(surveys, psfs3):
    """The larger variant: the second shear component, on twice as many rings."""
    m2 = measure_m(surveys, psfs3, tuple(FIT_METHODS), component=1, n_rings=2 * N_RINGS)
    print("\nm (g2, 3 Gaussians):", {k: f"{v[0]:+.2e} +- {v[1]:.1e}" for k, v in m2.items()})
    for method, (m, err) in m2.items():
        assert abs(m) < max(M_TOL, 3 * err), (method, m, err)
