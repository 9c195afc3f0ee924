"""The fits of blended scenes' galaxies (shapecube.fit.blends) on pairs drawn directly with GalSim
(tests/fit/scene_reference.py): the group around each row's stamp, forced and detected, its
record, and the group fit against the blind single-object fit of the same stamps."""

from __future__ import annotations

import numpy as np
import pytest
from scene_reference import mag_flux, noiseless_scene, noisy_scene

from shapecube.errors import ConfigError
from shapecube.fit import detect
from shapecube.fit.batch import fit_galaxies
from shapecube.fit.blends import check_deblend, fit_scene_galaxies, scene_members
from shapecube.fit.config import FLAG_LOW_ACCEPTANCE, FLAG_STUCK_WALKERS, FLAG_UNDETECTED, FitConfig
from shapecube.schema import METHODS
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
CFG = dict(nwalkers=12, nburn=10, nsteps=10, thin=1, sampler="stretch")


def pair_block(galaxies, seed=3, noise=True):
    """The rows of one scene: each galaxy's stamps centred on it (offsets 0), the scene's others
    at their relative positions; images, weights, e_lensed, positions."""
    rng = np.random.default_rng(seed)
    images = {s: [] for s in SURVEYS}
    weights = {s: [] for s in SURVEYS}
    for x0, y0, *_ in galaxies:
        shifted = [(x - x0, y - y0, *rest) for x, y, *rest in galaxies]
        for s, sv in SURVEYS.items():
            clean = noiseless_scene(sv, shifted)
            im, wt = noisy_scene(sv, shifted, rng, clean)
            im = im if noise else clean
            images[s].append(im)
            weights[s].append(wt)
    images = {s: np.array(v) for s, v in images.items()}
    weights = {s: np.array(v) for s, v in weights.items()}
    n = len(galaxies)
    e = np.array([[g1, g2] for *_, g1, g2 in galaxies])  # the test galaxies are round, sheared by g
    pos = np.array([[x, y] for x, y, *_ in galaxies])
    return images, weights, e, pos, np.zeros(n, dtype=np.int64), np.arange(n)


def run(block, config, single=False):
    images, weights, e, pos, scene, index = block
    offsets = {s: np.zeros((len(index), 2)) for s in SURVEYS}
    res = None
    if single:
        res = fit_galaxies(images, weights, e, index, 11, config=config, surveys=SURVEYS)
    return fit_scene_galaxies(images, weights, e, index, 11, config, SURVEYS, offsets, scene, pos, None,
                              single=res)


# two bright galaxies (AB 21.5 and 22), 1.0" apart: LSST (0.7" PSF) sees them overlap
PAIR = [(0.0, 0.0, mag_flux(21.5), 0.35, 0.15, -0.05), (1.0, 0.0, mag_flux(22.0), 0.3, -0.1, 0.2)]


def test_forced_group_fit_recovers_both_and_beats_the_blind_fit():
    block = pair_block(PAIR, noise=False)
    # the reference stamps are drawn with the pixel response: the model has it too
    multi = run(block, FitConfig(deblend="multi", pixel_response=True, **CFG))
    blind = run(block, FitConfig(pixel_response=True, **CFG), single=True)
    assert list(multi["group_size"]) == [2, 2] and list(blind["group_size"]) == [2, 2]
    truth = block[2]
    for method in ("lsst", "euclid", "jointpix"):
        j = METHODS.index(method)
        err_multi = np.abs(multi["e_lm"][:, j] - truth).max()
        err_blind = np.abs(blind["e_lm"][:, j] - truth).max()
        # noiseless: the group fit recovers both shapes to the exp model's accuracy (measured
        # <= 7e-4); the neighbour's light biases the single-object fit of the same stamps by ~0.3-0.5
        assert err_multi < 2e-3, (method, err_multi)
        assert err_blind > 0.1, (method, err_blind)
    # only the tiny test chain's bits (on noiseless stamps a 10-step walker can stay put)
    tiny = FLAG_STUCK_WALKERS | FLAG_LOW_ACCEPTANCE
    assert np.all(multi["fit_flags"][:, [METHODS.index(m) for m in ("lsst", "euclid", "jointpix")]] & ~tiny == 0)
    assert np.all(np.isfinite(multi["e"])) and np.all(np.isfinite(multi["e_err"]))


def test_far_neighbour_on_the_stamps_is_fitted_with_the_galaxy():
    """A neighbour 2.2" away (three LSST PSF FWHM: beyond a friends-of-friends link of 1.4", still
    on the 6.4" stamps) puts its light on the galaxy's stamps: it is fitted with it. Ignored, its
    light biases the LSST single-object fit (with a 1.4" friends-of-friends group a quarter of the
    LSST fits of a pairs study wandered off-centre, docs/decisions.md#detection)."""
    far = [PAIR[0], (2.2, 0.0, *PAIR[1][2:])]
    block = pair_block(far, noise=False)
    multi = run(block, FitConfig(deblend="multi", pixel_response=True, **CFG))
    blind = run(block, FitConfig(pixel_response=True, **CFG), single=True)
    assert list(multi["group_size"]) == [2, 2]
    j = METHODS.index("lsst")
    err_multi = np.abs(multi["e_lm"][:, j] - block[2]).max()
    err_blind = np.abs(blind["e_lm"][:, j] - block[2]).max()
    assert err_multi < 2e-3 and err_blind > 5 * err_multi, (err_multi, err_blind)


def test_neighbour_off_the_stamps_is_not_grouped():
    off = [PAIR[0], (3.6, 0.0, *PAIR[1][2:])]  # beyond the stamps' half side, 3.2"
    out = run(pair_block(off), FitConfig(**CFG), single=True)
    assert list(out["group_size"]) == [1, 1]


def test_sep_records_the_lsst_blend_that_euclid_separates():
    # hlr 0.2", 0.8" apart: below the ~1.1" at which sep splits such a pair in LSST, above Euclid's ~0.6"
    close = [(0.0, 0.0, mag_flux(22.5), 0.2, 0.1, 0.0), (0.8, 0.0, mag_flux(23.0), 0.2, 0.0, 0.1)]
    out = run(pair_block(close), FitConfig(detection="sep", **CFG), single=True)
    assert list(out["detection_lsst"]) == [detect.BLENDED, detect.BLENDED]
    assert list(out["detection_euclid"]) == [detect.MATCHED, detect.MATCHED]
    assert list(out["detection_joint"]) == [detect.MATCHED, detect.MATCHED]
    assert list(out["group_size"]) == [2, 2]


def test_undetected_galaxy_keeps_its_row_flagged():
    faint = [(0.0, 0.0, mag_flux(30.0), 0.3, 0.0, 0.0), (2.6, 0.0, mag_flux(21.0), 0.3, 0.0, 0.0)]
    out = run(pair_block(faint), FitConfig(deblend="multi", detection="sep", **CFG))
    assert out["detection_joint"][0] == detect.UNDETECTED
    assert np.all(out["fit_flags"][0] & FLAG_UNDETECTED) and np.all(np.isnan(out["e"][0]))
    assert out["detection_joint"][1] == detect.MATCHED and not np.any(out["fit_flags"][1] & FLAG_UNDETECTED)


def test_a_detection_that_raises_flags_its_row_and_the_chunk_goes_on(monkeypatch):
    """sep raised for one galaxy of a 16,384-galaxy run (a full pixel stack) and the exception
    stopped the chunk; any failure of a row's detection now flags that row only."""
    from shapecube.fit.config import FLAG_GROUP_FAILED

    real, calls = detect.detect_scene, []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise Exception("internal pixel buffer full")  # what sep raises: a bare Exception
        return real(*args, **kwargs)

    monkeypatch.setattr(detect, "detect_scene", flaky)
    out = run(pair_block(PAIR), FitConfig(deblend="multi", detection="sep", **CFG))
    assert out["group_flags"][0] == detect.GROUP_DETECTION_FAILED and out["group_size"][0] == 0
    assert all(out[f"detection_{d}"][0] == -1 for d in ("lsst", "euclid", "joint"))
    assert np.all(out["fit_flags"][0] & FLAG_GROUP_FAILED) and np.all(np.isnan(out["e"][0]))
    # the other galaxy of the scene: detected and fitted as ever
    assert out["detection_joint"][1] == detect.MATCHED and out["group_flags"][1] == 0
    assert not np.any(out["fit_flags"][1] & FLAG_GROUP_FAILED) and np.all(np.isfinite(out["e"][1]))


def test_scene_members_minimum_image_against_brute_force():
    rng = np.random.default_rng(0)
    side = 20.0
    pos = rng.uniform(-side / 2, side / 2, (6, 2))
    scene = np.array([0, 0, 0, 1, 1, 1])
    for g in range(6):
        rows, rel = scene_members(scene, pos, g, side)
        assert rows[0] == g and set(rows) == set(np.flatnonzero(scene == scene[g]))
        for r, d in zip(rows, rel):
            # brute force: the nearest of the 9 periodic images
            images = [pos[r] + side * np.array([i, j]) - pos[g] for i in (-1, 0, 1) for j in (-1, 0, 1)]
            best = min(images, key=lambda v: np.hypot(*v))
            assert np.allclose(d, best)


def test_group_fits_refused_on_isolated_cubes():
    class Sim:
        scene = "isolated"

    with pytest.raises(ConfigError, match="sim.scene"):
        check_deblend(Sim(), FitConfig(deblend="multi"))
    with pytest.raises(ConfigError, match="deblend"):
        FitConfig(deblend="scarlet")
    with pytest.raises(ConfigError, match="detection"):
        FitConfig(detection="psf")
