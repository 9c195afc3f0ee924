"""Blended scenes (shapecube.sim.scenes, docs/decisions.md#scenes): the layout against the
settings, the drawings against GalSim drawings of the galaxies made here, blendedness against a
numpy computation from separately drawn galaxies, refusals, chunking, and a small blended cube
through the fits, the calibration and the store."""

import math

import galsim
import numpy as np
import pytest
import xarray as xr
from scipy import stats

import shapecube as sc
from shapecube import settings
from shapecube.schema import SCENE_VARIABLES
from shapecube.sim.drawing import galaxy_profile
from shapecube.sim.population import load_default_catalogue
from shapecube.sim.psf import galsim_psf
from shapecube.sim.scenes import blending, cut, draw_scene, n_per_scene, scene_tile
from shapecube.sim.stamps import SimConfig, simulate

LSST, EUCLID = sc.LSST, sc.EUCLID


def _galaxy(survey, mag=22.0, hlr=0.4, n=1.0, e=(0.15, -0.1)):
    """A small, cheap galaxy (GalSim profile, flux in electrons)."""
    return galaxy_profile(hlr, n, math.hypot(*e), e, survey.electrons(mag))


def _drawn(survey, galaxies, positions, centre, size=None):
    """Each galaxy, convolved with the survey's PSF, drawn by GalSim alone in a stamp of ``size``
    pixels whose centre is at ``centre`` (arcsec, the tile's frame): the reference."""
    size = size or survey.stamp_size
    return np.array([galsim.Convolve(g.shift(*(np.asarray(p) - centre)), galsim_psf(survey))
                     .drawImage(nx=size, ny=size, scale=survey.pixel_scale, method="auto").array.astype(np.float64)
                     for g, p in zip(galaxies, positions)])


def _lensed(e, g):
    """(e + g) / (1 + g* e) in complex notation (Seitz & Schneider 1997), written out here."""
    ez, gz = e[:, 0] + 1j * e[:, 1], g[:, 0] + 1j * g[:, 1]
    out = (ez + gz) / (1 + np.conj(gz) * ez)
    return np.stack([out.real, out.imag], axis=-1)


# --- isolated: unchanged ----------------------------------------------------------------------

def test_isolated_is_the_default_and_records_no_scene():
    plain = simulate(4, seed=3, chunk=2).compute()
    named = simulate(4, seed=3, chunk=2, config=SimConfig(scene="isolated")).compute()
    xr.testing.assert_identical(plain, named)
    assert not set(SCENE_VARIABLES) & set(plain.variables) and "scene_tile_side" not in plain.attrs


# --- pairs ------------------------------------------------------------------------------------

def test_pairs_layout_follows_the_setting_and_shares_the_shear():
    n = 400
    iso = simulate(n, seed=5, chunk=n)
    fixed = simulate(n, seed=5, chunk=n, config=SimConfig(scene="pairs", pair_separation=1.7))
    drawn = simulate(n, seed=5, chunk=n, config=SimConfig(scene="pairs", pair_separation=(0.4, 2.5)))
    for ds in (fixed, drawn):
        pos = ds["position"].values
        np.testing.assert_array_equal(pos[::2], 0.0)  # the primary at the tile centre
        np.testing.assert_array_equal(ds["scene"].values, np.arange(n) // 2)
        np.testing.assert_array_equal(ds["scene_role"].values, np.arange(n) % 2)
        sep = np.hypot(pos[1::2, 0], pos[1::2, 1])
        np.testing.assert_allclose(ds["neighbour_distance"].values, np.repeat(sep, 2), rtol=1e-12)
        # the population is the isolated run's; every member takes its primary's shear and PSF
        for v in ("mag", "size", "sersic_n", "e_true", "source_id", "flux"):
            np.testing.assert_array_equal(ds[v].values, iso[v].values)
        g = ds["g_true"].values
        np.testing.assert_array_equal(g[::2], iso["g_true"].values[::2])
        np.testing.assert_array_equal(g[1::2], g[::2])
        np.testing.assert_allclose(ds["e_lensed"].values, _lensed(ds["e_true"].values, g), rtol=0, atol=1e-14)
        for s in ("lsst", "euclid"):
            np.testing.assert_array_equal(ds[f"psf_fwhm_{s}"].values[1::2], ds[f"psf_fwhm_{s}"].values[::2])
    np.testing.assert_allclose(np.hypot(*fixed["position"].values[1::2].T), 1.7, rtol=1e-15)
    sep = np.hypot(*drawn["position"].values[1::2].T)
    assert sep.min() >= 0.4 and sep.max() <= 2.5
    assert stats.kstest((sep - 0.4) / 2.1, "uniform").pvalue > 1e-3
    angle = np.arctan2(drawn["position"].values[1::2, 1], drawn["position"].values[1::2, 0]) % (2 * np.pi)
    assert stats.kstest(angle / (2 * np.pi), "uniform").pvalue > 1e-3


@pytest.mark.parametrize("survey", [LSST, EUCLID], ids=["lsst", "euclid"])
def test_pair_stamps_are_the_two_galaxies_drawn_by_galsim(survey):
    """The sum of the noiseless stamps of a pair, cut from its tile, against GalSim's drawing of
    both galaxies at the recorded positions in each stamp's own frame."""
    tile = scene_tile(SimConfig(scene="pairs", pair_separation=2.0))
    gals = [_galaxy(survey), _galaxy(survey, mag=22.5, hlr=0.3, n=2.0, e=(-0.2, 0.05))]
    pos = np.array([[0.0, 0.0], [1.03, -0.61]])
    drawn = draw_scene(gals, pos, survey, galsim_psf(survey), tile.pixels[survey.name], periodic=False)
    total = drawn.own.sum(axis=0)
    h, n = survey.pixel_scale, survey.stamp_size
    for i in range(2):
        assert np.all(np.abs(drawn.offsets[i]) <= h / 2 + 1e-12)
        centre = pos[i] - drawn.offsets[i]  # the stamp's centre on the sky
        ref = _drawn(survey, gals, pos, centre).sum(axis=0)
        got = cut(total, drawn.corners[i], n, periodic=False)
        assert np.abs(got - ref).max() < 1e-4 * ref.max(), np.abs(got - ref).max() / ref.max()
    np.testing.assert_array_equal(drawn.offsets[0], 0.0)  # the primary is centred in its stamp


def _shift_pixels(ds, name, a, b):
    """The whole-pixel shift between two galaxies' stamps from the truth: their centres on the sky
    are position - stamp_offset."""
    h = getattr(sc, name.upper()).pixel_scale
    centre = ds["position"].values - ds[f"stamp_offset_{name}"].values
    shift = (centre[b] - centre[a]) / h
    assert np.allclose(shift, np.round(shift), atol=1e-9)
    return np.round(shift).astype(int)


def _assert_shared(img_a, img_b, shift, tile_pixels=None):
    """img_b's pixel (r, c) is img_a's pixel (r + dy, c + dx): the overlap must be identical."""
    n = img_a.shape[0]
    dx, dy = shift
    if tile_pixels is not None:  # a periodic tile: the shortest way round
        dx, dy = (dx + tile_pixels // 2) % tile_pixels - tile_pixels // 2, (dy + tile_pixels // 2) % tile_pixels - tile_pixels // 2
    assert abs(dx) < n and abs(dy) < n, "stamps do not overlap"
    a = img_a[max(dy, 0):n + min(dy, 0), max(dx, 0):n + min(dx, 0)]
    b = img_b[max(-dy, 0):n + min(-dy, 0), max(-dx, 0):n + min(-dx, 0)]
    assert a.size > 0
    np.testing.assert_array_equal(a, b)


def test_overlapping_stamps_share_their_pixels_and_noise():
    pairs = simulate(4, seed=8, chunk=4, config=SimConfig(scene="pairs", pair_separation=(0.5, 1.5))).compute()
    field = simulate(8, seed=8, chunk=8, config=SimConfig(scene="field", field_galaxies=2, field_density=40.0)).compute()
    compared = {False: 0, True: 0}
    for ds, periodic in ((pairs, False), (field, True)):
        for name in ("lsst", "euclid"):
            side = round(ds.attrs["scene_tile_side"] / getattr(sc, name.upper()).pixel_scale) if periodic else None
            for a in range(0, ds.sizes["galaxy"], 2):
                shift = _shift_pixels(ds, name, a, a + 1)
                if periodic and np.any(np.abs((shift + side // 2) % side - side // 2) >= ds.sizes[f"{name}_x"]):
                    continue  # this field's two galaxies are far apart: nothing shared
                _assert_shared(ds[f"image_{name}"].values[a], ds[f"image_{name}"].values[a + 1], shift, side)
                compared[periodic] += 1
    assert compared[False] == 4 and compared[True] >= 2, compared


# --- field ------------------------------------------------------------------------------------

def test_field_default_density_is_the_catalogue_over_the_acs_area():
    assert SimConfig().field_density == len(load_default_catalogue()) / (1.64 * 3600.0)


def _brute_nearest(pos, side):
    best = np.full(len(pos), np.inf)
    for i in range(len(pos)):
        for j in range(len(pos)):
            if i != j:
                for a in (-1, 0, 1):
                    for b in (-1, 0, 1):
                        best[i] = min(best[i], math.hypot(pos[j, 0] + a * side - pos[i, 0], pos[j, 1] + b * side - pos[i, 1]))
    return best


@pytest.mark.parametrize("galaxies,density", [(8, None), (5, 25.0)])
def test_field_layout_uniform_at_the_density(galaxies, density):
    config = SimConfig(scene="field", field_galaxies=galaxies, **({} if density is None else {"field_density": density}))
    n = galaxies * 80
    ds = simulate(n, seed=2, chunk=n, config=config)
    side = ds.attrs["scene_tile_side"]
    for s in ("lsst", "euclid"):  # whole pixels in both surveys
        assert abs(side / getattr(sc, s.upper()).pixel_scale - round(side / getattr(sc, s.upper()).pixel_scale)) < 1e-9
    want = 60.0 * math.sqrt(galaxies / config.field_density)  # arcsec: area n / density
    assert abs(side - want) <= 0.1 + 1e-9  # rounded to the 0.2" both pixel grids share
    pos = ds["position"].values
    assert pos.min() >= -side / 2 and pos.max() < side / 2
    for axis in (0, 1):
        assert stats.kstest(pos[:, axis] / side + 0.5, "uniform").pvalue > 1e-3
    dist = ds["neighbour_distance"].values
    for s0 in range(0, n, galaxies):
        np.testing.assert_allclose(dist[s0:s0 + galaxies], _brute_nearest(pos[s0:s0 + galaxies], side), rtol=1e-12)
    np.testing.assert_array_equal(ds["scene_role"].values, np.arange(n) % galaxies)


def test_field_tile_folds_light_round_and_conserves_flux():
    """A galaxy at the tile's corner, on a periodic tile: the same image as at the centre, rolled
    (its light that leaves one edge comes back at the other), with the same flux; its stamp, cut
    with wrap-around, is the centred one's."""
    config = SimConfig(scene="field", field_galaxies=2, field_density=40.0)
    tile = scene_tile(config)
    for survey in (LSST, EUCLID):
        h, side = survey.pixel_scale, tile.pixels[survey.name]
        gal = [_galaxy(survey, hlr=0.8, n=1.5)]
        sub = np.array([0.013, -0.021])
        centre = draw_scene(gal, [sub], survey, galsim_psf(survey), side, periodic=True)
        shift = np.array([side // 2 - 2, -(side // 2) + 3])  # whole pixels, to near the tile's corner
        edge = draw_scene(gal, [sub + shift * h], survey, galsim_psf(survey), side, periodic=True)
        np.testing.assert_allclose(edge.own[0].sum(), centre.own[0].sum(), rtol=1e-12)
        rolled = np.roll(centre.own[0], (shift[1], shift[0]), axis=(0, 1))
        np.testing.assert_allclose(edge.own[0], rolled, rtol=0, atol=1e-9 * centre.own[0].max())
        np.testing.assert_allclose(cut(edge.own[0], edge.corners[0], survey.stamp_size, True),
                                   cut(centre.own[0], centre.corners[0], survey.stamp_size, True),
                                   rtol=0, atol=1e-9 * centre.own[0].max())
        # the flux on the tile is the galaxy's own, folded: all of it but what leaves its box
        flux = galsim.Convolve(gal[0], galsim_psf(survey)).flux
        assert 0.99 * flux < edge.own[0].sum() <= flux * (1 + 1e-6)


# --- blendedness ------------------------------------------------------------------------------

def _brute_blend(survey, gals, pos, i, offsets):
    """Blendedness and on/off-stamp counts of galaxy i from each galaxy drawn alone by GalSim
    (numpy), in galaxy i's stamp and in a 3x wider image around it for the footprints' extent."""
    n, thr = survey.stamp_size, math.sqrt(survey.sky_electrons)
    centre = pos[i] - offsets[i]
    alone = np.clip(_drawn(survey, gals, pos, centre), 0.0, None)
    footprint = alone[i] > thr
    other = np.delete(alone, i, axis=0).sum(axis=0)
    blend = other[footprint].sum() / (alone[i][footprint].sum() + other[footprint].sum()) if footprint.any() else np.nan
    wide = _drawn(survey, gals, pos, centre, size=3 * n) > thr
    inner = wide[:, n:2 * n, n:2 * n]
    on = off = 0
    for j in range(len(gals)):
        if j != i and inner[j].any():
            on += 1
            off += int(wide[j].sum() > inner[j].sum())
    return blend, on, off


@pytest.mark.parametrize("survey", [LSST, EUCLID], ids=["lsst", "euclid"])
def test_blendedness_against_galaxies_drawn_alone(survey):
    thr = math.sqrt(survey.sky_electrons)
    gals = [_galaxy(survey, mag=21.5, hlr=0.5), _galaxy(survey, mag=22.0, hlr=0.7, n=1.5, e=(0.3, 0.1))]
    seps = [20.0, 4.0, 3.4, 2.0, 1.0, 0.5]
    tile = scene_tile(SimConfig(scene="pairs", pair_separation=max(seps)))
    found = []
    for d in seps:
        pos = np.array([[0.0, 0.0], [d * math.cos(0.4), d * math.sin(0.4)]])
        drawn = draw_scene(gals, pos, survey, galsim_psf(survey), tile.pixels[survey.name], periodic=False)
        got = blending(drawn.own, drawn.corners, survey.stamp_size, thr, periodic=False)
        for i in range(2):
            blend, on, off = _brute_blend(survey, gals, pos, i, drawn.offsets)
            assert abs(got[0][i] - blend) < 1e-4, (d, i, got[0][i], blend)
            assert (got[1][i], got[2][i]) == (on, off), (d, i)
        found.append(got)
    blend = np.array([f[0] for f in found])  # [separation, galaxy]
    assert np.all(blend[0] == 0) and np.all(np.array([f[1] for f in found])[0] == 0)  # far apart: nothing
    assert np.all(np.diff(blend[1:], axis=0) > 0)  # rises as the separation falls
    assert blend[-1].min() > 0.1


def test_cube_blendedness_is_the_truth_galaxies_drawn_alone():
    """The wiring: a pairs cube's LSST blendedness against the brute force from its truth."""
    ds = simulate(2, seed=4, chunk=2, config=SimConfig(scene="pairs", pair_separation=0.8)).compute()
    e_abs = np.hypot(*ds["e_true"].values.T)
    gals = [galaxy_profile(ds["size"].values[k], ds["sersic_n"].values[k], e_abs[k], ds["e_lensed"].values[k],
                           LSST.electrons(ds["mag"].values[k])) for k in range(2)]
    pos, offsets = ds["position"].values, ds["stamp_offset_lsst"].values
    for i in range(2):
        blend, on, off = _brute_blend(LSST, gals, pos, i, offsets)
        assert abs(ds["blendedness_lsst"].values[i] - blend) < 1e-4
        assert (ds["n_on_stamp_lsst"].values[i], ds["n_off_stamp_lsst"].values[i]) == (on, off)
    for v in ("blendedness_euclid", "n_on_stamp_euclid", "n_off_stamp_euclid"):
        assert ds[v].attrs["units"] == "1" and ds[v].attrs["long_name"]


# --- refusals ---------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs,match", [
    ({"scene": "triples"}, "scene must be one of"),
    ({"scene": "pairs", "pair_separation": -1.0}, "pair_separation"),
    ({"scene": "pairs", "pair_separation": (3.0, 0.2)}, "pair_separation"),
    ({"scene": "pairs", "pair_separation": (0.1, 0.2, 0.3)}, "pair_separation"),
    ({"scene": "pairs", "pair_separation": (0.1, float("nan"))}, "pair_separation"),
    ({"scene": "field", "field_density": 0.0}, "field_density"),
    ({"scene": "field", "field_galaxies": 1}, "field_galaxies"),
    ({"scene": "field", "field_galaxies": 2.5}, "field_galaxies"),
    ({"scene": "field", "field_galaxies": 2, "field_density": 200.0}, "field_galaxies = 2 at field_density = 200"),
    ({"scene": "pairs", "registration": "random"}, "registration"),
    ({"scene": "field", "registration_error": 0.01}, "not supported yet"),
])
def test_bad_scene_settings_refused(kwargs, match):
    with pytest.raises(sc.ConfigError, match=match):
        SimConfig(**kwargs)


def test_chunks_that_split_a_scene_refused():
    pairs = SimConfig(scene="pairs")
    with pytest.raises(sc.ConfigError, match=r"n_galaxies = 9 is not a multiple of the 2 galaxies per scene"):
        simulate(9, chunk=4, config=pairs)
    with pytest.raises(sc.ConfigError, match=r"chunk = 3 is not a multiple of the 2"):
        simulate(8, chunk=3, config=pairs)
    with pytest.raises(sc.ConfigError, match=r"chunk = 12 is not a multiple of the 8"):
        simulate(32, chunk=12, config=SimConfig(scene="field"))
    assert n_per_scene(SimConfig()) == 1


@pytest.mark.parametrize("config", [SimConfig(scene="pairs", pair_separation=(0.3, 1.5)),
                                    SimConfig(scene="field", field_galaxies=2, field_density=40.0)],
                         ids=["pairs", "field"])
def test_scenes_bit_identical_whatever_the_chunking(config):
    m = n_per_scene(config)
    small = simulate(4 * m, seed=6, chunk=m, config=config).compute()
    whole = simulate(4 * m, seed=6, chunk=4 * m, config=config).compute()
    xr.testing.assert_identical(small, whole)


# --- settings ---------------------------------------------------------------------------------

def test_scene_settings_round_trip():
    sim, fit = settings.resolve(settings.parse_set(["sim.scene=pairs", "sim.pair_separation=0.5-2"]))
    assert (sim.scene, sim.pair_separation) == ("pairs", (0.5, 2.0))
    assert settings.resolve(settings.parse_toml(settings.to_toml(sim, fit))) == (sim, fit)
    fixed, _ = settings.resolve(settings.parse_set(["sim.scene=field", "sim.pair_separation=1.5",
                                                    "sim.field_density=20", "sim.field_galaxies=6"]))
    assert (fixed.scene, fixed.pair_separation, fixed.field_density, fixed.field_galaxies) == ("field", (1.5, 1.5), 20.0, 6)
    toml, _ = settings.resolve(settings.parse_toml('[sim]\nscene = "pairs"\npair_separation = [0.2, 1]\n'))
    assert toml.pair_separation == (0.2, 1.0)
    recorded = json_round_trip(fixed)
    assert recorded == fixed
    with pytest.raises(sc.ConfigError, match="sim.pair_separation: expected a number or a range"):
        settings.parse_set(["sim.pair_separation=near"])
    with pytest.raises(sc.ConfigError, match="sim.pair_separation"):
        settings.resolve(settings.parse_set(["sim.pair_separation=3,1"]))


def json_round_trip(config):
    import json

    return SimConfig.from_dict(json.loads(json.dumps(config.to_dict())))


# --- a blended cube through the fits, the calibration and the store ----------------------------

FAST = sc.FitConfig(nwalkers=12, nburn=4, nsteps=4, thin=4)


def test_pairs_cube_through_fit_calibration_and_store(tmp_path):
    from shapecube.analysis.calibration import calibrate, with_delta_e
    from shapecube.analysis.neff import neff
    from shapecube.report.run_summary import quick_summary
    from shapecube.store.chunks import mark_pending
    from shapecube.store.write import to_store
    from shapecube.testing import assert_stores_equal

    config = SimConfig(scene="pairs", pair_separation=(0.5, 2.0))
    cube = simulate(8, seed=9, chunk=4, config=config).shapecube.fit(config=FAST)
    done = cube.compute()
    assert np.isfinite(done["e"].values).all() and set(SCENE_VARIABLES) <= set(done.variables)
    edges = (np.array([16.0, 25.2]), np.array([0.0, 20.0]))
    cal = calibrate(done, edges=edges, n_shear_bins=3)
    ne = neff(with_delta_e(done, cal), mag_edges=[16.0, 25.2], snr_min=0.0).compute()
    assert ne.sizes["method"] == 4 and np.isfinite(cal["m"].values).any() and np.isfinite(ne["neff"].values).all()
    assert "lsst" in quick_summary(done)
    path = tmp_path / "pairs.zarr"
    to_store(cube, path, scheduler="synchronous", progress=False)
    ref = tmp_path / "ref.zarr"
    import shutil

    shutil.copytree(path, ref)
    mark_pending(path, 4, 8)
    to_store(simulate(8, seed=9, chunk=4, config=config).shapecube.fit(config=FAST), path, scheduler="synchronous",
             progress=False)
    assert_stores_equal(path, ref)
