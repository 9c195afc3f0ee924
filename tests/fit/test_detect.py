"""Detection and grouping (shapecube.fit.detect, docs/decisions.md#detection) on scenes drawn with
GalSim (tests/fit/scene_reference.py): positions and fluxes against the drawn truth, the noise
rate against the Euler characteristic of a smoothed Gaussian field, a pair that LSST merges and
Euclid separates, the joint catalogue against each survey's, friends-of-friends against a
brute-force union-find, and the outcome of every truth and detection."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scene_reference import mag_flux, noiseless_scene, noisy_scene, survey_sigma  # tests/fit/

from shapecube.errors import ConfigError
from shapecube.fit import detect as det
from shapecube.sim.survey import EUCLID, LSST

SURVEYS = {"lsst": LSST, "euclid": EUCLID}


def scene(galaxies, seed):
    """{survey: (image, weight)} of one scene, the noise of each survey from its own stream."""
    return {name: noisy_scene(S, galaxies, np.random.default_rng([seed, k])) for k, (name, S) in
            enumerate(SURVEYS.items())}


def detect_all(ims):
    return det.detect_scene(*ims["lsst"], *ims["euclid"])


def truths(galaxies):
    return np.array([g[:2] for g in galaxies], dtype=np.float64)


# --- one galaxy -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["lsst", "euclid"])
def test_isolated_bright_galaxy_position_and_flux(name):
    S = SURVEYS[name]
    gal = [(0.13, -0.07, mag_flux(22.5), 0.3, 0.1, -0.05)]
    im, w = noisy_scene(S, gal, np.random.default_rng(11))
    d = det.detect(im, w, S.pixel_scale)
    assert len(d) == 1
    # within a quarter pixel of the true centre (the S/N is ~100-400: the noise moves it by < 0.05 px)
    assert math.hypot(d.x[0] - 0.13, d.y[0] + 0.07) < 0.25 * S.pixel_scale
    # the Kron flux holds >= 90% of GalSim's total flux (SExtractor's AUTO aperture misses a few
    # per cent of an exponential), and no more than it beyond the noise
    F = mag_flux(22.5)
    assert 0.90 * F < d.flux[0] < F + 3 * d.flux_err[0]
    m = det.match_to_truth(d, truths(gal))
    assert m.truth_outcome.tolist() == [det.MATCHED] and m.counts()["spurious"] == 0


@pytest.mark.parametrize("name", ["lsst", "euclid"])


def test_a_galaxy_above_the_threshold_on_every_pixel_is_detected(name):
    """A bright, large galaxy fills its whole stamp above the threshold: sep's pixel stack of one
    slot per stamp pixel was full for it (``internal pixel buffer full``), and the exception
    stopped a 16,384-galaxy run; it must be one detection at the centre, and sep's setting left
    as it was."""
    import sep

    S = SURVEYS[name]
    gal = [(0.0, 0.0, mag_flux(15.0), 4.0, 0.05, 0.0)]
    im, w = noisy_scene(S, gal, np.random.default_rng(3))
    before = sep.get_extract_pixstack()
    d = det.detect(im, w, S.pixel_scale)
    assert sep.get_extract_pixstack() == before
    assert len(d) == 1
    assert np.all(d.segmentation == 1)  # every pixel of the stamp is the galaxy's: the case that failed
    assert math.hypot(d.x[0], d.y[0]) < S.pixel_scale

def test_flux_error_is_the_scatter_over_noise_fields():
    """flux_err against the scatter of the Kron flux over 30 noise realisations of one galaxy."""
    gal = [(0.0, 0.0, mag_flux(24.0), 0.3, 0.0, 0.0)]
    clean = noiseless_scene(LSST, gal)
    rng = np.random.default_rng(3)
    flux, err = [], []
    for _ in range(30):
        d = det.detect(*noisy_scene(LSST, gal, rng, clean), LSST.pixel_scale)
        assert len(d) == 1
        flux.append(d.flux[0])
        err.append(d.flux_err[0])
    # for 30 draws the sample standard deviation is within ~26% of the truth at 2 sigma
    assert 0.65 < np.std(flux, ddof=1) / np.mean(err) < 1.35
    # the error is the sky noise summed over the aperture: sigma * h^2 * sqrt(N_pix), N_pix >= pi 3.5^2
    assert np.mean(err) > survey_sigma(LSST) * LSST.pixel_scale**2 * math.sqrt(math.pi * 3.5**2)


@pytest.mark.parametrize("name", ["lsst", "euclid"])
def test_no_spurious_detections_on_pure_noise(name):
    """At the default 5 sigma the expected rate is < 0.004 per stamp (the Euler characteristic
    below): 40 noise fields give at most one."""
    S = SURVEYS[name]
    rng = np.random.default_rng(7)
    zero = np.zeros((S.stamp_size, S.stamp_size))
    n = sum(len(det.detect(*noisy_scene(S, [], rng, zero), S.pixel_scale)) for _ in range(40))
    assert n <= 1


def test_noise_peaks_follow_the_euler_characteristic():
    """The threshold is in units of the filtered image's own noise: above nu = 3 the number of
    excursions of white noise smoothed by a Gaussian of sigma s pixels is, per pixel, the Euler
    characteristic density (2 pi)^-3/2 (1 / 2 s^2) nu exp(-nu^2 / 2) (Adler 1981, The Geometry of
    Random Fields), which the pixel grid undersamples by ~20% for s = 1.7 px."""
    rng = np.random.default_rng(5)
    nu, fwhm_px, n_fields, n = 3.0, 4.0, 40, 64
    found = sum(len(det.detect(rng.normal(size=(n, n)), np.ones((n, n)), 0.1, threshold=nu, minarea=1,
                               kernel_fwhm=fwhm_px * 0.1)) for _ in range(n_fields))
    s = fwhm_px / (2 * math.sqrt(2 * math.log(2)))
    expected = n_fields * n * n / (2 * math.pi) ** 1.5 / (2 * s * s) * nu * math.exp(-0.5 * nu * nu)
    assert 0.6 * expected < found < 1.1 * expected


# --- pairs ------------------------------------------------------------------------------------

def test_two_galaxies_far_apart_are_both_matched():
    gal = [(-1.3, 0.4, mag_flux(23.5), 0.3, 0.2, 0.0), (1.2, -0.5, mag_flux(24.0), 0.25, -0.1, 0.1)]
    for name, d in detect_all(scene(gal, 1)).items():
        c = det.match_to_truth(d, truths(gal)).counts()
        assert (c["matched"], c["spurious"], c["n_detections"]) == (2, 0, 2), name


def test_close_pair_merged_by_lsst_separated_by_euclid():
    """0.6" (< the LSST PSF FWHM of 0.7"): LSST finds one object holding both centres, an
    unrecognised blend; Euclid and the joint catalogue find both."""
    gal = [(-0.3, 0.0, mag_flux(23.0), 0.2, 0.0, 0.0), (0.3, 0.0, mag_flux(23.0), 0.2, 0.0, 0.0)]
    t = truths(gal)
    for seed in range(3):
        out = detect_all(scene(gal, 100 + seed))
        m = det.match_to_truth(out["lsst"], t)
        assert len(out["lsst"]) == 1
        assert m.truth_outcome.tolist() == [det.BLENDED, det.BLENDED]
        assert {k: v.tolist() for k, v in m.blend_groups().items()} == {0: [0, 1]}
        assert m.counts()["blends"] == 1
        for name in ("euclid", "joint"):
            m = det.match_to_truth(out[name], t)
            assert m.truth_outcome.tolist() == [det.MATCHED, det.MATCHED], name
            assert np.all(m.truth_distance < 0.1), name
        assert set(out["joint"].origin) == {"euclid"}
        group = det.stamp_group(out["lsst"], true_positions=t)
        assert group.flags & det.GROUP_CENTRE_BLENDED


SCENES = [
    [(-1.3, 0.4, mag_flux(23.5), 0.3, 0.2, 0.0), (1.2, -0.5, mag_flux(24.0), 0.25, -0.1, 0.1)],
    [(-0.3, 0.0, mag_flux(23.0), 0.2, 0.0, 0.0), (0.3, 0.0, mag_flux(23.0), 0.2, 0.0, 0.0)],
    [(0.0, 0.0, mag_flux(26.0), 0.25, 0.1, 0.0)],  # below Euclid's limit, above LSST's
    [(0.0, 0.0, mag_flux(23.0), 0.3, 0.1, 0.0), (0.8, 0.3, mag_flux(25.0), 0.2, 0.0, 0.0),
     (-1.5, -1.0, mag_flux(26.0), 0.2, 0.0, 0.0)],
]


@pytest.mark.parametrize("k", range(len(SCENES)))
def test_joint_detection_finds_at_least_what_each_survey_finds(k):
    gal = SCENES[k]
    out = detect_all(scene(gal, 200 + k))
    matched = {name: set(np.flatnonzero(det.match_to_truth(d, truths(gal)).truth_outcome == det.MATCHED))
               for name, d in out.items()}
    assert matched["lsst"] | matched["euclid"] <= matched["joint"]
    assert det.match_to_truth(out["joint"], truths(gal)).counts()["spurious"] == 0


def test_joint_detections_refuse_what_cannot_be_joined():
    ims = scene([(0.0, 0.0, mag_flux(23.0), 0.3, 0.0, 0.0)], 5)
    out = detect_all(ims)
    with pytest.raises(ConfigError, match="no segmentation"):
        det.joint_detections(out["lsst"], det.forced([[0.0, 0.0]]))
    cut = det.detect(ims["euclid"][0][:60, :60], ims["euclid"][1][:60, :60], EUCLID.pixel_scale)
    with pytest.raises(ConfigError, match="co-centred"):
        det.joint_detections(out["lsst"], cut)


# --- groups -----------------------------------------------------------------------------------

def _union_find_groups(pos, ll):
    """Brute force: every pair within ``ll`` joined, O(n^2), labels by first member."""
    n = len(pos)
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if math.hypot(*(pos[i] - pos[j])) <= ll:
                parent[root(i)] = root(j)
    roots = [root(i) for i in range(n)]
    first = {}
    return np.array([first.setdefault(r, len(first)) for r in roots], dtype=np.int64)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 40), ll=st.sampled_from([0.2, 0.7, 1.4, 3.0]))
def test_fof_groups_equal_a_brute_force_union_find(seed, n, ll):
    pos = np.random.default_rng(seed).uniform(-3.2, 3.2, size=(n, 2))
    assert np.array_equal(det.fof_groups(pos, ll), _union_find_groups(pos, ll))


def test_forced_positions_are_the_truths():
    t = np.array([[0.0, 0.05], [1.1, -0.4], [-2.0, 2.5]])
    f = det.forced(t)
    assert np.array_equal(f.positions, t) and f.segmentation is None and np.all(np.isnan(f.flux))
    m = det.match_to_truth(f, t)
    assert m.truth_outcome.tolist() == [det.MATCHED] * 3 and m.truth_detection.tolist() == [0, 1, 2]
    assert np.all(m.truth_distance == 0)
    group = det.stamp_group(f, true_positions=t)
    assert group.index.tolist() == [0, 1, 2] and group.flags == 0  # every object on the stamp
    fof = det.stamp_group(f, true_positions=t, linking_length=1.4)
    assert fof.index.tolist() == [0, 1] and fof.flags == 0  # 1.17" apart: friends; 3.2": not


def test_oversized_group_is_flagged_and_kept_whole():
    ring = [[0.5 * math.cos(a), 0.5 * math.sin(a)] for a in np.linspace(0, 2 * math.pi, det.K_MAX, endpoint=False)]
    ok = det.stamp_group(det.forced(ring))
    assert len(ok.index) == det.K_MAX and not ok.flags & det.GROUP_TOO_LARGE
    big = det.stamp_group(det.forced([[0.0, 0.0]] + ring + [[3.0, 3.0]]))
    assert sorted(big.index.tolist()) == list(range(det.K_MAX + 2)) and big.flags & det.GROUP_TOO_LARGE
    assert big.index[0] == 0 and big.index[-1] == det.K_MAX + 1  # nearest the centre first, (3, 3) last
    assert det.decode_group_flags(big.flags) == ["TOO_LARGE"]
    fof = det.stamp_group(det.forced([[0.0, 0.0]] + ring + [[3.0, 3.0]]), linking_length=1.4)
    assert len(fof.index) == det.K_MAX + 1 and fof.flags & det.GROUP_TOO_LARGE
    assert fof.index[0] == 0 and det.K_MAX + 1 not in fof.index.tolist()  # (3, 3) is no friend


def test_stamp_group_flags_an_empty_or_off_centre_stamp():
    empty = det.stamp_group(det.forced(np.zeros((0, 2))))
    assert empty.flags & det.GROUP_EMPTY and empty.flags & det.GROUP_CENTRE_UNDETECTED and len(empty.index) == 0
    off = det.stamp_group(det.forced([[1.0, 1.0]]))
    assert off.flags == det.GROUP_CENTRE_UNDETECTED and off.index.tolist() == [0]


# --- refusals ---------------------------------------------------------------------------------

@pytest.mark.parametrize("image, weight, scale, message", [
    (np.zeros((8, 8)), np.ones((8, 9)), 0.2, "weight shape"),
    (np.zeros((8, 8)), -np.ones((8, 8)), 0.2, "negative"),
    (np.zeros((8, 8)), np.ones((8, 8)), 0.0, "pixel_scale"),
    (np.zeros((8, 8)), np.ones((8, 8)), -0.1, "pixel_scale"),
    (np.full((8, 8), np.nan), np.ones((8, 8)), 0.2, "non-finite"),
    (np.zeros((8, 8)), np.zeros((8, 8)), 0.2, "zero everywhere"),
    (np.zeros(8), np.ones(8), 0.2, "2-D"),
])
def test_invalid_inputs_are_refused_by_name(image, weight, scale, message):
    with pytest.raises(ConfigError, match=message):
        det.detect(image, weight, scale)


def test_invalid_positions_and_lengths_are_refused():
    with pytest.raises(ConfigError, match="positions"):
        det.fof_groups(np.zeros((3, 3)), 1.0)
    with pytest.raises(ConfigError, match="linking_length"):
        det.fof_groups(np.zeros((3, 2)), 0.0)
    with pytest.raises(ConfigError, match="match_radius"):
        det.match_to_truth(det.forced([[0.0, 0.0]]), [[0.0, 0.0]], match_radius=-1.0)


# --- every truth, one outcome -----------------------------------------------------------------

def _random_detections(rng, n_det, shape=(32, 32), h=0.2):
    """Detections at random positions whose segments are discs of random radii (the nearer
    detection taking a pixel in two discs), some detections left without pixels."""
    ny, nx = shape
    pos = rng.uniform(-3.5, 3.5, size=(n_det, 2))
    radius = rng.uniform(0.0, 1.2, size=n_det)
    gx, gy = np.meshgrid((np.arange(nx) - 0.5 * (nx - 1)) * h, (np.arange(ny) - 0.5 * (ny - 1)) * h)
    seg = np.zeros(shape, dtype=np.int32)
    if n_det:
        d = np.hypot(gx[..., None] - pos[:, 0], gy[..., None] - pos[:, 1])
        inside = d <= radius
        nearest = np.argmin(np.where(inside, d, np.inf), axis=-1)
        seg = np.where(inside.any(axis=-1), nearest + 1, 0).astype(np.int32)
    f = det.forced(pos)
    return det.Detections(**{k: getattr(f, k) for k in ("x", "y", "flux", "flux_err", "x2", "y2", "xy", "a", "b",
                                                         "theta", "snr", "sep_flags")},
                          segmentation=seg, pixel_scale=h, source="random")


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_truth=st.integers(0, 8), n_det=st.integers(0, 8))
def test_every_truth_and_every_detection_gets_exactly_one_outcome(seed, n_truth, n_det):
    rng = np.random.default_rng(seed)
    d = _random_detections(rng, n_det)
    t = rng.uniform(-4.0, 4.0, size=(n_truth, 2))  # some centres outside the 6.4" stamp
    m = det.match_to_truth(d, t)
    c = m.counts()
    assert len(m.truth_outcome) == n_truth and len(m.detection_outcome) == n_det
    assert c["matched"] + c["blended"] + c["undetected"] == n_truth
    assert c["n_detections"] - c["blends"] - c["spurious"] == np.sum(m.detection_outcome == det.DET_MATCHED)
    for i, outcome in enumerate(m.truth_outcome):
        j = m.truth_detection[i]
        if outcome == det.UNDETECTED:
            assert j == -1 and np.isnan(m.truth_distance[i])
        elif outcome == det.MATCHED:  # one to one
            assert m.detection_outcome[j] == det.DET_MATCHED and m.detection_truth[j] == i
            assert m.detection_n_truths[j] == 1
        else:
            assert outcome == det.BLENDED and m.detection_outcome[j] == det.DET_BLEND
            assert m.detection_n_truths[j] >= 2 and i in m.blend_groups()[j]
    assert np.sum(m.detection_n_truths) == c["matched"] + c["blended"]
    assert np.all(m.detection_truth[m.detection_outcome == det.DET_SPURIOUS] == -1)
    # a blend is a segment holding two or more true centres
    for j, held in m.blend_groups().items():
        assert len(held) >= 2 and m.detection_truth[j] in held
