"""Detection and grouping of galaxies in blended scenes (docs/decisions.md#detection).

Pure functions on numpy arrays: a stamp is an image (surface brightness, F0 / arcsec^2, sky
subtracted) with its inverse-variance weight map (F0^-2 arcsec^4) and its pixel scale (arcsec).
Positions are in arcsec from the stamp centre, x along the columns and y along the rows, the
convention of ``shapecube.schema.pixel_centres``: pixel (row, column) of an ny x nx stamp has
its centre at x = (column - (nx-1)/2) h, y = (row - (ny-1)/2) h.

* :func:`detect`: one survey's stamp through ``sep`` (SExtractor as a library; Barbary 2016,
  JOSS 1, 58; Bertin & Arnouts 1996, A&AS 117, 393): a matched filter of the PSF's size, a
  threshold in units of the filtered image's own noise, SExtractor's multi-threshold deblending,
  Kron fluxes. No background is subtracted (the stamps are sky-subtracted).
* :func:`joint_detections`: the union of the two surveys' catalogues on the finer grid, as the
  multi-band detection merging of the HSC/LSST pipeline (Bosch et al. 2018, PASJ 70, S5): the
  sharper survey's detections, and the other's where the sharper one has none.
* :func:`forced`: the same result type from the true positions (no detection), so detection
  effects and fitting effects can be measured apart.
* :func:`match_to_truth`: every true galaxy gets exactly one outcome (matched, unrecognised
  blend, undetected) and every detection one (matched, blend, spurious).
* :func:`fof_groups` and :func:`stamp_group`: friends-of-friends groups, and the group to fit
  around a stamp's centre, flagged (never dropped) when it is larger than :data:`K_MAX`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shapecube.errors import ConfigError
from shapecube.fit.multi import K_MAX  # the multi-object fitter's limit: larger groups are flagged GROUP_TOO_LARGE
from shapecube.sim.survey import FWHM_TO_SIGMA, LSST

__all__ = ["K_MAX", "THRESHOLD", "MINAREA", "KERNEL_FWHM", "KERNEL_MIN_FWHM_PX", "LINKING_LENGTH", "MATCH_RADIUS",
           "MATCHED", "BLENDED", "UNDETECTED", "DET_MATCHED", "DET_BLEND", "DET_SPURIOUS",
           "TRUTH_OUTCOMES", "DETECTION_OUTCOMES", "GROUP_TOO_LARGE", "GROUP_CENTRE_UNDETECTED",
           "GROUP_EMPTY", "GROUP_TRUNCATED", "GROUP_CENTRE_BLENDED", "GROUP_DETECTION_FAILED", "GROUP_FLAG_NAMES",
           "Detections", "Match", "StampGroup", "detect", "joint_detections", "forced",
           "match_to_truth", "fof_groups", "stamp_group", "detect_scene", "decode_group_flags", "gaussian_kernel"]

#: the detection threshold, in units of the matched-filtered image's own noise (a 5 sigma peak,
#: as the HSC/LSST pipelines detect on the PSF-convolved image; Bosch et al. 2018)
THRESHOLD = 5.0
#: minimum number of connected pixels above the threshold (SExtractor's DETECT_MINAREA default)
MINAREA = 5
#: the matched filter's FWHM unless given: KERNEL_FWHM arcsec, at least KERNEL_MIN_FWHM_PX pixels.
#: 2 pixels is SExtractor's default kernel (``default.conv``, 3 x 3); 0.3" is the FWHM of the
#: faint galaxy of the Euclid VIS depth definition (``shapecube.sim.survey``). LSST gets 0.4":
#: it deblends pairs closer than a PSF-sized 0.7" kernel, complete to AB 26.5 all the same;
#: Euclid gets 0.3": complete at the catalogue's limit, which 2 pixels is not
#: (docs/decisions.md#detection)
KERNEL_FWHM = 0.3
KERNEL_MIN_FWHM_PX = 2.0
#: a friends-of-friends linking length (arcsec) for :func:`fof_groups`: twice the LSST PSF FWHM.
#: Not the stamp groups' default: a galaxy's light reaches further than its PSF's, and every
#: object on a stamp is fitted with it (:func:`stamp_group`, docs/decisions.md#detection)
LINKING_LENGTH = 2.0 * LSST.psf_fwhm
#: the radius (arcsec) within which a detection and a true position not settled by the segments
#: are matched, and within which the object nearest a stamp's centre is its own galaxy: half the
#: LSST PSF FWHM
MATCH_RADIUS = 0.5 * LSST.psf_fwhm

#: outcomes of a true galaxy (``Match.truth_outcome``)
MATCHED, BLENDED, UNDETECTED = 0, 1, 2
TRUTH_OUTCOMES = ("matched", "unrecognised_blend", "undetected")
#: outcomes of a detection (``Match.detection_outcome``)
DET_MATCHED, DET_BLEND, DET_SPURIOUS = 0, 1, 2
DETECTION_OUTCOMES = ("matched", "blend", "spurious")

# --- group flags (bits of StampGroup.flags) ----------------------------------------------------
GROUP_TOO_LARGE = 1 << 0  #: more than K_MAX members: kept whole, flagged
GROUP_CENTRE_UNDETECTED = 1 << 1  #: no object within MATCH_RADIUS of the stamp centre
GROUP_EMPTY = 1 << 2  #: no object at all in the stamp: the group is empty
GROUP_TRUNCATED = 1 << 3  #: a member's segment touches the stamp's edge (sep's OBJ_TRUNC)
GROUP_CENTRE_BLENDED = 1 << 4  #: the truth nearest the centre is an unrecognised blend (truth given)
GROUP_DETECTION_FAILED = 1 << 5  #: the detection of the stamps raised (``fit.blends``): no group, the row flagged
GROUP_FLAG_NAMES = {GROUP_TOO_LARGE: "TOO_LARGE", GROUP_CENTRE_UNDETECTED: "CENTRE_UNDETECTED",
                    GROUP_EMPTY: "EMPTY", GROUP_TRUNCATED: "TRUNCATED", GROUP_CENTRE_BLENDED: "CENTRE_BLENDED",
                    GROUP_DETECTION_FAILED: "DETECTION_FAILED"}

_SEP_OBJ_TRUNC = 2  # sep / SExtractor extraction flag: the object touches the image boundary
_KRON_K, _KRON_MIN_RADIUS_PX = 2.5, 3.5  # SExtractor's PHOT_AUTOPARAMS defaults
_FIELDS = ("x", "y", "flux", "flux_err", "x2", "y2", "xy", "a", "b", "theta", "snr", "sep_flags")


@dataclass(frozen=True)
class Detections:
    """The objects found in (or forced onto) one stamp, n of them.

    x, y: positions (arcsec from the stamp centre; x along the columns, y along the rows);
    flux, flux_err: Kron ("AUTO") flux and its error (F0; NaN where not measured: forced
    positions); x2, y2, xy: sep's isophotal second moments (arcsec^2); a, b, theta: the ellipse
    of those moments (arcsec, arcsec, radians counter-clockwise from +x); snr: the peak of the
    matched-filtered S/N image; sep_flags: sep's extraction flags; segmentation: int32 [ny, nx],
    0 for the background and i + 1 for the pixels of object i (None for forced positions);
    pixel_scale: of the segmentation map (arcsec); source: "lsst", "euclid", "joint", "forced" or
    the caller's label; origin: for joint detections, the survey each object came from.
    """

    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    flux_err: np.ndarray
    x2: np.ndarray
    y2: np.ndarray
    xy: np.ndarray
    a: np.ndarray
    b: np.ndarray
    theta: np.ndarray
    snr: np.ndarray
    sep_flags: np.ndarray
    segmentation: np.ndarray | None
    pixel_scale: float | None
    source: str
    origin: tuple = ()

    def __len__(self) -> int:
        return len(self.x)

    @property
    def positions(self) -> np.ndarray:
        """(n, 2) positions (x, y), arcsec."""
        return np.column_stack([self.x, self.y])


# --- input checks -----------------------------------------------------------------------------

def _check_stamp(image, weight, pixel_scale, what="detect"):
    """(image, weight) as C-contiguous float64, refusing what cannot be a stamp."""
    image = np.asarray(image, dtype=np.float64)
    weight = np.asarray(weight, dtype=np.float64)
    if image.ndim != 2:
        raise ConfigError(f"{what}: image must be a 2-D array [y, x], got shape {image.shape}")
    if weight.shape != image.shape:
        raise ConfigError(f"{what}: weight shape {weight.shape} differs from image shape {image.shape}")
    if not (isinstance(pixel_scale, (int, float, np.floating, np.integer)) and math.isfinite(pixel_scale)
            and pixel_scale > 0):
        raise ConfigError(f"{what}: pixel_scale must be a positive number (arcsec), got {pixel_scale!r}")
    if not np.all(np.isfinite(weight)):
        raise ConfigError(f"{what}: weight has non-finite values")
    if np.any(weight < 0):
        raise ConfigError(f"{what}: weight has negative values (an inverse variance is >= 0)")
    if not np.any(weight > 0):
        raise ConfigError(f"{what}: weight is zero everywhere")
    if not np.all(np.isfinite(image[weight > 0])):
        raise ConfigError(f"{what}: image has non-finite values where the weight is positive")
    return np.ascontiguousarray(image), np.ascontiguousarray(weight)


def _check_positions(positions, what):
    pos = np.asarray(positions, dtype=np.float64)
    if pos.size == 0:
        return pos.reshape(0, 2)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ConfigError(f"{what}: positions must be an (n, 2) array of (x, y) in arcsec, got shape {pos.shape}")
    if not np.all(np.isfinite(pos)):
        raise ConfigError(f"{what}: positions have non-finite values")
    return pos


def _positive(value, name, what):
    if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{what}: {name} must be a positive number, got {value!r}")
    return float(value)


# --- one survey -------------------------------------------------------------------------------

def gaussian_kernel(fwhm_px) -> np.ndarray:
    """A Gaussian of FWHM ``fwhm_px`` pixels sampled at the pixel centres out to 3 sigma (odd
    side, at least 3), normalised to unit sum: the matched filter of :func:`detect`."""
    sigma = fwhm_px * FWHM_TO_SIGMA
    half = max(1, int(math.ceil(3.0 * sigma)))
    yy, xx = np.mgrid[-half:half + 1, -half:half + 1]
    k = np.exp(-0.5 * (xx * xx + yy * yy) / sigma**2)
    return k / k.sum()


def _to_arcsec(col, row, shape, h):
    ny, nx = shape
    return (np.asarray(col, dtype=np.float64) - 0.5 * (nx - 1)) * h, (np.asarray(row, dtype=np.float64) - 0.5 * (ny - 1)) * h


def _to_pixel(x, y, shape, h):
    """Nearest pixel (row, column) of arcsec positions; -1 outside the stamp."""
    ny, nx = shape
    col = np.floor(np.asarray(x) / h + 0.5 * (nx - 1) + 0.5).astype(np.int64)
    row = np.floor(np.asarray(y) / h + 0.5 * (ny - 1) + 0.5).astype(np.int64)
    inside = (col >= 0) & (col < nx) & (row >= 0) & (row < ny)
    return np.where(inside, row, -1), np.where(inside, col, -1)


def _matched_snr(data, weight, kernel, rows, cols) -> np.ndarray:
    """The matched filter's S/N, sum k d w / sqrt(sum k^2 w) (what sep thresholds), at the
    pixels (rows, cols): the filtered peak's S/N of each object."""
    half = kernel.shape[0] // 2
    pad_d = np.pad(data * weight, half)
    pad_w = np.pad(weight, half)
    out = np.empty(len(rows))
    for i, (r, c) in enumerate(zip(rows, cols)):
        win = (slice(r, r + 2 * half + 1), slice(c, c + 2 * half + 1))
        out[i] = np.sum(kernel * pad_d[win]) / math.sqrt(max(np.sum(kernel * kernel * pad_w[win]), 1e-300))
    return out


def detect(image, weight, pixel_scale, *, threshold=THRESHOLD, minarea=MINAREA,
           deblend_nthresh=32, deblend_cont=0.005, kernel_fwhm=None, clean=False, source="image") -> Detections:
    """Detect the objects of one stamp with ``sep``.

    image [ny, nx] (F0 / arcsec^2, sky subtracted), weight (inverse variance, same shape; 0 marks
    a masked pixel), pixel_scale (arcsec). The matched filter is a Gaussian of ``kernel_fwhm``
    arcsec (default: KERNEL_FWHM, at least KERNEL_MIN_FWHM_PX pixels); a pixel is detected when
    the filtered S/N, sum k d / sigma^2 / sqrt(sum k^2 / sigma^2), exceeds ``threshold`` (sep's
    "matched" filter with err = weight^-1/2). minarea, deblend_nthresh, deblend_cont, clean:
    SExtractor's DETECT_MINAREA, DEBLEND_NTHRESH, DEBLEND_MINCONT, CLEAN (its defaults 5, 32,
    0.005, but CLEAN off: it removed real neighbours at S/N ~ 35 beside brighter galaxies, and
    their pixels from the segmentation). Fluxes: SExtractor's FLUX_AUTO, the sum in the ellipse
    of 2.5 Kron radii (at least 3.5 pixels), the other objects' segments masked.
    """
    import sep

    image, weight = _check_stamp(image, weight, pixel_scale)
    h = float(pixel_scale)
    _positive(threshold, "threshold", "detect")
    if not (isinstance(minarea, (int, np.integer)) and minarea >= 1):
        raise ConfigError(f"detect: minarea must be an integer >= 1, got {minarea!r}")
    fwhm_px = (max(KERNEL_FWHM / h, KERNEL_MIN_FWHM_PX) if kernel_fwhm is None
               else _positive(kernel_fwhm, "kernel_fwhm", "detect") / h)
    kernel = gaussian_kernel(fwhm_px)
    mask = weight <= 0
    err = np.where(mask, 1.0, 1.0 / np.sqrt(np.where(mask, 1.0, weight)))
    data = np.where(mask, 0.0, image)
    # sep's pixel stack (default 300 000) is allocated per call: a stack of the stamp's scale makes a
    # 32 x 32 stamp ~3.5x faster (0.50 against 1.78 ms). sep needs more than one slot per pixel: a
    # galaxy above the threshold on every pixel of a 32 x 32 stamp overflows 1,025 slots (it
    # stopped a 16,384-galaxy run) and fits in 1,100; 16 slots per pixel cost the same (0.50 ms;
    # 64 x 64: 1.03 against 0.85 ms at 2 per pixel). A failure beyond that flags the row
    # (``fit.blends``), never stops a run.
    pixstack = sep.get_extract_pixstack()
    sep.set_extract_pixstack(16 * int(image.size))
    try:
        objs, seg = sep.extract(data, float(threshold), err=err, mask=mask if mask.any() else None, minarea=int(minarea),
                                filter_kernel=kernel, filter_type="matched",
                                deblend_nthresh=int(deblend_nthresh), deblend_cont=float(deblend_cont),
                                clean=bool(clean), segmentation_map=True)
    finally:
        sep.set_extract_pixstack(pixstack)
    n = len(objs)
    seg = np.ascontiguousarray(seg, dtype=np.int32)
    flux = np.full(n, np.nan)
    flux_err = np.full(n, np.nan)
    if n:
        ids = np.arange(1, n + 1, dtype=np.int32)
        masked = mask if mask.any() else None
        a, b, theta = objs["a"], objs["b"], np.clip(objs["theta"], -math.pi / 2, math.pi / 2)
        kron, _ = sep.kron_radius(data, objs["x"], objs["y"], a, b, theta, 6.0, mask=masked, seg_id=ids, segmap=seg)
        kron = np.where(np.isfinite(kron) & (kron > 0), kron, 0.0)
        r_ell = _KRON_K * kron
        ellipse = r_ell * np.sqrt(a * b) >= _KRON_MIN_RADIUS_PX
        f, fe, _ = sep.sum_ellipse(data, objs["x"], objs["y"], a, b, theta, np.where(ellipse, r_ell, 1.0), err=err,
                                   mask=masked, seg_id=ids, segmap=seg, subpix=5)
        fc, fce, _ = sep.sum_circle(data, objs["x"], objs["y"], _KRON_MIN_RADIUS_PX, err=err, mask=masked,
                                    seg_id=ids, segmap=seg, subpix=5)
        flux = np.where(ellipse, f, fc) * h * h
        flux_err = np.where(ellipse, fe, fce) * h * h
    snr = _matched_snr(data, np.where(mask, 0.0, weight), kernel, objs["ycpeak"], objs["xcpeak"])
    x, y = _to_arcsec(objs["x"], objs["y"], image.shape, h)
    return Detections(
        x=x, y=y, flux=flux, flux_err=flux_err,
        x2=objs["x2"] * h * h, y2=objs["y2"] * h * h, xy=objs["xy"] * h * h,
        a=objs["a"] * h, b=objs["b"] * h, theta=np.asarray(objs["theta"], dtype=np.float64),
        snr=snr, sep_flags=np.asarray(objs["flag"], dtype=np.int64),
        segmentation=seg, pixel_scale=h, source=source,
    )


# --- both surveys -----------------------------------------------------------------------------

def _columns(d: Detections, index) -> dict:
    return {f: np.asarray(getattr(d, f))[index] for f in _FIELDS}


def joint_detections(first: Detections, second: Detections, merge_radius=MATCH_RADIUS) -> Detections:
    """The joint catalogue of two surveys' detections of the same co-centred stamp (any order).

    On the finer grid (Euclid's 0.1" for LSST + Euclid): every detection of the finer survey,
    and every detection of the coarser survey that has no finer detection in its segment or
    within ``merge_radius`` (arcsec); a coarse detection with such "absorbers" is represented by
    them (the sharper image separated what it may have merged). The joint segmentation is the
    finer one, with the coarse segments upsampled by pixel replication (an integer ratio of
    pixel scales over the same side, so every fine pixel lies inside one coarse pixel and the
    replication is exact) filling the pixels the fine segments leave empty: a kept coarse
    detection's under its own label, an absorbed one's given to its nearest absorber. Fluxes,
    moments and flags are those of the survey each object comes from (``origin``); both surveys'
    fluxes are in F0. The union, unlike a chi^2 detection image (Szalay, Connolly & Szokoly
    1999, AJ 117, 68), keeps whatever either survey finds (docs/decisions.md#detection).
    """
    for d in (first, second):
        if d.segmentation is None or d.pixel_scale is None:
            raise ConfigError(f"joint_detections: {d.source!r} has no segmentation map (forced positions cannot be joined)")
    fine, coarse = sorted((first, second), key=lambda d: d.pixel_scale)
    ratio = coarse.pixel_scale / fine.pixel_scale
    r = int(round(ratio))
    if abs(ratio - r) > 1e-9 or tuple(s * r for s in coarse.segmentation.shape) != fine.segmentation.shape:
        raise ConfigError(f"joint_detections: the stamps must be co-centred with the same side and an integer ratio of "
                          f"pixel scales, got {coarse.segmentation.shape} x {coarse.pixel_scale} and "
                          f"{fine.segmentation.shape} x {fine.pixel_scale}")
    merge_radius = _positive(merge_radius, "merge_radius", "joint_detections")
    up = np.repeat(np.repeat(coarse.segmentation, r, axis=0), r, axis=1)
    row, col = _to_pixel(fine.x, fine.y, coarse.segmentation.shape, coarse.pixel_scale)
    fine_in = np.where(row >= 0, coarse.segmentation[np.maximum(row, 0), np.maximum(col, 0)], 0)
    seg = fine.segmentation.copy()
    free = seg == 0
    ny, nx = seg.shape
    gx, gy = _to_arcsec(*np.meshgrid(np.arange(nx), np.arange(ny)), seg.shape, fine.pixel_scale)
    kept = []
    for c in range(len(coarse)):
        near = np.hypot(fine.x - coarse.x[c], fine.y - coarse.y[c]) <= merge_radius
        absorbers = np.flatnonzero((fine_in == c + 1) | near)
        pixels = free & (up == c + 1)
        if absorbers.size == 0:
            kept.append(c)
            seg[pixels] = len(fine) + len(kept)
        elif pixels.any():
            dist = np.hypot(gx[pixels][:, None] - fine.x[absorbers], gy[pixels][:, None] - fine.y[absorbers])
            seg[pixels] = absorbers[np.argmin(dist, axis=1)] + 1
    cols_f, cols_c = _columns(fine, slice(None)), _columns(coarse, np.asarray(kept, dtype=np.int64))
    cols = {f: np.concatenate([cols_f[f], cols_c[f]]) for f in _FIELDS}
    origin = (fine.source,) * len(fine) + (coarse.source,) * len(kept)
    return Detections(**cols, segmentation=seg, pixel_scale=fine.pixel_scale, source="joint", origin=origin)


def forced(true_positions, *, source="forced") -> Detections:
    """The true positions as a :class:`Detections` (no detection, no segmentation): every other
    column NaN (``sep_flags`` 0), so that downstream code takes either."""
    pos = _check_positions(true_positions, "forced")
    n = len(pos)
    nan = np.full(n, np.nan)
    cols = {f: nan.copy() for f in _FIELDS}
    cols.update(x=pos[:, 0].copy(), y=pos[:, 1].copy(), sep_flags=np.zeros(n, dtype=np.int64))
    return Detections(**cols, segmentation=None, pixel_scale=None, source=source)


# --- matching to the truth --------------------------------------------------------------------

@dataclass(frozen=True)
class Match:
    """What happened to each true galaxy and each detection of one stamp.

    truth_outcome [n_truth]: MATCHED, BLENDED (an unrecognised blend) or UNDETECTED
    (``TRUTH_OUTCOMES``); truth_detection: the detection it belongs to (-1: undetected);
    truth_distance: arcsec to that detection (NaN: undetected). detection_outcome [n_det]:
    DET_MATCHED, DET_BLEND (its segment holds two or more true centres) or DET_SPURIOUS;
    detection_truth: the matched truth, or for a blend its nearest truth (-1: spurious);
    detection_n_truths: how many true galaxies the detection holds.
    """

    truth_outcome: np.ndarray
    truth_detection: np.ndarray
    truth_distance: np.ndarray
    detection_outcome: np.ndarray
    detection_truth: np.ndarray
    detection_n_truths: np.ndarray

    def blend_groups(self) -> dict:
        """{detection index: the truths it merged (sorted)} for every blend."""
        return {int(d): np.flatnonzero(self.truth_detection == d)
                for d in np.flatnonzero(self.detection_outcome == DET_BLEND)}

    def counts(self) -> dict:
        """Numbers of truths matched, in unrecognised blends, undetected; of blends (detections
        merging >= 2 truths) and spurious detections."""
        t, d = self.truth_outcome, self.detection_outcome
        return {"n_truth": len(t), "matched": int(np.sum(t == MATCHED)), "blended": int(np.sum(t == BLENDED)),
                "undetected": int(np.sum(t == UNDETECTED)), "n_detections": len(d),
                "blends": int(np.sum(d == DET_BLEND)), "spurious": int(np.sum(d == DET_SPURIOUS))}


def match_to_truth(detections: Detections, true_positions, match_radius=MATCH_RADIUS) -> Match:
    """Each true galaxy's and each detection's outcome (docs/decisions.md#detection).

    true_positions: (n, 2) arcsec from the stamp centre. First the segments: a detection whose
    segment holds exactly one true centre is matched to it; one that holds two or more has merged
    them: each of those truths is an unrecognised blend of that detection. Then the rest: true
    centres in no segment (or outside the stamp, or all of them for forced positions) and
    detections whose segment holds none are paired, closest first, within ``match_radius``
    (arcsec). What is left: undetected truths, spurious detections.
    """
    truths = _check_positions(true_positions, "match_to_truth")
    match_radius = _positive(match_radius, "match_radius", "match_to_truth")
    nt, nd = len(truths), len(detections)
    label = np.zeros(nt, dtype=np.int64)
    seg = detections.segmentation
    if seg is not None and nt:
        row, col = _to_pixel(truths[:, 0], truths[:, 1], seg.shape, detections.pixel_scale)
        label = np.where(row >= 0, seg[np.maximum(row, 0), np.maximum(col, 0)], 0).astype(np.int64)
    dist = np.hypot(truths[:, None, 0] - detections.x[None, :], truths[:, None, 1] - detections.y[None, :])
    t_out = np.full(nt, UNDETECTED, dtype=np.int8)
    t_det = np.full(nt, -1, dtype=np.int64)
    d_out = np.full(nd, DET_SPURIOUS, dtype=np.int8)
    d_truth = np.full(nd, -1, dtype=np.int64)
    n_in = np.bincount(label, minlength=nd + 1)[1:nd + 1]
    for d in np.flatnonzero(n_in):
        held = np.flatnonzero(label == d + 1)
        t_det[held] = d
        t_out[held] = MATCHED if held.size == 1 else BLENDED
        d_out[d] = DET_MATCHED if held.size == 1 else DET_BLEND
        d_truth[d] = held[np.argmin(dist[held, d])]
    free_t, free_d = np.flatnonzero(label == 0), np.flatnonzero(n_in == 0)
    if free_t.size and free_d.size:
        sub = dist[np.ix_(free_t, free_d)]
        order = np.argsort(sub, axis=None, kind="stable")
        used_t, used_d = set(), set()
        for k in order:
            i, j = divmod(int(k), free_d.size)
            if sub[i, j] > match_radius:
                break
            if i in used_t or j in used_d:
                continue
            used_t.add(i)
            used_d.add(j)
            t_out[free_t[i]], t_det[free_t[i]] = MATCHED, free_d[j]
            d_out[free_d[j]], d_truth[free_d[j]] = DET_MATCHED, free_t[i]
    n_truths = np.bincount(t_det[t_det >= 0], minlength=nd)[:nd]
    t_dist = np.where(t_det >= 0, dist[np.arange(nt), np.maximum(t_det, 0)] if nd else np.nan, np.nan)
    return Match(t_out, t_det, t_dist, d_out, d_truth, n_truths.astype(np.int64))


# --- groups -----------------------------------------------------------------------------------

def fof_groups(positions, linking_length=LINKING_LENGTH) -> np.ndarray:
    """Friends-of-friends group labels [n] (0, 1, ... in the order of each group's first member):
    two objects closer than ``linking_length`` (arcsec) are friends, and a group is a connected
    set of friends (Huchra & Geller 1982, ApJ 257, 423)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pos = _check_positions(positions, "fof_groups")
    linking_length = _positive(linking_length, "linking_length", "fof_groups")
    n = len(pos)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    pairs = cKDTree(pos).query_pairs(linking_length, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inverse.ravel()]


@dataclass(frozen=True)
class StampGroup:
    """The group to fit around a stamp's centre: ``index`` into the detections (the object
    nearest the centre first, then by distance from it), its positions ``x``, ``y`` (arcsec) and
    fluxes (F0, NaN for forced positions), ``flags`` (GROUP_* bits), and the ``match`` to the
    truth when true positions were given (else None)."""

    index: np.ndarray
    x: np.ndarray
    y: np.ndarray
    flux: np.ndarray
    flags: int
    match: Match | None = None


def stamp_group(detections: Detections, *, linking_length=None, centre_radius=MATCH_RADIUS,
                true_positions=None, k_max=K_MAX) -> StampGroup:
    """The group to fit around a stamp's centre: every object of ``detections`` (the objects on
    the stamp: its detections, or the forced positions on it), the one nearest the centre first,
    the others by distance from the centre. ``linking_length`` (arcsec): only the
    friends-of-friends group (:func:`fof_groups`) holding the nearest object instead (an option;
    a neighbour beyond it still puts its light on the stamp: docs/decisions.md#detection).
    Flagged GROUP_TOO_LARGE beyond ``k_max`` members (kept whole: never dropped),
    GROUP_CENTRE_UNDETECTED when that object is farther than ``centre_radius`` (arcsec),
    GROUP_EMPTY when there is none, GROUP_TRUNCATED when a member touches the stamp edge and,
    with ``true_positions``, GROUP_CENTRE_BLENDED when the truth nearest the centre is an
    unrecognised blend (:func:`match_to_truth`)."""
    match = None if true_positions is None else match_to_truth(detections, true_positions)
    flags = 0
    if match is not None and len(match.truth_outcome):
        truths = _check_positions(true_positions, "stamp_group")
        if match.truth_outcome[np.argmin(np.hypot(truths[:, 0], truths[:, 1]))] == BLENDED:
            flags |= GROUP_CENTRE_BLENDED
    if len(detections) == 0:
        empty = np.zeros(0)
        return StampGroup(np.zeros(0, dtype=np.int64), empty, empty, empty,
                          flags | GROUP_EMPTY | GROUP_CENTRE_UNDETECTED, match)
    r = np.hypot(detections.x, detections.y)
    if linking_length is None:
        members = np.arange(len(detections))
    else:
        labels = fof_groups(detections.positions, linking_length)
        members = np.flatnonzero(labels == labels[np.argmin(r)])
    members = members[np.argsort(r[members], kind="stable")]
    if r[members[0]] > centre_radius:
        flags |= GROUP_CENTRE_UNDETECTED
    if members.size > k_max:
        flags |= GROUP_TOO_LARGE
    if np.any(np.asarray(detections.sep_flags)[members] & _SEP_OBJ_TRUNC):
        flags |= GROUP_TRUNCATED
    return StampGroup(members, detections.x[members], detections.y[members], detections.flux[members], flags, match)


def decode_group_flags(flags: int) -> list:
    """The names of the GROUP_* bits set in ``flags``."""
    return [name for bit, name in GROUP_FLAG_NAMES.items() if int(flags) & bit]


def detect_scene(lsst_image, lsst_weight, euclid_image, euclid_weight, *, lsst=None, euclid=None, **kwargs) -> dict:
    """One galaxy's pair of stamps detected in each survey and jointly: {"lsst": Detections,
    "euclid": Detections, "joint": Detections}. ``lsst``, ``euclid``: the ``Survey`` of each stamp
    (default: the built-in ones), for its pixel scale; ``kwargs`` go to :func:`detect`.
    The group to fit is then ``stamp_group(out["joint"])`` (or of ``forced(true_positions)``)."""
    from shapecube.sim.survey import EUCLID

    out = {}
    for name, survey, image, weight in (("lsst", lsst or LSST, lsst_image, lsst_weight),
                                        ("euclid", euclid or EUCLID, euclid_image, euclid_weight)):
        out[name] = detect(image, weight, survey.pixel_scale, source=name, **kwargs)
    out["joint"] = joint_detections(out["lsst"], out["euclid"])
    return out
