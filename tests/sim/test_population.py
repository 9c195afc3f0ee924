import galsim
import numpy as np
import pytest

import shapecube as sc
from shapecube.sim.population import clip_sersic_n, draw_population, lens, load_default_catalogue, load_galsim_catalogue


@pytest.fixture(scope="module")
def cat():
    return load_default_catalogue()


def test_embedded_table(cat):
    assert len(cat) == 58074
    e = cat.e_true
    rms = np.sqrt(np.mean(e**2, axis=0))
    assert np.all(np.abs(rms - 0.284) < 0.005)
    assert cat.meta["member_sha256"] == "028f2b9faf5cf313d8da2a67a24eb77ff33b09a872d0fd05ac1d3cab808c4cdd"
    assert cat.mag.max() <= 25.2 and cat.mag.min() > 16
    assert np.all(cat.size > 0) and np.all((cat.q > 0) & (cat.q <= 1))


def test_sersic_clip():
    np.testing.assert_array_equal(clip_sersic_n([0.1, 0.3, 1.02, 1.03, 5.99, 6.2, 7]), [0.3, 0.3, 1.0, 1.05, 6.0, 6.0, 6.0])


def test_lensing_matches_galsim():
    rng = np.random.default_rng(3)
    for _ in range(50):
        e = rng.uniform(-0.6, 0.6, 2)
        g = rng.normal(0, 0.05, 2)
        ref = galsim.Shear(g1=g[0], g2=g[1]) + galsim.Shear(g1=e[0], g2=e[1])
        ours = lens(e[None], g[None])[0]
        assert abs(ours[0] - ref.g1) < 1e-10 and abs(ours[1] - ref.g2) < 1e-10


def test_draw_population(cat):
    pop = draw_population(2 * len(cat) + 10, seed=5, catalogue=cat)
    counts = np.bincount(pop["source_id"], minlength=len(cat))
    assert counts.min() >= 2 and counts.max() <= 3  # objects reused evenly, as in the paper
    assert abs(pop["g_true"].std() - 0.02) < 0.0005
    np.testing.assert_allclose(pop["e_lensed"], lens(pop["e_true"], pop["g_true"]))
    np.testing.assert_allclose(pop["flux"], 10 ** (-0.4 * (pop["mag"] - 24)))
    again = draw_population(2 * len(cat) + 10, seed=5, catalogue=cat)
    assert all(np.array_equal(pop[k], again[k]) for k in pop)
    rot = draw_population(1000, seed=5, catalogue=cat, random_rotation=True)
    np.testing.assert_allclose(np.hypot(*rot["e_true"].T), np.hypot(*pop["e_true"][:1000].T))


@pytest.mark.parametrize("n", [0, -3, 2.5, True])
def test_bad_n_galaxies(n):
    with pytest.raises(sc.ConfigError, match="n_galaxies"):
        draw_population(n, seed=1)


def _write_fits(path, rows, columns=("IDENT", "mag_auto", "sersicfit", "use_bulgefit", "viable_sersic")):
    from astropy.io import fits

    cols = {
        "IDENT": fits.Column(name="IDENT", format="J", array=rows["ident"]),
        "mag_auto": fits.Column(name="mag_auto", format="D", array=rows["mag"]),
        "sersicfit": fits.Column(name="sersicfit", format="8D", array=rows["sersicfit"]),
        "use_bulgefit": fits.Column(name="use_bulgefit", format="J", array=rows["use_bulgefit"]),
        "viable_sersic": fits.Column(name="viable_sersic", format="J", array=rows["viable_sersic"]),
    }
    fits.BinTableHDU.from_columns([cols[c] for c in columns]).writeto(path)


def test_user_galsim_catalogue(tmp_path, cat):
    n = 40
    sf = np.zeros((n, 8))
    sf[:, 1] = cat.size[:n] / 0.03
    sf[:, 2] = cat.sersic_n[:n]
    sf[:, 3] = cat.q[:n]
    sf[:, 7] = cat.beta[:n]
    rows = {"ident": np.arange(n), "mag": cat.mag[:n], "sersicfit": sf,
            "use_bulgefit": (np.arange(n) % 4 == 0).astype(int), "viable_sersic": (np.arange(n) % 5 != 0).astype(int)}
    path = tmp_path / "real_galaxy_catalog_25.2_fits.fits"
    _write_fits(path, rows)
    user = load_galsim_catalogue(path)
    keep = (rows["use_bulgefit"] == 0) & (rows["viable_sersic"] == 1)
    assert len(user) == keep.sum()
    np.testing.assert_allclose(user.size, cat.size[:n][keep])
    np.testing.assert_allclose(user.e_true, cat.e_true[:n][keep])


def test_user_catalogue_errors(tmp_path):
    with pytest.raises(sc.CatalogueError, match="does not exist"):
        load_galsim_catalogue(tmp_path / "nope.fits")
    rows = {"ident": np.arange(3), "mag": np.ones(3), "sersicfit": np.ones((3, 8)),
            "use_bulgefit": np.zeros(3, int), "viable_sersic": np.ones(3, int)}
    path = tmp_path / "bad.fits"
    _write_fits(path, rows, columns=("IDENT", "mag_auto", "use_bulgefit"))
    with pytest.raises(sc.CatalogueError, match="sersicfit"):
        load_galsim_catalogue(path)
    junk = tmp_path / "junk.fits"
    junk.write_text("not a fits file")
    with pytest.raises(sc.CatalogueError):
        load_galsim_catalogue(junk)
