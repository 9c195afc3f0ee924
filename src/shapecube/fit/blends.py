"""The fits of blended scenes' galaxies (docs/decisions.md#blend-fits): what each galaxy row of a
``pairs`` or ``field`` cube (``shapecube.sim.scenes``) gets from the group fit around it.

Every galaxy has its own pair of stamps (LSST, Euclid), cut from its scene's tile, the galaxy
within half a pixel of their centres at the known offsets ``stamp_offset_S``; its neighbours'
light is on them. Per galaxy row, in the sky frame with the galaxy's true position at the origin:

1. The objects on the stamps: with ``FitConfig.detection = "forced"`` the scene's true galaxies
   (their positions relative to this one, the minimum image on a field's periodic tile); with
   ``"sep"`` sep's detections on each stamp and the joint catalogue (``shapecube.fit.detect``),
   each matched to the truth: the row records its galaxy's outcome in the LSST, Euclid and joint
   catalogues (matched, unrecognised blend, undetected).
2. The group: every one of those objects whose position is on both stamps (``on_stamps``; a
   forced neighbour off them is left out, a detection is on them by construction), the galaxy's
   own first (``detect.stamp_group``), with its flags: every object whose light the fit sees
   near the centre is modelled with it (docs/decisions.md#detection says why not a
   friends-of-friends group).
3. ``FitConfig.deblend = "multi"``: the group fitted at once, K objects (``fit.multi.fit_group``:
   LSST, Euclid, joint-pixel, and catcomb per object); the row gets the object at the stamp
   centre. A galaxy that detection misses gets no fit (``FLAG_UNDETECTED``, NaN): it is still one
   row, with what happened to it. ``deblend = "none"``: the paper's single-object fit of the
   stamp, neighbours ignored (``fit.batch.fit_galaxies``), the baseline blending costs against.

A group of K objects is fitted once per member row (each member's own stamps), so each row's
fit is that of its own stamps; the cost is K times a once-per-group fit.
"""

from __future__ import annotations

import logging

import numpy as np

from shapecube.errors import ConfigError, CubeError
from shapecube.fit import detect
from shapecube.fit.batch import batch_results, psf_records, recorded_psfs
from shapecube.fit.config import FLAG_GROUP_FAILED, FLAG_UNDETECTED, FitConfig, wcs_jacobian
from shapecube.fit.multi import fit_group, group_arrays

__all__ = ["DETECTION_IMAGES", "on_stamps", "scene_members", "fit_scene_galaxies"]

log = logging.getLogger(__name__)

#: the catalogues each galaxy's detection outcome is recorded for (``detection_S`` variables)
DETECTION_IMAGES = ("lsst", "euclid", "joint")


def scene_members(scene: np.ndarray, position: np.ndarray, g: int, side: float | None,
                  per_scene: int | None = None) -> tuple:
    """The galaxies of galaxy ``g``'s scene within a block: (their rows, their positions relative
    to g's [m, 2] arcsec; g itself first, at 0). ``side``: the periodic tile's side (minimum
    image) or None. ``per_scene``: the galaxies a scene holds; a block that does not hold g's
    scene whole is refused (CubeError: chunks must never split a scene)."""
    rows = np.flatnonzero(scene == scene[g])
    if per_scene is not None and rows.size != per_scene:
        raise CubeError(f"galaxy row {g}'s scene {int(scene[g])} has {rows.size} of its {per_scene} galaxies in this "
                        f"block: the cube's chunks split a scene (its chunk must be a multiple of {per_scene})")
    rows = np.concatenate([[g], rows[rows != g]])
    rel = position[rows] - position[g]
    if side is not None:
        rel = rel - side * np.round(rel / side)
    return rows, rel


def on_stamps(rel: np.ndarray, offsets: dict, g: int, surveys: dict) -> np.ndarray:
    """Which of the positions ``rel`` ([m, 2] arcsec, relative to galaxy ``g``, itself first)
    lie on both of g's stamps: within half a stamp side of each stamp's centre, in x and in y
    (g's true position sits at ``offsets[S][g]`` from stamp S's centre). g itself always."""
    on = np.ones(len(rel), dtype=bool)
    for s, survey in surveys.items():
        half = 0.5 * survey.stamp_size * survey.pixel_scale
        on &= np.all(np.abs(rel + offsets[s][g]) <= half, axis=1)
    on[0] = True
    return on


def _results(n: int, with_detection: bool) -> dict:
    out = {"group_size": np.zeros(n, dtype=np.int32), "group_flags": np.zeros(n, dtype=np.int32)}
    if with_detection:
        for d in DETECTION_IMAGES:
            out[f"detection_{d}"] = np.full(n, -1, dtype=np.int8)
    return out


def fit_scene_galaxies(images: dict, weights: dict, e_start: np.ndarray, galaxy_index: np.ndarray, seed: int,
                       config: FitConfig, surveys: dict, offsets: dict, scene: np.ndarray, position: np.ndarray,
                       side: float | None, psf_fwhm: dict | None = None, single: dict | None = None,
                       per_scene: int | None = None) -> dict:
    """The rows of one block of a scene cube (module docstring): ``images``/``weights`` {survey:
    (n, N, N)}, ``e_start`` (n, 2) the true lensed e, ``offsets`` {survey: (n, 2)} the truth's
    ``stamp_offset_S``, ``scene`` (n,), ``position`` (n, 2) arcsec, ``side`` the periodic tile's
    side or None, ``psf_fwhm`` {survey: (n,)}. ``single``: with ``deblend = "none"``, the result
    of ``fit_galaxies`` on the block (the fits themselves), to which the group record is added.
    Returns ``fit_galaxies``'s arrays plus ``group_size``, ``group_flags`` (``detect`` GROUP_*
    bits) and, with detection "sep", ``detection_lsst/euclid/joint`` (``detect`` MATCHED,
    BLENDED, UNDETECTED)."""
    n = len(galaxy_index)
    sep = config.detection == "sep"
    out = _results(n, sep)
    res = single if single is not None else batch_results(n)
    if single is None:
        res.update(psf_records(n, config, surveys))
    for g in range(n):
        rows, rel = scene_members(scene, position, g, side, per_scene)
        if sep:
            stamps = {s: rel + offsets[s][g] for s in ("lsst", "euclid")}  # truths in each stamp's frame
            try:
                found = detect.detect_scene(images["lsst"][g], weights["lsst"][g], images["euclid"][g],
                                            weights["euclid"][g], lsst=surveys["lsst"], euclid=surveys["euclid"])
            except Exception as exc:  # noqa: BLE001 - a detection that fails flags its row, never stops the chunk
                log.warning("detection of galaxy %s failed: %r", int(galaxy_index[g]), exc)
                out["group_flags"][g] = detect.GROUP_DETECTION_FAILED  # detection_* stay -1: not measured
                if single is None:
                    res["fit_flags"][g] |= FLAG_GROUP_FAILED
                continue
            for d in DETECTION_IMAGES:
                m = detect.match_to_truth(found[d], stamps["lsst" if d == "lsst" else "euclid"])
                out[f"detection_{d}"][g] = m.truth_outcome[0]
            joint = found["joint"]
            group = detect.stamp_group(joint, true_positions=stamps["euclid"])
            own = int(group.match.truth_detection[0]) if len(joint) else -1  # the detection holding this galaxy
            if own < 0:  # undetected: no group of its own
                members = np.zeros(0, dtype=np.int64)
            else:  # every detection of the stamps, its own first (a merged one included), then by distance
                others = np.flatnonzero(np.arange(len(joint)) != own)
                members = np.concatenate([[own], others[np.argsort(np.hypot(joint.x[others] - joint.x[own],
                                                                            joint.y[others] - joint.y[own]),
                                                                   kind="stable")]])
            starts = np.column_stack([joint.x[members], joint.y[members]]) - offsets["euclid"][g]  # Euclid's grid
            truth_of = group.match.detection_truth
            e0 = np.array([e_start[rows[truth_of[j]]] if truth_of[j] >= 0 else (0.0, 0.0)
                           for j in members]).reshape(-1, 2)
            undetected = own < 0
        else:
            on = np.flatnonzero(on_stamps(rel, offsets, g, surveys))
            group = detect.stamp_group(detect.forced(rel[on]))
            members = on[group.index]
            starts = np.column_stack([group.x, group.y])
            e0 = e_start[rows[members]].reshape(-1, 2)
            undetected = False
        out["group_size"][g] = len(members)
        out["group_flags"][g] = group.flags
        if single is not None:
            continue
        if undetected:
            res["fit_flags"][g] |= FLAG_UNDETECTED
            continue
        psfs = recorded_psfs(res, g, surveys, psf_fwhm, int(galaxy_index[g]), seed, config)
        jac = {s: wcs_jacobian(surveys[s].pixel_scale, 0.0, offsets[s][g]) for s in ("lsst", "euclid")}
        r = group_arrays(fit_group({s: images[s][g] for s in ("lsst", "euclid")},
                                   {s: weights[s][g] for s in ("lsst", "euclid")}, surveys, psfs, starts, config,
                                   seed, int(galaxy_index[g]), jac,
                                   e_start=e0 if config.start == "truth" else None))
        for k in res:
            if k in r:
                res[k][g] = r[k][0]
    res.update(out)
    return res


def check_deblend(sim, config: FitConfig) -> None:
    """Refuse, before any work, a group fit of a cube without scenes."""
    if (config.deblend != "none" or config.detection != "forced") and sim.scene == "isolated":
        raise ConfigError(f"fit.deblend = {config.deblend!r} / fit.detection = {config.detection!r} need a blended "
                          f"cube (sim.scene = 'pairs' or 'field'); this cube's sim.scene is 'isolated'")
