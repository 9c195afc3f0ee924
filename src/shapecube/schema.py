"""The cube's schema in one place: dimension names, methods, the fit variables, the constants
several stages share, and the one codec for settings kept in ``attrs``.

A leaf module (it imports nothing of shapecube), so every layer can use it. The full schema,
for users, is ``docs/cube.md``.
"""

from __future__ import annotations

import json

import numpy as np

__all__ = ["METHODS", "COMPONENTS", "FIT_VARIABLES", "STAMP_VARIABLES", "TRUTH_VARIABLES", "WCS_VARIABLES",
           "SCENE_VARIABLES", "JSON_ATTRS",
           "SIGMA_SN", "SHEAR_SIGMA", "encode_setting", "decode_setting", "decoded_attrs", "run_seed", "require",
           "pixel_centres"]

#: the four shape measurements, in the order of the ``method`` axis
METHODS = ("lsst", "euclid", "catcomb", "jointpix")
#: the ellipticity / shear components
COMPONENTS = (1, 2)
#: intrinsic shape noise per component, sigma_SN (docs/decisions.md#weights)
SIGMA_SN = 0.28
#: rms of each applied shear component (docs/decisions.md#shear)
SHEAR_SIGMA = 0.02

TRUTH_VARIABLES = ("mag", "size", "sersic_n", "source_id", "e_true", "g_true", "e_lensed", "flux",
                   "psf_fwhm_lsst", "psf_fwhm_euclid", "psf_e_lsst", "psf_e_euclid")
#: the truth of each frame's registration, recorded only with one (``SimConfig.registered``;
#: ``shapecube.sim.stamps.wcs_truth``): the galaxy's offset, the grid's rotation, the fitter's offset
WCS_VARIABLES = tuple(f"wcs_{q}_{s}" for s in ("lsst", "euclid") for q in ("offset", "rotation", "assumed_offset"))
#: the truth of a blended scene and what its drawing finds, recorded only with one (``SimConfig.scene``
#: != "isolated"; ``shapecube.sim.scenes``)
SCENE_VARIABLES = ("scene", "scene_role", "position", "neighbour_distance", "stamp_offset_lsst", "stamp_offset_euclid",
                   *(f"{q}_{s}" for s in ("lsst", "euclid") for q in ("blendedness", "n_on_stamp", "n_off_stamp")))
STAMP_VARIABLES = ("image_lsst", "weight_lsst", "image_euclid", "weight_euclid")

#: name -> (dims after galaxy, dtype, units, long_name)
FIT_VARIABLES = {
    "e": (("method", "component"), np.float64, "1", "estimated ellipticity (posterior mean; weighted mean for catcomb)"),
    "e_err": (("method",), np.float64, "1", "Delta_e: the fitter's error, std of |e| over the thinned chain"),
    "e_lm": (("method", "component"), np.float64, "1", "Levenberg-Marquardt maximum-posterior ellipticity (NaN for catcomb)"),
    "s2n": (("method",), np.float64, "1", "signal-to-noise of the fit (s2n_w; quadrature sum for catcomb)"),
    "T": (("method",), np.float64, "arcsec2", "fitted pre-PSF size T = Ixx + Iyy (posterior mean)"),
    "T_err": (("method",), np.float64, "arcsec2", "posterior std of T"),
    "F": (("method",), np.float64, "F0", "fitted total flux (posterior mean)"),
    "F_err": (("method",), np.float64, "F0", "posterior std of F"),
    "acceptance": (("method",), np.float64, "1", "MCMC acceptance fraction"),
    "fit_flags": (("method",), np.int32, "1", "0 = good; nonzero bits say what failed (shapecube.fit FLAG_*)"),
}

#: the per-galaxy PSF record of a fit through fitted PSF mixtures (``fit.psf_ngauss`` >= 1), per
#: survey S: name -> (dims after galaxy, dtype, units, long_name); ``psf_gauss`` has psf_ngauss
#: entries, ``psf_param`` the columns (w, dx, dy, Ixx, Ixy, Iyy) of ``shapecube.fit.psf.PSF_PARAMS``
PSF_FIT_VARIABLES = {
    "psf_model_{s}": (("psf_gauss", "psf_param"), np.float64, "1, arcsec, arcsec2",
                      "{S}-like PSF model: fitted Gaussians (weight; centre dx, dy in arcsec; Ixx, Ixy, Iyy in arcsec2)"),
    "psf_flags_{s}": ((), np.int32, "1", "{S}-like PSF fit: 0 = good, else shapecube.fit.psf PSF_FLAG_* bits"),
    "psf_residual_{s}": ((), np.float64, "1", "{S}-like PSF fit: relative pixel residual sqrt(sum (I - m)^2 / sum I^2)"),
    "psf_T_err_{s}": ((), np.float64, "1", "{S}-like PSF fit: size error (sigma_model / sigma_true)^2 - 1, adaptive moments"),
    "psf_e_err_{s}": (("component",), np.float64, "1", "{S}-like PSF fit: ellipticity error g_model - g_true, adaptive moments"),
}


def psf_fit_variables() -> dict:
    """``PSF_FIT_VARIABLES`` spelled out for both surveys: {name: (dims, dtype, units, long_name)}."""
    return {k.format(s=s): (dims, dtype, units, long.format(S=s.upper()))
            for s in ("lsst", "euclid") for k, (dims, dtype, units, long) in PSF_FIT_VARIABLES.items()}


#: what a blended scene's fit records per galaxy (``shapecube.fit.blends``), with detection "sep"
#: also ``detection_S`` for S in lsst, euclid, joint: {name: (dims, dtype, units, long_name)}
BLEND_FIT_VARIABLES = {
    "group_size": ((), np.int32, "1", "objects fitted with the galaxy: every object on its stamps (forced: true "
                                      "galaxies; sep: joint detections), itself included; 1 = alone"),
    "group_flags": ((), np.int32, "1", "0 = good; else shapecube.fit.detect GROUP_* bits"),
}


def blend_fit_variables(detection: bool) -> dict:
    """``BLEND_FIT_VARIABLES``, with ``detection``: plus each catalogue's outcome for the galaxy."""
    out = dict(BLEND_FIT_VARIABLES)
    if detection:
        for d, what in (("lsst", "LSST-like"), ("euclid", "Euclid-like"), ("joint", "joint LSST + Euclid")):
            out[f"detection_{d}"] = ((), np.int8, "1", f"the galaxy in the {what} detection catalogue: 0 matched, "
                                                       f"1 unrecognised blend (merged with another galaxy), 2 undetected")
    return out


#: the attrs that hold a JSON-encoded setting (everything else in attrs is a plain value)
JSON_ATTRS = ("simulation_config", "fit_config", "catalogue")


def encode_setting(value) -> str:
    """A setting (a dict, e.g. ``SimConfig.to_dict()``) as the canonical JSON text stored in attrs."""
    return json.dumps(value, sort_keys=True)


def decode_setting(attrs: dict, key: str, what: str = "this cube"):
    """The setting ``key`` of ``attrs`` decoded; a missing or unreadable one is an error naming
    it (never a silent default)."""
    from shapecube.errors import CubeError

    if key not in attrs:
        raise CubeError(f"{what} lacks its {key!r} attribute (the run's settings); was it made by shapecube.sim.stamps?")
    value = attrs[key]
    if not isinstance(value, str):
        return value
    try:
        return json.loads(value)
    except ValueError as err:
        raise CubeError(f"{what}: attribute {key!r} is not valid JSON ({err})") from err


def require(ds, names, what: str) -> None:
    """Refuse a cube that lacks any of the variables ``names``, naming them and ``what`` needs them."""
    from shapecube.errors import CubeError

    missing = [n for n in names if n not in ds.variables]
    if missing:
        raise CubeError(f"{what} needs variable(s) {', '.join(repr(n) for n in missing)}, missing from the cube")


def pixel_centres(n: int, pixel_scale: float):
    """Offsets (arcsec) of the centres of ``n`` pixels from the stamp's centre: the stamps'
    ``<survey>_x`` / ``<survey>_y`` coordinates (the galaxy sits at 0, between the central
    pixels of an even-sized stamp)."""
    import numpy as np

    return (np.arange(n, dtype=np.float64) - 0.5 * (n - 1)) * float(pixel_scale)


def run_seed(attrs: dict, what: str = "this cube") -> int:
    """The run's seed (attribute ``seed``): the one seed from which the population, the noise
    and the MCMC streams all derive (docs/cube.md); missing is an error naming it."""
    from shapecube.errors import CubeError

    value = decode_setting(attrs, "seed", what)
    try:
        return int(value)
    except (TypeError, ValueError):
        raise CubeError(f"{what}: attribute 'seed' must be an integer, got {value!r}") from None


def decoded_attrs(attrs: dict) -> dict:
    """``attrs`` with the JSON settings decoded (for display: the report's configuration)."""
    out = dict(attrs)
    for key in JSON_ATTRS:
        if isinstance(out.get(key), str):
            try:
                out[key] = json.loads(out[key])
            except ValueError:
                pass
    return out
