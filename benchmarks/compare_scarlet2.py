"""scarlet2 beside shapecube on blended pairs (issue 22 item 6; not a test).

scarlet2 (Melchior et al.; https://github.com/pmelchior/scarlet2, MIT) models blended scenes from
several observations with their own PSFs and pixel grids ("multi-resolution"), in jax. It is an
optional peer, never a dependency: nothing in ``src/`` imports it. Install it into a venv of its
own (jax may move numpy, and the project's store digests are bit-exact):

    python3 -m venv ../scarlet-venv
    ../scarlet-venv/bin/pip install -e '.[dev,scarlet]'        # scarlet = ["scarlet2>=0.5.1"]
    nice -n 19 ../scarlet-venv/bin/python benchmarks/compare_scarlet2.py --n 16 --out s2.csv

At most ~40 pairs per process (``--start`` / ``--n`` batches into one ``--out``): jax keeps every
pair's executables mapped, ~1,400 memory maps per pair, and a process dies at Linux's default
``vm.max_map_count`` of 65,530 after ~45 pairs (docs/decisions.md#scarlet2).

Only scarlet2's public API is used (``Observation``, ``Frame.from_observations``, ``Scene``,
``Source``, ``SersicMorphology``, ``Parameters``/``Parameter``, ``Scene.fit``, the renderers
``ChannelRenderer``/``ResamplingRenderer``); none of its code is copied.

What is compared, per pair (the first ``--n`` pairs from ``--start`` of a ``sim.scene = "pairs"``
cube: a store made by ``shapecube run --set sim.scene=pairs ...`` given as ``--store``, or, by
default, the same cube simulated in memory, ``simulate(2 x --total, --seed, SimConfig(scene="pairs"))``):
both galaxies of the scene are fitted on the PRIMARY's stamps (LSST 32 x 32 at 0.2", Euclid
64 x 64 at 0.1"), both codes from the true (forced) positions, with the true lensed e as the
ellipticity start (shapecube's default ``fit.start = "truth"``; ``--e-start zero`` starts both at 0):

- scarlet2: two sources with exponential profiles (``SersicMorphology`` with n = 1, free centre,
  size, ellipticity, and one amplitude per observation: the "spectrum" over the channels
  "lsst", "euclid"), fitted (``Scene.fit``, Adam) jointly to both observations and to each alone.
- shapecube: the multi-object fit ``fit.multi.fit_group_method`` with the same two objects (K = 2
  even where the friends-of-friends linking of ``fit.detect`` would split a wide pair: the same
  object list as scarlet2), LM then MCMC (``e``: the posterior mean; ``e_lm``: the LM point) for
  "lsst", "euclid", "jointpix", and "catcomb" per object; with the run's ``--seed`` and galaxy
  index, so a primary's record equals a fitted store's with ``fit.deblend = multi``,
  ``fit.detection = forced`` wherever its FoF group is the pair (separations < 1.4").

scarlet2 settings (docs/decisions.md#scarlet2 says why):

- model frame: ``Frame.from_observations`` (Euclid's grid for the joint fit, the survey's own
  alone) with a Gaussian model PSF of sigma ``--model-sigma`` = 0.3 model pixels (narrower than
  Euclid's pixel-convolved PSF; scarlet2's morphology is the source convolved with the model
  PSF, so its default 0.7 makes the shapes rounder);
- observation PSFs: ``shapecube.sim.psf.psf_image(survey, fwhm)`` drawn on an odd grid
  (stamp_size + 1 pixels, centred on the central pixel, as ``ArrayPSF`` requires);
- WCS: TAN with a CD matrix (scarlet2 reads the PC/CD matrix and ignores CDELT), reference
  point at the primary: CRPIX = stamp centre + ``stamp_offset_S`` / pixel, so both frames
  agree on the sky; the same orientation in both (CD = diag(-h, h) / 3600), so the model's pixel
  axes are the stamps' (x along the columns, y along the rows) and e needs no rotation;
- LSST in the joint fit: ``ResamplingRenderer(padding = --padding = 2)`` (the default 4 is ~8x
  slower for the same shapes), after a ``ChannelRenderer``; each observation is re-matched to
  each scene's new model frame. scarlet2 0.5.1's resampler misplaces the model by twice the
  sub-pixel shift between the frames' central pixels (half an LSST pixel here): measured on a
  test Gaussian and undone by moving the observation's CRPIX (:func:`registered_match`);
- morphology boxes: ``--boxes frame`` (the default) gives every source one box covering the whole
  model frame (side = frame side, made odd), placed at the frame's centre, the source's centre
  then set to its start by ``equinox.tree_at``, so the compiled program is the same for every pair
  (below); ``--boxes fit`` sizes each box by hand (:func:`box_side`, +-6 half-light radii) around
  the source's start, as the first 34 pairs were fitted (on pairs 0-3 the two agree to < 3e-3 in e,
  the wider box adding the light beyond 6 half-light radii, where 60 more Adam iterations move e
  by up to 0.01 jointly); amplitudes started by linear least squares
  at the start morphology; sizes from shapecube's group start (second moments of each object's
  share of the stamps, ``fit.multi.group_start``); Adam steps per iteration: centre
  ``--step-centre`` pixels, amplitude and size 2% of the value, ellipticity ``--step-e``;
  ``--iters`` iterations.

Compilation: ``Scene.fit`` jit-compiles its Adam step anew on every call (its optimiser is a new
closure each time, so jax's in-memory cache misses), and the boxes' sizes and integer places are
compiled in. With ``--boxes frame`` the step's program (and the renderers') are the same for every
pair of a fit, so jax's persistent compilation cache (``--jax-cache``, every entry written) serves
them after the first pair (bit-identical executables): measured on pairs 1-3, one loaded core, CPU
s per pair 18.8 -> 9.4 joint, 3.9 -> 0.7 LSST, 3.4 -> 1.0 Euclid (``--boxes fit`` with the cache:
bit-identical to the CSV, 14.8 joint); the first pair of an empty cache pays the compile.

Conventions: scarlet2's ``ProfileMorphology.ellipticity`` is the distortion chi = (a^2 - b^2) /
(a^2 + b^2) (it shears its coordinates by chi / (1 + sqrt(1 - |chi|^2))), along the model
frame's pixel axes; the cube's e is the reduced shear g = (a - b)/(a + b): :func:`chi_to_g`.
``--isolated`` fits one noiseless, isolated, sheared exponential in both codes and prints e - g.

Output: ``--out`` CSV, one row per object (pair, role, truth, every code's and method's e,
costs), appended pair by pair and resumed (pairs already in it are skipped); then the summary:
mean and rms of e - e_lensed per code, method and component, with bootstrap errors over pairs,
and the CPU seconds per scene. ``--summary-only`` prints the summary of an existing CSV.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import tempfile
import time

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# one core for jax too (XLA's CPU thread pools); process_time counts every thread anyway
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/machine.py, also when imported by tests
from machine import cpu_model  # noqa: E402

from shapecube.sim.survey import EUCLID, LSST  # noqa: E402

SURVEYS = {"lsst": LSST, "euclid": EUCLID}
S2_FITS = {"joint": ("euclid", "lsst"), "lsst": ("lsst",), "euclid": ("euclid",)}
SC_METHODS = ("lsst", "euclid", "jointpix", "catcomb")
CRVAL = (150.0, 2.0)  # any sky position: the tangent point of every frame, at the primary
#: exponential: total flux of SersicMorphology(n=1, size=r) per unit amplitude is SERSIC1_NORM r^2
B1 = 1.6783469900166605  # b_1: the exponential's half-light radius in scale lengths
SERSIC1_NORM = 2.0 * math.pi * math.exp(B1) / B1**2


# --- conventions (ours; no scarlet2 needed) -------------------------------------------------------
def chi_to_g(chi):
    """Distortion chi = (a^2 - b^2)/(a^2 + b^2) (e1, e2 of scarlet2's profiles) -> reduced shear g
    = (a - b)/(a + b), the cube's e: g = chi / (1 + sqrt(1 - |chi|^2)); works on (..., 2)."""
    chi = np.asarray(chi, dtype=np.float64)
    c2 = np.sum(chi**2, axis=-1, keepdims=True)
    return chi / (1.0 + np.sqrt(np.clip(1.0 - c2, 0.0, None)))


def g_to_chi(g):
    """The inverse of :func:`chi_to_g`: chi = 2 g / (1 + |g|^2)."""
    g = np.asarray(g, dtype=np.float64)
    return 2.0 * g / (1.0 + np.sum(g**2, axis=-1, keepdims=True))


def cd_wcs(n: int, pixel_scale: float, offset=(0.0, 0.0), crval=CRVAL):
    """An astropy TAN WCS with a CD matrix for an n x n stamp of ``pixel_scale`` arcsec on which
    the reference object (at ``crval``) sits at ``offset`` (dx, dy arcsec along the columns and
    rows) from the stamp centre: CRPIX (1-based) = (n - 1)/2 + offset / pixel_scale + 1; CD =
    diag(-h, h) / 3600 (x towards smaller RA, as on the sky; every frame alike)."""
    import astropy.wcs

    h = float(pixel_scale) / 3600.0
    w = astropy.wcs.WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [float(crval[0]), float(crval[1])]
    w.wcs.cd = np.array([[-h, 0.0], [0.0, h]])
    c = 0.5 * (n - 1)
    w.wcs.crpix = [c + float(offset[0]) / pixel_scale + 1.0, c + float(offset[1]) / pixel_scale + 1.0]
    w.pixel_shape = (int(n), int(n))
    return w


def sky_to_pixel(xy, n: int, pixel_scale: float, offset=(0.0, 0.0)):
    """Where a sky position (x, y arcsec from the reference object, the fits' sky frame) lies on
    that stamp, in 0-based (column, row) pixel coordinates: (n - 1)/2 + (xy + offset) / h."""
    xy = np.asarray(xy, dtype=np.float64)
    return 0.5 * (n - 1) + (xy + np.asarray(offset, dtype=np.float64)) / pixel_scale


def box_side(r_px: float, e_abs: float, frame_side: int, floor: int = 15) -> int:
    """The odd side (pixels) of a profile's box: +-6 major-axis half-light radii, where a round
    exponential keeps 1 - 5e-4 of its flux; at least ``floor``, at most ``frame_side`` + 1 (odd)."""
    q = (1.0 - min(abs(e_abs), 0.95)) / (1.0 + min(abs(e_abs), 0.95))
    half = int(math.ceil(6.0 * r_px / math.sqrt(q)))
    side = 2 * half + 1
    cap = frame_side + 1 if frame_side % 2 == 0 else frame_side
    return int(min(max(side, floor), cap))


def odd_psf(survey, fwhm=None):
    """The survey's PSF as the stamps see it (``psf_image``: pixel-convolved, unit sum) on an odd
    grid of stamp_size + 1 pixels, centred on its central pixel."""
    from shapecube.sim.psf import psf_image

    return psf_image(survey, fwhm, size=survey.stamp_size + 1)


def bootstrap(values: np.ndarray, groups: np.ndarray, stat, n_boot: int = 1000, seed: int = 0):
    """``stat`` of ``values`` and its bootstrap error, resampling whole ``groups`` (pairs)."""
    values = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(values)
    values, groups = values[ok], np.asarray(groups)[ok]
    if values.size == 0:
        return float("nan"), float("nan")
    ids = np.unique(groups)
    members = [np.flatnonzero(groups == i) for i in ids]
    rng = np.random.default_rng(seed)
    boots = []
    for _ in range(n_boot):
        pick = rng.integers(0, len(ids), len(ids))
        idx = np.concatenate([members[j] for j in pick])
        boots.append(stat(values[idx]))
    return float(stat(values)), float(np.std(boots))


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


# --- scarlet2 -------------------------------------------------------------------------------------
def import_scarlet2(cache_dir: str | None = None):
    """scarlet2 with 64-bit jax and its validation printing off; ``cache_dir``: jax's persistent
    compilation cache there, every entry written (module docstring). ImportError with instructions."""
    try:
        import jax

        jax.config.update("jax_enable_x64", True)
        if cache_dir:
            jax.config.update("jax_compilation_cache_dir", str(cache_dir))
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        import scarlet2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("scarlet2 is an optional peer: pip install 'scarlet2>=0.5.1' (or the extra "
                          "shapecube[scarlet]) into a venv of its own") from exc
    scarlet2.set_validation(False)
    return scarlet2


def _deg(q) -> float:
    return float(q.to("deg").value) if hasattr(q, "to") else float(q)


def observation(scarlet2, image, weight, survey, offset, fwhm=None, crpix_shift=(0.0, 0.0)):
    """A scarlet2 Observation of one stamp (channel = the survey's name), its PSF image and CD
    WCS (:func:`cd_wcs`; CRPIX moved by ``crpix_shift`` (x, y) pixels, :func:`registered_match`)."""
    wcs = cd_wcs(survey.stamp_size, survey.pixel_scale, offset)
    wcs.wcs.crpix = wcs.wcs.crpix + np.asarray(crpix_shift, dtype=np.float64)
    psf = odd_psf(survey, fwhm)
    return scarlet2.Observation(np.asarray(image, np.float64), np.asarray(weight, np.float64),
                                psf=scarlet2.ArrayPSF(psf[None]), wcs=wcs, channels=[survey.name])


def _test_model(frame, sigma=2.0, at=None):
    """A round Gaussian (sigma model pixels) in every channel of ``frame``, at ``at`` (y, x)."""
    C, H, W = frame.bbox.shape
    y0, x0 = at if at is not None else (0.5 * H - 0.3, 0.5 * W + 0.2)
    y, x = np.mgrid[:H, :W]
    g = np.exp(-((x - x0) ** 2 + (y - y0) ** 2) / (2.0 * sigma**2))
    return np.repeat(g[None], C, axis=0), (y0, x0)


def render_offset(obs, frame) -> np.ndarray:
    """(dy, dx) observation pixels between where ``obs.renderer`` puts a test Gaussian of the
    model frame and where the two WCSs say it is (first moments of the rendered image)."""
    import jax.numpy as jnp

    model, (y0, x0) = _test_model(frame)
    out = np.asarray(obs.render(jnp.asarray(model)))[0]
    y, x = np.mgrid[: out.shape[0], : out.shape[1]]
    got = np.array([(out * y).sum(), (out * x).sum()]) / out.sum()
    want = np.asarray(obs.frame.get_pixel(frame.get_sky_coord(np.array([y0, x0]))), dtype=np.float64).reshape(-1)
    return got - want


def _match(scarlet2, obs, frame, padding):
    from scarlet2.frame import get_affine

    same = np.allclose(np.asarray(get_affine(obs.frame.wcs)), np.asarray(get_affine(frame.wcs)))
    if same:
        obs.match(frame)  # an integer shift of the model grid: convolution, no resampling
        return False
    import equinox as eqx
    from scarlet2.renderer import ChannelRenderer, ResamplingRenderer

    steps = [ResamplingRenderer(frame, obs.frame, padding=padding)]
    if obs.frame.channels != frame.channels:
        steps.insert(0, ChannelRenderer(frame, obs.frame))
    obs.match(frame, renderer=steps[0] if len(steps) == 1 else eqx.nn.Sequential(steps))
    return True


def registered_match(scarlet2, make_obs, frame, padding: int = 2, tol: float = 1e-3):
    """The observation ``make_obs(crpix_shift)`` matched to ``frame`` so that its renderer puts the
    model where the WCSs say. A resampled observation is tested with a Gaussian
    (:func:`render_offset`): scarlet2 0.5.1 misplaces it by twice the sub-pixel shift between
    the frames' central pixels (the renderer applies that shift with the wrong sign). Moving the
    observation's CRPIX by Delta moves the image by -Delta against the unmoved WCS (the shift
    changes by -Delta, twice, and the WCS's own prediction by +Delta), so Delta = the offset
    measured at Delta = 0 undoes it; iterated until the residual offset, against the unmoved WCS,
    is below ``tol`` pixels (at most 4 times, else RuntimeError). Returns (observation, the CRPIX
    shift (x, y) pixels; zero for a convolved, unresampled observation)."""
    shift = np.zeros(2)  # (x, y), CRPIX order
    obs = make_obs(shift)
    if not _match(scarlet2, obs, frame, padding):
        return obs, shift
    for _ in range(4):
        err = render_offset(obs, frame) + shift[::-1]  # (y, x): against the unmoved WCS
        if np.all(np.abs(err) < tol):
            return obs, shift
        shift = shift + err[::-1]
        obs = make_obs(shift)
        _match(scarlet2, obs, frame, padding)
    raise RuntimeError(f"scarlet2's renderer still misplaces the model by {err} (y, x) pixels after moving CRPIX by {shift}")


class S2Settings:
    """scarlet2's fit settings (module docstring; the command-line options)."""

    def __init__(self, model_sigma=0.3, padding=2, iters=300, e_rel=1e-6, step_centre=0.05, step_rel=0.02,
                 step_e=0.01, boxes="frame"):
        self.model_sigma, self.padding, self.iters, self.e_rel = float(model_sigma), int(padding), int(iters), float(e_rel)
        self.step_centre, self.step_rel, self.step_e = float(step_centre), float(step_rel), float(step_e)
        if boxes not in ("frame", "fit"):
            raise ValueError(f"boxes: 'frame' or 'fit', not {boxes!r}")
        self.boxes = boxes


def fit_scarlet2(scarlet2, images: dict, weights: dict, offsets: dict, names, positions, r_start, e_start,
                 psf_fwhm: dict | None = None, settings: S2Settings | None = None) -> dict:
    """scarlet2's fit of K exponential sources to the stamps of the surveys ``names``.

    ``positions`` (K, 2): the sources' sky positions (x, y arcsec from the reference object, which
    sits at ``offsets[s]`` from stamp s's centre); ``r_start`` (K,) circularised half-light radii
    (arcsec); ``e_start`` (K, 2) reduced shears. Returns {"e": (K, 2) reduced shear g along the
    stamps' axes, "chi": (K, 2) scarlet2's distortion, "r": (K,) circularised half-light radius
    (arcsec), "xy": (K, 2) fitted positions (arcsec, the sky frame of ``positions``), "amp": (K, C)
    amplitudes, "channels", "crpix_shift": {survey: (x, y)}, "seconds": CPU seconds (observations,
    matching, jit compile and fit)}."""
    import equinox as eqx  # scarlet2's dependency
    import jax.numpy as jnp
    from numpyro.distributions import constraints

    settings = settings or S2Settings()
    t0 = time.process_time()
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    K = positions.shape[0]
    r_start = np.broadcast_to(np.asarray(r_start, dtype=np.float64), (K,))
    chi_start = g_to_chi(np.broadcast_to(np.asarray(e_start, dtype=np.float64), (K, 2)))
    fwhm = psf_fwhm or {}

    def maker(n):
        return lambda shift: observation(scarlet2, images[n], weights[n], SURVEYS[n], offsets[n], fwhm.get(n), shift)

    first = [maker(n)(np.zeros(2)) for n in names]
    frame = scarlet2.Frame.from_observations(first, model_psf=scarlet2.GaussianPSF(settings.model_sigma))
    obs, shifts = [], {}
    for n in names:
        o, sh = registered_match(scarlet2, maker(n), frame, settings.padding)
        obs.append(o)
        shifts[n] = tuple(float(v) for v in sh)
    from scarlet2.frame import get_pixel_size

    h = _deg(get_pixel_size(frame.wcs)) * 3600.0  # model pixel, arcsec
    ref = SURVEYS[names[0]] if len(names) == 1 else min((SURVEYS[n] for n in names), key=lambda s: s.pixel_scale)
    ref_wcs = cd_wcs(ref.stamp_size, ref.pixel_scale, offsets[ref.name])
    centres = []
    for xy in positions:
        px = sky_to_pixel(xy, ref.stamp_size, ref.pixel_scale, offsets[ref.name])
        sky = ref_wcs.pixel_to_world(px[0], px[1])
        centres.append(np.asarray(frame.get_pixel(sky), dtype=np.float64).reshape(-1))  # (y, x)
    H, W = frame.bbox.spatial.shape
    if settings.boxes == "fit":
        sides = [box_side(r / h, float(np.hypot(*chi_to_g(c))), max(H, W)) for r, c in zip(r_start, chi_start)]
        anchors = centres
    else:  # one frame-covering box per source at the frame's centre: the same program for every pair
        side = max(H, W) + 1 - max(H, W) % 2
        sides = [side] * K
        anchors = [np.asarray(frame.bbox.spatial.center, dtype=np.float64)] * K
    C = len(frame.channels)

    def build(spectra):
        with scarlet2.Scene(frame) as scene:
            for k in range(K):
                morph = scarlet2.SersicMorphology(1.0, jnp.asarray(r_start[k] / h), ellipticity=jnp.asarray(chi_start[k]),
                                                  shape=(sides[k], sides[k]))
                scarlet2.Source(jnp.asarray(anchors[k]), jnp.asarray(spectra[k]), morph)
        for k in range(K):  # the box stays where it was placed; the profile's centre moves to the start
            if anchors[k] is not centres[k]:
                scene = eqx.tree_at(lambda s, k=k: s.sources[k].center, scene, jnp.asarray(centres[k]))
        return scene

    # amplitudes: linear least squares per observation at the start morphologies
    unit = build(np.ones((K, C)))
    amp = np.ones((K, C))
    for o in obs:
        cols = np.stack([np.asarray(o.render(unit.evaluate_source(src))).ravel() for src in unit.sources], axis=1)
        w = np.asarray(o.weights).ravel()
        d = np.asarray(o.data).ravel()
        a = np.linalg.lstsq(cols * np.sqrt(w)[:, None], d * np.sqrt(w), rcond=None)[0]
        c = frame.channels.index(o.frame.channels[0])
        floor = 1e-3 * max(float(np.max(np.abs(a))), 1e-30)
        amp[:, c] = np.maximum(a, floor)
    scene = build(amp)

    def rel(x, *args):
        return settings.step_rel * jnp.linalg.norm(x)

    with scarlet2.Parameters(scene):
        for k, src in enumerate(scene.sources):
            scarlet2.Parameter(src.center, name=f"center.{k}", stepsize=settings.step_centre)
            scarlet2.Parameter(src.spectrum, name=f"spectrum.{k}", constraint=constraints.positive, stepsize=rel)
            scarlet2.Parameter(src.morphology.size, name=f"size.{k}", constraint=constraints.positive, stepsize=rel)
            scarlet2.Parameter(src.morphology.ellipticity, name=f"ellipticity.{k}",
                               constraint=scarlet2.constraint.unit_disk, stepsize=settings.step_e)
    fitted = scene.fit(obs, max_iter=settings.iters, e_rel=settings.e_rel, progress_bar=False)
    chi = np.array([np.asarray(s.morphology.ellipticity, dtype=np.float64) for s in fitted.sources])
    cen = np.array([np.asarray(s.center, dtype=np.float64) for s in fitted.sources])
    out = {
        "chi": chi,
        "e": chi_to_g(chi),
        "r": np.array([float(s.morphology.size) for s in fitted.sources]) * h,
        "xy": positions + (cen - np.array(centres))[:, ::-1] * h,  # model pixel axes = the stamps' axes
        "amp": np.array([np.asarray(s.spectrum, dtype=np.float64) for s in fitted.sources]),
        "channels": list(frame.channels),
        "crpix_shift": shifts,
    }
    out["seconds"] = time.process_time() - t0
    return out


# --- shapecube ------------------------------------------------------------------------------------
def fit_shapecube(images: dict, weights: dict, offsets: dict, positions, e_start, seed: int, index: int,
                  config=None, psf_fwhm: dict | None = None) -> dict:
    """shapecube's group fits (``fit.multi.fit_group_method``) of the objects at ``positions``
    ((K, 2) arcsec, sky frame with the reference object at the origin, ``offsets[s]`` from stamp
    s's centre, as ``fit.blends`` passes a scene's stamps), per method: {method: {"e", "e_lm",
    "flags", "seconds"}} for lsst, euclid, jointpix and catcomb (per object, from the two
    single-survey fits, e_lm NaN)."""
    from shapecube.fit.batch import galaxy_psfs
    from shapecube.fit.catcomb import catcomb
    from shapecube.fit.config import FIT_METHODS, FitConfig, wcs_jacobian
    from shapecube.fit.multi import fit_group_method

    config = config or FitConfig(deblend="multi")
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    fw = None if psf_fwhm is None else {s: np.array([psf_fwhm[s]]) for s in psf_fwhm}
    psfs = {s: m[0] for s, m in galaxy_psfs(SURVEYS, fw, 0, int(index), int(seed), config).items()}
    jac = {s: wcs_jacobian(SURVEYS[s].pixel_scale, 0.0, offsets[s]) for s in SURVEYS}
    out = {}
    for method, names in FIT_METHODS.items():
        t0 = time.process_time()
        objs = fit_group_method({n: images[n] for n in names}, {n: weights[n] for n in names}, SURVEYS, psfs,
                                positions, config, int(seed), int(index), method, {n: jac[n] for n in names},
                                e_start=e_start)
        out[method] = {"e": np.array([o["e"] for o in objs]), "e_lm": np.array([o["e_lm"] for o in objs]),
                       "flags": np.array([o["fit_flags"] for o in objs]), "e_err": np.array([o["e_err"] for o in objs]),
                       "s2n": np.array([o["s2n"] for o in objs]), "seconds": time.process_time() - t0}
    lo, eu = out["lsst"], out["euclid"]
    e, _, _ = catcomb(lo["e"], lo["e_err"], lo["s2n"], eu["e"], eu["e_err"], eu["s2n"])
    out["catcomb"] = {"e": np.asarray(e), "e_lm": np.full_like(lo["e_lm"], np.nan), "flags": lo["flags"] | eu["flags"],
                      "seconds": 0.0}
    return out


# --- the isolated check ---------------------------------------------------------------------------
def isolated_stamps(g=(0.2, -0.1), hlr=0.4, flux=100.0, snr=None, seed=0):
    """One exponential of half-light radius ``hlr`` (arcsec, circularised) sheared to ``g``, drawn
    by GalSim with each survey's PSF and pixel at the stamps' centres (noiseless unless ``snr``:
    Gaussian noise of peak / snr). Returns images, weights, offsets (zero) in the cube's units
    (flux per arcsec^2)."""
    import galsim

    from shapecube.sim.psf import galsim_psf

    rng = np.random.default_rng(seed)
    images, weights = {}, {}
    for name, s in SURVEYS.items():
        gal = galsim.Exponential(half_light_radius=hlr, flux=flux).shear(g1=g[0], g2=g[1])
        im = galsim.Convolve(gal, galsim_psf(s)).drawImage(nx=s.stamp_size, ny=s.stamp_size, scale=s.pixel_scale)
        a = im.array.astype(np.float64) / s.pixel_scale**2
        sig = a.max() / (snr if snr else 1e4)
        images[name] = a + (rng.normal(0.0, sig, a.shape) if snr else 0.0)
        weights[name] = np.full(a.shape, sig**-2)
    return images, weights, {n: (0.0, 0.0) for n in SURVEYS}


def isolated_check(settings: S2Settings, g=(0.2, -0.1), hlr=0.4, fits=tuple(S2_FITS)):
    """scarlet2's e - g on :func:`isolated_stamps`, started round at 0.3": {fit: (e, e - g, seconds)}."""
    scarlet2 = import_scarlet2()
    images, weights, offsets = isolated_stamps(g, hlr)
    res = {}
    for fit in fits:
        r = fit_scarlet2(scarlet2, images, weights, offsets, S2_FITS[fit], [[0.0, 0.0]], [0.3], [[0.0, 0.0]],
                         settings=settings)
        res[fit] = (r["e"][0], r["e"][0] - np.asarray(g), r["seconds"], r["r"][0], r["xy"][0])
    return res


# --- the pairs ------------------------------------------------------------------------------------
def open_pairs(store: str | None, seed: int, total: int):
    """The pairs cube: the store at ``store`` (a ``sim.scene = "pairs"`` run), or ``total`` pairs
    simulated in memory (lazy; each pair drawn when read)."""
    import json

    import xarray as xr

    if store:
        ds = xr.open_zarr(store, consolidated=False)
        sim = json.loads(ds.attrs.get("simulation_config", "{}"))
        if sim.get("scene") != "pairs":
            raise SystemExit(f"{store}: sim.scene is {sim.get('scene')!r}, not 'pairs'")
        return ds, int(ds.attrs["seed"])
    from shapecube.sim.stamps import SimConfig, simulate

    return simulate(2 * int(total), int(seed), chunk=2, config=SimConfig(scene="pairs")), int(seed)


def read_pair(ds, p: int) -> dict:
    """Pair ``p`` of the cube: its two rows, primary first, as numpy."""
    sub = ds.isel(galaxy=slice(2 * p, 2 * p + 2)).compute()
    role = sub["scene_role"].values
    order = np.argsort(role)
    rows = {}
    for v in ("e_lensed", "position", "mag", "size", "sersic_n", "neighbour_distance", "stamp_offset_lsst",
              "stamp_offset_euclid", "psf_fwhm_lsst", "psf_fwhm_euclid", "blendedness_lsst", "blendedness_euclid",
              "image_lsst", "image_euclid", "weight_lsst", "weight_euclid", "scene", "scene_role"):
        if v in sub:
            rows[v] = np.asarray(sub[v].values)[order]
    rows["galaxy"] = np.asarray(sub["galaxy"].values)[order]
    if "e" in sub and "fit_config" in ds.attrs:
        rows["store_e"] = {m: np.asarray(sub["e"].sel({"method": m}).values)[order] for m in SC_METHODS}
    if role[order][0] != 0:
        raise SystemExit(f"pair {p}: no primary (scene_role 0) among galaxies {rows['galaxy']}")
    return rows


COLUMNS = (["pair", "galaxy", "role", "mag", "size", "sersic_n", "separation", "blendedness_lsst",
            "blendedness_euclid", "e_lensed_1", "e_lensed_2"]
           + [f"s2_{f}_{c}" for f in S2_FITS for c in (1, 2)]
           + [f"s2_{f}_r" for f in S2_FITS] + [f"s2_{f}_moved" for f in S2_FITS]
           + [f"sc_{m}_{c}" for m in SC_METHODS for c in (1, 2)]
           + [f"sc_{m}_lm_{c}" for m in ("lsst", "euclid", "jointpix") for c in (1, 2)]
           + [f"sc_{m}_flags" for m in SC_METHODS]
           + [f"store_{m}_{c}" for m in SC_METHODS for c in (1, 2)]
           + [f"s2_{f}_s" for f in S2_FITS] + [f"sc_{m}_s" for m in ("lsst", "euclid", "jointpix")])


def done_pairs(path: str) -> set:
    if not os.path.exists(path):
        return set()
    with open(path, newline="") as fh:
        return {int(r["pair"]) for r in csv.DictReader(fh)}


def run_pair(scarlet2, ds, p: int, seed: int, settings: S2Settings, e_start: str, config) -> list[dict]:
    """Both codes on pair ``p``: one CSV row per object (COLUMNS)."""
    from shapecube.fit.gmix.models import mixture_T_over_rhalf2
    from shapecube.fit.multi import group_stampset, group_start

    r = read_pair(ds, p)
    images = {s: r[f"image_{s}"][0].astype(np.float64) for s in SURVEYS}
    weights = {s: r[f"weight_{s}"][0].astype(np.float64) for s in SURVEYS}
    offsets = {s: r[f"stamp_offset_{s}"][0] for s in SURVEYS}
    fwhm = {s: float(r[f"psf_fwhm_{s}"][0]) for s in SURVEYS} if "psf_fwhm_lsst" in r else None
    pos = r["position"] - r["position"][0]
    e0 = r["e_lensed"] if e_start == "truth" else np.zeros((2, 2))
    sc = fit_shapecube(images, weights, offsets, pos, e0, seed, int(r["galaxy"][0]), config, fwhm)
    # scarlet2's size start: shapecube's group start T (the objects' shares of both stamps)
    from shapecube.fit.config import wcs_jacobian

    jac = {s: wcs_jacobian(SURVEYS[s].pixel_scale, 0.0, offsets[s]) for s in SURVEYS}
    gs = group_stampset(images, weights, SURVEYS, None, pos, config, jac)
    T = group_start(gs)[4::6]
    r0 = np.sqrt(np.clip(T, 1e-4, None) / mixture_T_over_rhalf2("exp"))
    s2 = {f: fit_scarlet2(scarlet2, images, weights, offsets, names, pos, r0, e0, fwhm, settings)
          for f, names in S2_FITS.items()}
    rows = []
    for k in range(2):
        row = {"pair": p, "galaxy": int(r["galaxy"][k]), "role": int(r["scene_role"][k]), "mag": r["mag"][k],
               "size": r["size"][k], "sersic_n": r["sersic_n"][k], "separation": float(np.hypot(*pos[1])),
               "blendedness_lsst": r.get("blendedness_lsst", [np.nan] * 2)[k],
               "blendedness_euclid": r.get("blendedness_euclid", [np.nan] * 2)[k],
               "e_lensed_1": r["e_lensed"][k, 0], "e_lensed_2": r["e_lensed"][k, 1]}
        for f, res in s2.items():
            row[f"s2_{f}_1"], row[f"s2_{f}_2"] = res["e"][k]
            row[f"s2_{f}_r"] = res["r"][k]
            row[f"s2_{f}_moved"] = float(np.hypot(*(res["xy"][k] - pos[k])))
            row[f"s2_{f}_s"] = res["seconds"]
        for m in SC_METHODS:
            row[f"sc_{m}_1"], row[f"sc_{m}_2"] = sc[m]["e"][k]
            row[f"sc_{m}_flags"] = int(sc[m]["flags"][k])
            if m != "catcomb":
                row[f"sc_{m}_lm_1"], row[f"sc_{m}_lm_2"] = sc[m]["e_lm"][k]
                row[f"sc_{m}_s"] = sc[m]["seconds"]
            if "store_e" in r and k == 0:  # the store's primary row: its own stamps = these
                row[f"store_{m}_1"], row[f"store_{m}_2"] = r["store_e"][m][0]
        rows.append(row)
    return rows


def summarise(path: str, n_boot: int = 1000) -> str:
    """The summary table of a results CSV (markdown)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return "no rows"

    def col(name):
        return np.array([float(r[name]) if r.get(name) not in (None, "") else np.nan for r in rows])

    pair = col("pair").astype(int)
    truth = np.stack([col("e_lensed_1"), col("e_lensed_2")], axis=1)
    npairs = len(np.unique(pair))
    lines = [f"{npairs} pairs, {len(rows)} objects ({path})", "",
             "| code | fit | mean de1 | mean de2 | rms de1 | rms de2 | CPU s per scene |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    cases = ([("scarlet2", f, f"s2_{f}", f"s2_{f}_s") for f in S2_FITS]
             + [("shapecube MCMC", m, f"sc_{m}", None if m == "catcomb" else f"sc_{m}_s") for m in SC_METHODS]
             + [("shapecube LM", m, f"sc_{m}_lm", None) for m in ("lsst", "euclid", "jointpix")])
    for code, fit, pre, tcol in cases:
        d = np.stack([col(f"{pre}_1"), col(f"{pre}_2")], axis=1) - truth
        cells = []
        for stat in (np.mean, rms):
            for c in range(2):
                v, err = bootstrap(d[:, c], pair, stat, n_boot)
                cells.append(f"{v:+.4f} ± {err:.4f}" if stat is np.mean else f"{v:.4f} ± {err:.4f}")
        if tcol:
            t = col(tcol)[::2] if len(rows) % 2 == 0 else col(tcol)
            cost = f"{np.nanmean(t):.2f}"
        else:
            cost = "-"
        lines.append(f"| {code} | {fit} | " + " | ".join(cells) + f" | {cost} |")
    s2 = sum(np.nanmean(col(f"s2_{f}_s")[::2]) for f in S2_FITS)
    sc = sum(np.nanmean(col(f"sc_{m}_s")[::2]) for m in ("lsst", "euclid", "jointpix"))
    lines += ["", f"CPU seconds per scene, all three fits: scarlet2 {s2:.1f}, shapecube {sc:.1f} "
              f"(LM + MCMC; {cpu_model()})"]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", help="a sim.scene = pairs store (default: simulate the pairs in memory)")
    ap.add_argument("--seed", type=int, default=1, help="master seed of the simulated pairs (default 1)")
    ap.add_argument("--total", type=int, default=256, help="pairs in the simulated cube (default 256: 512 galaxies)")
    ap.add_argument("--start", type=int, default=0, help="first pair (default 0)")
    ap.add_argument("--n", type=int, default=8, help="pairs to fit (default 8)")
    ap.add_argument("--out", default="scarlet2_pairs.csv", help="results CSV, appended and resumed")
    ap.add_argument("--e-start", choices=("truth", "zero"), default="truth")
    ap.add_argument("--model-sigma", type=float, default=0.3, help="scarlet2's model PSF sigma, model pixels")
    ap.add_argument("--padding", type=int, default=2, help="ResamplingRenderer padding")
    ap.add_argument("--iters", type=int, default=300, help="scarlet2 Adam iterations")
    ap.add_argument("--step-centre", type=float, default=0.05)
    ap.add_argument("--step-e", type=float, default=0.01)
    ap.add_argument("--boxes", choices=("frame", "fit"), default="frame",
                    help="morphology boxes: frame-covering (default; compiled once) or sized per source")
    ap.add_argument("--jax-cache", default=os.path.join(tempfile.gettempdir(), "shapecube-scarlet2-jax"),
                    help="jax's persistent compilation cache directory ('' for none; default %(default)s)")
    ap.add_argument("--isolated", action="store_true", help="only the isolated sheared-galaxy check")
    ap.add_argument("--summary-only", action="store_true")
    args = ap.parse_args(argv)
    settings = S2Settings(args.model_sigma, args.padding, args.iters, step_centre=args.step_centre, step_e=args.step_e,
                          boxes=args.boxes)
    if args.summary_only:
        print(summarise(args.out))
        return 0
    scarlet2 = import_scarlet2(args.jax_cache or None)
    import jax

    print(f"scarlet2 {scarlet2.__version__}, jax {jax.__version__}, numpy {np.__version__}; {cpu_model()}", flush=True)
    if args.isolated:
        for fit, (e, de, sec, r, xy) in isolated_check(settings).items():
            print(f"isolated, {fit}: e = ({e[0]:+.5f}, {e[1]:+.5f}), e - g = ({de[0]:+.5f}, {de[1]:+.5f}), "
                  f"r = {r:.4f}\", centre ({xy[0]:+.1e}, {xy[1]:+.1e})\", {sec:.1f} CPU s", flush=True)
        return 0
    from shapecube.fit.config import FitConfig

    config = FitConfig(deblend="multi")
    ds, seed = open_pairs(args.store, args.seed, args.total)
    if args.store and "fit_config" in ds.attrs:
        import json

        config = FitConfig(**{k: v for k, v in json.loads(ds.attrs["fit_config"]).items()
                              if k in FitConfig.__dataclass_fields__})
    npairs = ds.sizes["galaxy"] // 2
    done = done_pairs(args.out)
    # numba's compile out of shapecube's timings (scarlet2's jit compile is counted where it happens)
    im, wt, off = isolated_stamps()
    fit_shapecube(im, wt, off, [[0.0, 0.0]], [[0.0, 0.0]], seed, 0, config)
    new = not os.path.exists(args.out)
    with open(args.out, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        if new:
            w.writeheader()
        for p in range(args.start, min(args.start + args.n, npairs)):
            if p in done:
                continue
            t0 = time.time()
            rows = run_pair(scarlet2, ds, p, seed, settings, args.e_start, config)
            for row in rows:
                w.writerow({k: row.get(k, "") for k in COLUMNS})
            fh.flush()
            print(f"pair {p}: sep {rows[0]['separation']:.2f}\", scarlet2 joint e1 {rows[0]['s2_joint_1']:+.3f} "
                  f"shapecube jointpix {rows[0]['sc_jointpix_1']:+.3f} truth {rows[0]['e_lensed_1']:+.3f}; "
                  f"{time.time() - t0:.0f} s wall", flush=True)
    print(summarise(args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
