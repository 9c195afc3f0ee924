"""The parts of the scarlet2 peer (benchmarks/compare_scarlet2.py, docs/decisions.md#scarlet2)
that are ours: the ellipticity conventions, the CD-matrix WCS, the boxes and the bootstrap,
checked against GalSim and analytic results; they need no scarlet2. The checks that run scarlet2
itself (an optional peer, never a dependency) skip cleanly without it:

    <scarlet2 venv>/bin/python -m pytest tests/fit/test_scarlet2_compare.py --run-slow
"""

from __future__ import annotations

import importlib.util
import math
import re
from pathlib import Path

import galsim
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _load():
    path = ROOT / "benchmarks" / "compare_scarlet2.py"
    spec = importlib.util.spec_from_file_location("compare_scarlet2", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


cmp = _load()


@pytest.mark.parametrize("q, theta", [(0.5, 0.0), (0.8, 0.3), (0.3, 2.0), (1.0, 1.0)])
def test_chi_to_g_analytic(q, theta):
    """An ellipse of axis ratio q at angle theta: chi = (1 - q^2)/(1 + q^2), g = (1 - q)/(1 + q)."""
    rot = np.array([math.cos(2 * theta), math.sin(2 * theta)])
    chi = (1 - q * q) / (1 + q * q) * rot
    g = (1 - q) / (1 + q) * rot
    np.testing.assert_allclose(cmp.chi_to_g(chi), g, atol=1e-14)
    np.testing.assert_allclose(cmp.g_to_chi(g), chi, atol=1e-14)


def test_chi_of_galsim_moments_is_g():
    """GalSim's sheared Gaussian (g, GalSim's convention and the cube's): its second moments give
    chi = (Ixx - Iyy, 2 Ixy)/(Ixx + Iyy), which chi_to_g turns back into g, x along the columns."""
    for g in [(0.2, -0.1), (-0.35, 0.25), (0.0, 0.6)]:
        im = galsim.Gaussian(sigma=0.5).shear(g1=g[0], g2=g[1]).drawImage(nx=201, ny=201, scale=0.05,
                                                                             method="no_pixel").array
        y, x = np.mgrid[:201, :201] - 100.0
        ixx, iyy, ixy = ((im * x * x).sum(), (im * y * y).sum(), (im * x * y).sum())
        chi = np.array([ixx - iyy, 2 * ixy]) / (ixx + iyy)
        np.testing.assert_allclose(cmp.chi_to_g(chi), g, atol=1e-8)


@pytest.mark.parametrize("name, offset", [("lsst", (0.0, 0.0)), ("euclid", (0.047, -0.011)), ("lsst", (-0.09, 0.08))])
def test_cd_wcs_against_galsim(name, offset):
    """The CD-matrix WCS read by GalSim's own FITS-WCS parser: the reference object's pixel is at
    CRVAL, and every pixel's sky position agrees with astropy's to 1e-9 arcsec (GalSim's image
    coordinates are 1-based, astropy's 0-based)."""
    s = cmp.SURVEYS[name]
    w = cmp.cd_wcs(s.stamp_size, s.pixel_scale, offset)
    assert "CD1_1" in w.to_header() or w.wcs.has_cd()
    gw = galsim.FitsWCS(header=galsim.FitsHeader(header=w.to_header()))
    centre = galsim.CelestialCoord(cmp.CRVAL[0] * galsim.degrees, cmp.CRVAL[1] * galsim.degrees)
    px = cmp.sky_to_pixel((0.0, 0.0), s.stamp_size, s.pixel_scale, offset)
    here = gw.toWorld(galsim.PositionD(px[0] + 1, px[1] + 1))
    assert centre.distanceTo(here).deg * 3600 < 1e-9
    rng = np.random.default_rng(3)
    for x, y in rng.uniform(0, s.stamp_size - 1, (5, 2)):
        a = w.pixel_to_world(x, y)
        b = gw.toWorld(galsim.PositionD(x + 1, y + 1))
        assert abs(a.ra.deg - b.ra.deg) * 3600 < 1e-9 and abs(a.dec.deg - b.dec.deg) * 3600 < 1e-9
    # one pixel along the columns is pixel_scale on the sky, towards smaller RA; along the rows, north
    p0 = gw.toWorld(galsim.PositionD(px[0] + 1, px[1] + 1))
    px_ = gw.toWorld(galsim.PositionD(px[0] + 2, px[1] + 1))
    py_ = gw.toWorld(galsim.PositionD(px[0] + 1, px[1] + 2))
    assert p0.distanceTo(px_).deg * 3600 == pytest.approx(s.pixel_scale, rel=1e-9)
    assert px_.ra.deg < p0.ra.deg and py_.dec.deg > p0.dec.deg


def test_sky_to_pixel_matches_the_cube_grid():
    """A sky position on the stamps' grid (schema.pixel_centres): pixel i of an aligned stamp is
    at (i - (n - 1)/2) h from the centre, the reference object at stamp_offset."""
    from shapecube.schema import pixel_centres

    s = cmp.SURVEYS["euclid"]
    off = np.array([0.03, -0.02])
    xs = pixel_centres(s.stamp_size, s.pixel_scale)
    for i in (0, 17, 63):
        got = cmp.sky_to_pixel([xs[i] - off[0], xs[i] - off[1]], s.stamp_size, s.pixel_scale, off)
        np.testing.assert_allclose(got, [i, i], atol=1e-12)


def test_box_side():
    # an exponential keeps all but (1 + x) exp(-x) of its flux inside radius R, x = b_1 R / r_half
    x = cmp.B1 * 6.0
    assert (1 + x) * math.exp(-x) < 5e-4
    assert cmp.box_side(3.0, 0.0, 64) == 37  # +-18 pixels: 6 half-light radii
    assert cmp.box_side(3.0, 0.5, 64) == 2 * math.ceil(18 / math.sqrt(1 / 3)) + 1
    assert cmp.box_side(0.5, 0.0, 64) == 15
    assert cmp.box_side(30.0, 0.0, 64) == 65 and cmp.box_side(30.0, 0.0, 33) == 33
    assert all(cmp.box_side(r, 0.2, 64) % 2 == 1 for r in np.linspace(0.3, 20, 17))


def test_sersic1_norm():
    """The exponential's total flux for unit surface brightness at its half-light radius,
    2 pi n e^b b^(-2n) Gamma(2n) r^2 at n = 1, against a direct integration."""
    r = np.linspace(0, 60, 600001)
    f = np.exp(-cmp.B1 * (r - 1.0))
    assert np.trapezoid(2 * np.pi * r * f, r) == pytest.approx(cmp.SERSIC1_NORM, rel=1e-7)
    half = np.trapezoid((2 * np.pi * r * f)[r <= 1.0], r[r <= 1.0])
    assert half == pytest.approx(0.5 * cmp.SERSIC1_NORM, rel=1e-5)


def test_bootstrap_over_pairs():
    """The bootstrap error of a mean over independent groups is the standard error."""
    rng = np.random.default_rng(1)
    x = rng.normal(0.0, 1.0, 2000)
    groups = np.repeat(np.arange(1000), 2)  # two independent values per group
    v, err = cmp.bootstrap(x, groups, np.mean, n_boot=1000, seed=2)
    assert v == pytest.approx(x.mean(), abs=1e-15)
    assert err == pytest.approx(x.std() / math.sqrt(2000), rel=0.1)
    # perfectly correlated pairs: the error of 1000 independent values, not 2000
    y = np.repeat(rng.normal(0.0, 1.0, 1000), 2)
    _, err2 = cmp.bootstrap(y, groups, np.mean, n_boot=1000, seed=2)
    assert err2 == pytest.approx(y.std() / math.sqrt(1000), rel=0.1)
    assert np.isnan(cmp.bootstrap(np.full(4, np.nan), np.arange(4), np.mean)[0])


def test_src_never_imports_scarlet2():
    """scarlet2 is an optional peer: no module of the package imports it."""
    pat = re.compile(r"^\s*(import|from)\s+scarlet2?\b", re.M)
    hits = [p for p in (ROOT / "src").rglob("*.py") if pat.search(p.read_text(encoding="utf-8"))]
    assert not hits


# --- with scarlet2 ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scarlet2():
    pytest.importorskip("scarlet2", reason="scarlet2 is an optional peer (pip install 'shapecube[scarlet]')")
    return cmp.import_scarlet2()


def test_joint_frame_registration(scarlet2):
    """LSST resampled onto Euclid's grid: scarlet2 0.5.1's renderer is off by half an LSST pixel on
    these stamps; after registered_match the test Gaussian lands where the WCSs say (< 1e-3 px)."""
    images, weights, offsets = cmp.isolated_stamps()

    def make(name):
        return lambda shift: cmp.observation(scarlet2, images[name], weights[name], cmp.SURVEYS[name],
                                             offsets[name], crpix_shift=shift)

    obs = [make(n)(np.zeros(2)) for n in ("euclid", "lsst")]
    frame = scarlet2.Frame.from_observations(obs, model_psf=scarlet2.GaussianPSF(0.3))
    raw = make("lsst")(np.zeros(2))
    cmp._match(scarlet2, raw, frame, 2)
    before = cmp.render_offset(raw, frame)
    fixed, shift = cmp.registered_match(scarlet2, make("lsst"), frame, 2)
    after = cmp.render_offset(fixed, frame) + shift[::-1]
    assert np.all(np.abs(after) < 1e-3)
    assert np.max(np.abs(before)) > 0.1  # the defect this works around; if it is fixed, drop the workaround
    euclid, s0 = cmp.registered_match(scarlet2, make("euclid"), frame, 2)
    assert np.all(s0 == 0)  # Euclid's own grid: convolved, not resampled


@pytest.mark.slow
def test_isolated_sheared_galaxy(scarlet2):
    """One noiseless exponential (hlr 0.4", g = (0.2, -0.1)) started round: scarlet2 (Euclid alone,
    the cheapest fit) returns e = g to 0.01 (measured -0.0068, +0.0047: rounder, docs/decisions.md#scarlet2),
    centred to 1e-3"; shapecube's group fit of the same stamps, pixel response modelled, to 5e-4
    (without it, the paper's default, 0.1973, -0.0983 jointly)."""
    res = cmp.isolated_check(cmp.S2Settings(), fits=("euclid",))
    e, de, _, r, xy = res["euclid"]
    assert np.all(np.abs(de) < 0.01)
    assert np.hypot(*xy) < 1e-3
    assert r == pytest.approx(0.4, rel=0.05)
    images, weights, offsets = cmp.isolated_stamps()
    from shapecube.fit.config import FitConfig

    sc = cmp.fit_shapecube(images, weights, offsets, [[0.0, 0.0]], [[0.0, 0.0]], 1, 0,
                           FitConfig(deblend="multi", pixel_response=True))
    for m in ("lsst", "euclid", "jointpix"):
        np.testing.assert_allclose(sc[m]["e_lm"][0], (0.2, -0.1), atol=5e-4)
