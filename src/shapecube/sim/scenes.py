"""Blended scenes: galaxies of the population drawn together, one image per scene and survey
(``SimConfig.scene``; docs/decisions.md#scenes).

A scene holds a fixed number of galaxies, :func:`n_per_scene`: 1 ("isolated", the paper's stamps,
drawn by ``shapecube.sim.stamps`` and never here), 2 ("pairs") or ``field_galaxies`` ("field").
Galaxy i belongs to scene i // n_per_scene; the scene's first galaxy, its primary (role 0), gives
every member its shear (each member's ``e_lensed`` follows from it by ``population.lens``) and its
PSF. The population, noise-free truth and PSF draws of a seed are those of the isolated run; the
layout comes from a stream of its own, ``galaxy_rng(seed, first galaxy, "scene")``, and each
tile's noise from ``galaxy_seed(seed, first galaxy, "scene-noise:S")``.

The tile (:func:`scene_tile`): a square of side L arcsec on the sky, a whole number of pixels in
both surveys, so the Euclid-like and LSST-like images of a scene show the same galaxies.
"pairs": the primary at the tile's centre, the neighbour at separation s (uniform in
``pair_separation``) and angle phi (uniform in [0, 2 pi)); the tile is not periodic and holds
both galaxies' stamps with a margin of two pixels. "field": the members uniform on a periodic
tile of area n / ``field_density`` (a Poisson process conditioned on its count), L rounded to
whole pixels.

Drawing (:func:`draw_scene`): each galaxy, convolved with the scene's PSF, is drawn in a box of
2 x stamp_size pixels around it and added into the tile, modulo the tile's side in a field (the
light leaving one edge enters at the other) and clipped at the edges of a pair's tile (outside
every stamp). The noise is the tile's, as ``stamps.add_noise`` gives the isolated stamps theirs:
by FFT (LSST-like) Poisson(image + sky) - sky; by photon shooting (Euclid-like) each galaxy's
photons shot into its box, plus Poisson(sky) - sky. Each galaxy's stamp is cut from the tile
where it is nearest to centred on the galaxy (:func:`stamp_corner`; with wrap-around in a
field), so overlapping stamps share their pixels and their noise exactly. The galaxy then sits at
``stamp_offset_S`` (arcsec, dx along the columns, dy along the rows; within half a pixel) from its
stamp's centre: the convention of ``wcs_offset_S``, and the fitter takes it as a known offset.

Blending (:func:`blending`), per galaxy and survey, from the noiseless images (clipped at 0):
the footprint is the pixels of the galaxy's stamp where its own image exceeds the per-pixel sky
noise rms (``FOOTPRINT_SIGMA`` times it); ``blendedness_S`` is the fraction of the flux in the
footprint that belongs to the other galaxies (NaN for an empty footprint); ``n_on_stamp_S``
counts the other galaxies whose footprint on the tile reaches into the stamp and
``n_off_stamp_S`` those of them that the stamp's edge cuts: a neighbour partly off the stamp is
recorded, never lost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import galsim
import numpy as np

from shapecube.errors import ConfigError
from shapecube.sim.drawing import add_noise, draw_source, galaxy_profile
from shapecube.sim.population import lens
from shapecube.sim.psf import galsim_psf
from shapecube.sim.seeds import galaxy_rng, galaxy_seed
from shapecube.sim.survey import SURVEY_NAMES

__all__ = ["SCENES", "scene_fields", "FOOTPRINT_SIGMA", "SCENE_TRUTH_ATTRS", "SCENE_BLEND_ATTRS", "Tile", "n_per_scene", "check_scene_chunks",
           "scene_tile", "scene_truth", "neighbour_distance", "stamp_corner", "cut", "draw_scene", "SceneImages",
           "blending", "scene_arrays"]

#: What one image holds: one galaxy per stamp (the paper's; drawn by ``shapecube.sim.stamps``), a
#: galaxy and a neighbour, or a periodic field tile of ``field_galaxies``
SCENES = ("isolated", "pairs", "field")
#: a galaxy's footprint: its own noiseless image above this many per-pixel sky noise rms
FOOTPRINT_SIGMA = 1.0
#: margin (pixels) between a pair's stamps and its tile's edge: a neighbour's footprint crossing a
#: stamp's edge is seen on the tile
_PAIR_MARGIN = 2

#: the truth of a scene (galaxy dim; with ``_S`` per survey), recorded only when scene != "isolated"
SCENE_TRUTH_ATTRS = {
    "scene": ("1", "index of the galaxy's scene (galaxy // galaxies per scene)"),
    "scene_role": ("1", "0: the scene's primary, whose shear and PSF every member shares; 1, 2, ...: the others"),
    "position": ("arcsec", "the galaxy's position in its scene's tile: (x, y) from the tile centre along the pixel "
                           "columns, rows"),
    "neighbour_distance": ("arcsec", "distance to the nearest other galaxy of the scene (minimum image on a field's "
                                     "periodic tile)"),
    **{f"stamp_offset_{s}": ("arcsec", f"{s.upper()}-like stamp, cut from the scene's tile: the galaxy's true position "
                                       f"from the stamp centre (dx, dy along the pixel columns, rows)")
       for s in SURVEY_NAMES},
}
#: what the drawing finds (galaxy dim), computed with the stamps
SCENE_BLEND_ATTRS = {
    **{f"blendedness_{s}": ("1", f"{s.upper()}-like: fraction of the noiseless flux in the galaxy's footprint (its "
                                 f"stamp's pixels where its own image exceeds the sky noise rms) that belongs to other "
                                 f"galaxies; NaN for an empty footprint") for s in SURVEY_NAMES},
    **{f"n_on_stamp_{s}": ("1", f"{s.upper()}-like: other galaxies of the scene whose footprint reaches into this "
                                f"galaxy's stamp") for s in SURVEY_NAMES},
    **{f"n_off_stamp_{s}": ("1", f"{s.upper()}-like: of those, the galaxies whose footprint the stamp's edge cuts "
                                 f"(partly off the stamp)") for s in SURVEY_NAMES},
}
#: dtypes of the blend variables
SCENE_BLEND_DTYPES = {**{f"blendedness_{s}": np.float64 for s in SURVEY_NAMES},
                      **{f"n_{q}_stamp_{s}": np.int32 for s in SURVEY_NAMES for q in ("on", "off")}}


def _real(value) -> bool:
    return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            and math.isfinite(value))


def scene_fields(config) -> dict:
    """The scene fields of ``config`` checked (a ConfigError naming the field) and normalised:
    {pair_separation: (lo, hi) floats (a number x is (x, x), a fixed separation), field_density:
    float, field_galaxies: int}. Scenes of registered frames are refused (not supported yet)."""
    if config.scene not in SCENES:
        raise ConfigError(f"SimConfig: scene must be one of {SCENES}, got {config.scene!r}")
    value = config.pair_separation
    pair = (value, value) if _real(value) else tuple(value) if isinstance(value, (list, tuple)) else ()
    if len(pair) != 2 or not all(_real(v) for v in pair) or not 0 <= pair[0] <= pair[1]:
        raise ConfigError(f"SimConfig: pair_separation must be a number >= 0 or a range [lo, hi] with "
                          f"0 <= lo <= hi (arcsec), got {value!r}")
    if not (_real(config.field_density) and config.field_density > 0):
        raise ConfigError(f"SimConfig: field_density must be a positive number (galaxies per arcmin^2), "
                          f"got {config.field_density!r}")
    count = config.field_galaxies
    if not (isinstance(count, (int, np.integer)) and not isinstance(count, bool) and count >= 2):
        raise ConfigError(f"SimConfig: field_galaxies must be an integer >= 2, got {count!r}")
    if config.scene != "isolated" and config.registered:
        raise ConfigError(f"SimConfig: scene {config.scene!r} needs registration = 'aligned' and registration_error "
                          f"= 0 (scenes of registered frames are not supported yet), got registration = "
                          f"{config.registration!r}, registration_error = {config.registration_error!r}")
    return {"pair_separation": (float(pair[0]), float(pair[1])), "field_density": float(config.field_density),
            "field_galaxies": int(count)}


def n_per_scene(config) -> int:
    """Galaxies per scene: 1 (isolated), 2 (pairs), ``field_galaxies`` (field)."""
    return {"isolated": 1, "pairs": 2, "field": config.field_galaxies}[config.scene]


def check_scene_chunks(n_galaxies: int, chunk: int, config) -> None:
    """Refuse a cube that would split a scene: scenes are drawn whole, so the number of galaxies
    and the chunk must both be multiples of the galaxies per scene."""
    m = n_per_scene(config)
    for what, value in (("n_galaxies", n_galaxies), ("chunk", chunk)):
        if int(value) % m:
            raise ConfigError(f"{what} = {int(value)} is not a multiple of the {m} galaxies per scene of scene = "
                              f"{config.scene!r}: a scene is never split across chunks")


@dataclass(frozen=True)
class Tile:
    """A scene's image on the sky: ``side`` (arcsec), ``pixels`` per side in each survey
    ({name: int}), ``periodic`` (a field's tile wraps around)."""

    side: float
    pixels: dict
    periodic: bool


def _scale(survey) -> Fraction:
    """The survey's pixel scale as an exact fraction (arcsec)."""
    return Fraction(survey.pixel_scale).limit_denominator(10**6)


def _pixel_unit(config) -> Fraction:
    """The smallest length (arcsec) that is a whole number of pixels in every survey."""
    scales = [_scale(config.survey(s)) for s in SURVEY_NAMES]
    return Fraction(math.lcm(*(f.numerator for f in scales)), math.gcd(*(f.denominator for f in scales)))


def scene_tile(config) -> Tile | None:
    """The tile of ``config``'s scenes (None for isolated galaxies); refuses (ConfigError naming
    the fields) a layout that cannot be cut into stamps."""
    if config.scene == "isolated":
        return None
    unit = _pixel_unit(config)
    surveys = {name: config.survey(name) for name in SURVEY_NAMES}
    widest = max(s.stamp_side for s in surveys.values())
    if unit > widest:
        raise ConfigError(f"SimConfig: scene {config.scene!r} needs a tile that is a whole number of pixels in both "
                          f"surveys, but the pixel scales (lsst.pixel_scale, euclid.pixel_scale) "
                          f"{[s.pixel_scale for s in surveys.values()]} have no common multiple below the stamp side "
                          f"{widest:g}\"")
    if config.scene == "pairs":
        need = 2 * max(config.pair_separation[1] + (s.stamp_size / 2 + _PAIR_MARGIN) * s.pixel_scale
                       for s in surveys.values())
        m = math.ceil(Fraction(need).limit_denominator(10**9) / unit)
        # the primary, at the tile's centre, is centred in its stamp where the tile has the stamp's parity
        for k in range(m, m + 4):
            if all((k * unit / _scale(s)) % 2 == s.stamp_size % 2 for s in surveys.values()):
                m = k
                break
    else:
        target = 60.0 * math.sqrt(config.field_galaxies / config.field_density)
        m = max(1, round(target / float(unit)))
        if m * unit < 2 * widest:
            raise ConfigError(f"SimConfig: a field tile of field_galaxies = {config.field_galaxies} at field_density = "
                              f"{config.field_density:g} per arcmin^2 is {float(m * unit):g}\" wide, less than twice "
                              f"the widest stamp ({widest:g}\"): a galaxy would meet its own periodic image; "
                              f"raise field_galaxies or lower field_density")
    return Tile(side=float(m * unit), pixels={name: int(m * unit / _scale(s)) for name, s in surveys.items()},
                periodic=config.scene == "field")


def neighbour_distance(positions: np.ndarray, side: float | None = None) -> np.ndarray:
    """Per galaxy of one scene (positions [m, 2], arcsec), the distance to the nearest other one;
    ``side``: the periodic tile's side (minimum image), or None."""
    d = positions[:, None, :] - positions[None, :, :]
    if side is not None:
        d = d - side * np.round(d / side)
    r = np.hypot(d[..., 0], d[..., 1])
    np.fill_diagonal(r, np.inf)
    return r.min(axis=1)


def stamp_corner(position, pixel_scale: float, tile_pixels: int, size: int):
    """Where a ``size``-pixel stamp around a galaxy at ``position`` (arcsec from the tile centre,
    [..., 2] as (x, y)) is cut from a tile of ``tile_pixels`` per side: its first column and row
    (int64 [..., 2]; outside [0, tile_pixels) on a periodic tile, which wraps), the ones that
    bring the stamp's centre nearest the galaxy; and the galaxy's offset from that centre
    (arcsec [..., 2], each within half a pixel)."""
    u = np.asarray(position, dtype=np.float64) / pixel_scale + (tile_pixels - 1) / 2.0  # 0: first pixel's centre
    start = u - (size - 1) / 2.0
    corner = np.floor(start + 0.5)
    return corner.astype(np.int64), (start - corner) * pixel_scale


def _add(tile: np.ndarray, box: np.ndarray, corner, periodic: bool) -> None:
    """Add ``box`` into ``tile`` with its first pixel at ``corner`` (x, y): modulo the side on a
    periodic tile, else clipped at the edges."""
    n, b = tile.shape[0], box.shape[0]
    x0, y0 = int(corner[0]), int(corner[1])
    if periodic:
        rows, cols = (y0 + np.arange(b)) % n, (x0 + np.arange(b)) % n
        np.add.at(tile, (rows[:, None], cols[None, :]), box)
        return
    ty, tx = slice(max(y0, 0), min(y0 + b, n)), slice(max(x0, 0), min(x0 + b, n))
    if ty.start < ty.stop and tx.start < tx.stop:
        tile[ty, tx] += box[ty.start - y0:ty.stop - y0, tx.start - x0:tx.stop - x0]


def cut(tile: np.ndarray, corner, size: int, periodic: bool) -> np.ndarray:
    """The ``size``-pixel stamp of ``tile`` ([..., N, N]) whose first pixel is ``corner`` (x, y),
    wrapping around a periodic tile."""
    n = tile.shape[-1]
    x0, y0 = int(corner[0]), int(corner[1])
    if periodic:
        rows, cols = (y0 + np.arange(size)) % n, (x0 + np.arange(size)) % n
        return tile[..., rows[:, None], cols[None, :]]
    if not (0 <= x0 and 0 <= y0 and x0 + size <= n and y0 + size <= n):
        raise ValueError(f"stamp at {(x0, y0)} of {size} pixels is not inside the {n}-pixel tile")
    return tile[..., y0:y0 + size, x0:x0 + size]


@dataclass
class SceneImages:
    """One scene in one survey: ``own`` [m, N, N] each galaxy's noiseless electrons on the tile;
    ``noisy`` [N, N] the tile's electrons with noise, sky subtracted (None when drawn without);
    ``corners`` [m, 2] and ``offsets`` [m, 2] of each galaxy's stamp (:func:`stamp_corner`)."""

    own: np.ndarray
    noisy: np.ndarray | None
    corners: np.ndarray
    offsets: np.ndarray


def draw_scene(galaxies, positions, survey, psf, tile_pixels: int, periodic: bool,
               rng: galsim.BaseDeviate | None = None) -> SceneImages:
    """Draw one scene's tile in ``survey`` (module docstring): ``galaxies`` (GalSim profiles,
    flux in electrons, unconvolved) at ``positions`` ([m, 2] arcsec from the tile centre),
    convolved with ``psf``; with ``rng``, the noise too (``survey.draw_method``)."""
    n, h, side = survey.stamp_size, survey.pixel_scale, int(tile_pixels)
    box = 2 * n
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    own = np.zeros((len(galaxies), side, side))
    shot = np.zeros((side, side)) if rng is not None and survey.draw_method == "phot" else None
    for j, gal in enumerate(galaxies):
        obj = galsim.Convolve(gal, psf)
        corner, offset = stamp_corner(positions[j], h, side, box)
        _add(own[j], draw_source(obj, box, h, "auto", offset=offset / h).array, corner, periodic)
        if shot is not None:
            _add(shot, draw_source(obj, box, h, "phot", rng, offset / h).array, corner, periodic)
    noisy = None
    if rng is not None:
        drawn = shot if shot is not None else own.sum(axis=0)
        noisy = add_noise(galsim.Image(np.ascontiguousarray(drawn), scale=h), rng, survey.sky_electrons,
                          survey.draw_method)
    corners, offsets = stamp_corner(positions, h, side, n)
    return SceneImages(own, noisy, corners, offsets)


def blending(own: np.ndarray, corners: np.ndarray, size: int, threshold: float, periodic: bool):
    """Per galaxy of one scene: (blendedness, n_on_stamp, n_off_stamp) (module docstring) from
    each galaxy's noiseless image on the tile (``own`` [m, N, N]), its stamp's corner and size,
    and the footprint ``threshold`` (same unit as ``own``)."""
    m = len(own)
    flux = np.clip(own, 0.0, None)
    above = own > threshold
    area = above.reshape(m, -1).sum(axis=1)
    blend = np.full(m, np.nan)
    on = np.zeros(m, dtype=np.int32)
    off = np.zeros(m, dtype=np.int32)
    for i in range(m):
        footprint = cut(above[i], corners[i], size, periodic)
        others = np.delete(np.arange(m), i)
        if footprint.any():
            mine = cut(flux[i], corners[i], size, periodic)[footprint].sum()
            theirs = cut(flux[others].sum(axis=0), corners[i], size, periodic)[footprint].sum()
            blend[i] = theirs / (mine + theirs)
        inside = cut(above[others], corners[i], size, periodic).reshape(len(others), -1).sum(axis=1)
        on[i] = np.count_nonzero(inside)
        off[i] = np.count_nonzero((inside > 0) & (inside < area[others]))
    return blend, on, off


def scene_truth(config, seed: int, pop: dict) -> dict:
    """``pop`` (the population and PSF truth of ``simulate``) laid out in scenes: every member
    takes its primary's ``g_true`` (``e_lensed`` recomputed by ``lens``), ``psf_fwhm_S`` and
    ``psf_e_S``; added per galaxy: ``scene``, ``scene_role``, ``position``,
    ``neighbour_distance`` and ``stamp_offset_S`` (``SCENE_TRUTH_ATTRS``)."""
    tile = scene_tile(config)
    n = len(pop["mag"])
    m = n_per_scene(config)
    galaxy = np.arange(n, dtype=np.int64)
    primary = (galaxy // m) * m
    position = np.zeros((n, 2))
    distance = np.empty(n)
    for first in range(0, n, m):
        rng = galaxy_rng(seed, first, "scene")
        if config.scene == "pairs":
            separation = rng.uniform(*config.pair_separation)  # lo exactly when lo == hi
            angle = rng.uniform(0.0, 2.0 * math.pi)
            position[first + 1] = separation * math.cos(angle), separation * math.sin(angle)
        else:
            position[first:first + m] = rng.uniform(-tile.side / 2, tile.side / 2, size=(m, 2))
        distance[first:first + m] = neighbour_distance(position[first:first + m],
                                                       tile.side if tile.periodic else None)
    out = dict(pop)
    out["g_true"] = pop["g_true"][primary]
    out["e_lensed"] = lens(pop["e_true"], out["g_true"])
    for name in SURVEY_NAMES:
        for q in ("psf_fwhm", "psf_e"):
            out[f"{q}_{name}"] = pop[f"{q}_{name}"][primary]
        survey = config.survey(name)
        out[f"stamp_offset_{name}"] = stamp_corner(position, survey.pixel_scale, tile.pixels[name],
                                                   survey.stamp_size)[1]
    out.update(scene=galaxy // m, scene_role=galaxy % m, position=position, neighbour_distance=distance)
    return out


def scene_arrays(truth: dict, index: np.ndarray, seed: int, config) -> dict:
    """The stamps, weights (float32, the common unit, as ``stamps._simulate_arrays``) and blend
    variables (``SCENE_BLEND_ATTRS``) of a block of whole scenes: ``truth`` holds the block's
    mag, size, sersic_n, e_true, e_lensed, position and psf_fwhm_S; ``index`` its galaxies."""
    tile = scene_tile(config)
    m = n_per_scene(config)
    e_abs = np.hypot(truth["e_true"][:, 0], truth["e_true"][:, 1])
    out = {}
    for name in SURVEY_NAMES:
        survey = config.survey(name)
        n, side, epfu, sky = survey.stamp_size, tile.pixels[name], survey.electrons_per_flux_unit, survey.sky_electrons
        images = np.empty((len(index), n, n), dtype=np.float32)
        weights = np.empty((len(index), n, n), dtype=np.float32)
        blend = {q: np.empty(len(index), dtype=SCENE_BLEND_DTYPES[f"{q}_{name}"])
                 for q in ("blendedness", "n_on_stamp", "n_off_stamp")}
        for first in range(0, len(index), m):
            members = range(first, first + m)
            gals = [galaxy_profile(truth["size"][k], truth["sersic_n"][k], e_abs[k], truth["e_lensed"][k],
                                   survey.electrons(truth["mag"][k]), config.size_convention) for k in members]
            rng = galsim.BaseDeviate(galaxy_seed(seed, int(index[first]), f"scene-noise:{name}"))
            psf = galsim_psf(survey, float(truth[f"psf_fwhm_{name}"][first]))
            drawn = draw_scene(gals, truth["position"][first:first + m], survey, psf, side, tile.periodic, rng)
            total = drawn.own.sum(axis=0)
            for j, k in enumerate(members):
                images[k] = cut(drawn.noisy, drawn.corners[j], n, tile.periodic) / epfu
                source = np.clip(cut(total, drawn.corners[j], n, tile.periodic), 0.0, None)
                weights[k] = epfu**2 / (sky + (source if config.weight_includes_source else 0.0))
            found = blending(drawn.own, drawn.corners, n, FOOTPRINT_SIGMA * math.sqrt(sky), tile.periodic)
            for q, values in zip(("blendedness", "n_on_stamp", "n_off_stamp"), found):
                blend[q][first:first + m] = values
        out[f"image_{name}"] = images
        out[f"weight_{name}"] = weights
        out.update({f"{q}_{name}": v for q, v in blend.items()})
    return out
