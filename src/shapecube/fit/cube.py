"""The fit stage over a cube: ``fit_cube`` adds the four methods' estimates lazily, one
``xr.map_blocks`` task per galaxy chunk (``fit_block``)."""

from __future__ import annotations

import json

import numpy as np
import xarray as xr

from shapecube.errors import ConfigError
from shapecube.schema import (
    FIT_VARIABLES,
    METHODS,
    STAMP_VARIABLES,
    blend_fit_variables,
    decode_setting,
    encode_setting,
    pixel_centres,
    psf_fit_variables,
    run_seed,
)
from shapecube.schema import require as _require

#: object dtype: Zarr v3 stores it as variable-length UTF-8 (fixed-width strings have no v3 spec)
_METHOD_COORD = np.array(METHODS, dtype=object)


_ANCILLARY = {"e": "e_err", "T": "T_err", "F": "F_err"}


#: the per-galaxy PSF truth the fits read where the cube has it (cubes made before it: nominal PSFs)
_PSF_TRUTH = ("psf_fwhm_lsst", "psf_fwhm_euclid")
#: the registration the fits read where the cube has it (a cube of aligned frames has none:
#: no Jacobians): each frame's rotation and the offset the fitter assumes
_WCS_TRUTH = ("wcs_rotation_lsst", "wcs_assumed_offset_lsst", "wcs_rotation_euclid", "wcs_assumed_offset_euclid")
#: a blended scene's stamps, cut from its tile, hold the galaxy within half a pixel of their centres,
#: at these known offsets (``shapecube.sim.scenes``): the fits take them as aligned frames' offsets
_SCENE_TRUTH = ("stamp_offset_lsst", "stamp_offset_euclid")
#: what the group around each galaxy of a blended scene is found from (``shapecube.fit.blends``)
_GROUP_TRUTH = ("scene", "position")


def _variables(config, sim=None) -> dict:
    """The fit stage's output variables: FIT_VARIABLES, plus the PSF record with fitted mixtures
    (and the PSF images they were fitted to, with ``psf_images``), plus a blended scene's group
    record (``schema.blend_fit_variables``)."""
    out = {**FIT_VARIABLES, **(psf_fit_variables() if config.psf_ngauss else {})}
    if sim is not None and sim.scene != "isolated":
        out.update(blend_fit_variables(config.detection == "sep"))
    if config.psf_images:
        for s in ("lsst", "euclid"):
            out[f"psf_image_{s}"] = ((f"psf_{s}_y", f"psf_{s}_x"), np.float32, "arcsec-2",
                                     f"{s.upper()}-like PSF image the mixture was fitted to (unit sum over its "
                                     f"pixels, pixel-convolved, sampled every pixel_scale / psf_oversample)")
    return out


def _out_coords(block, config, sim=None) -> dict:
    from shapecube.fit.psf import PSF_PARAMS, psf_sampling

    coords = {"galaxy": block["galaxy"], "method": _METHOD_COORD, "component": block["component"]}
    if config.psf_ngauss:
        coords["psf_gauss"] = np.arange(config.psf_ngauss, dtype=np.int64)
        coords["psf_param"] = np.array(PSF_PARAMS, dtype=object)
    if config.psf_images:
        for s in ("lsst", "euclid"):
            survey = sim.survey(s)
            over = psf_sampling(survey, config.psf_oversample)
            centres = pixel_centres(survey.stamp_size * over, survey.pixel_scale / over)
            for ax in ("y", "x"):
                coords[f"psf_{s}_{ax}"] = (f"psf_{s}_{ax}", centres,
                                           {"units": "arcsec", "long_name": f"{s.upper()} PSF image pixel-centre {ax}"})
    return coords


def _fit_attrs(name, variables=FIT_VARIABLES):
    dims, dtype, units, long_name = variables[name]
    attrs = {"units": units, "long_name": long_name}
    if name in _ANCILLARY:
        attrs["ancillary_variables"] = _ANCILLARY[name]
    return attrs


def fit_block(block: xr.Dataset, seed: int, config_json: str) -> xr.Dataset:
    """Fit the galaxies of one block (numpy-backed): the function ``fit_cube`` maps."""
    from shapecube.fit.batch import fit_galaxies
    from shapecube.fit.config import FitConfig
    from shapecube.sim.stamps import SimConfig

    config = FitConfig.from_dict(json.loads(config_json))
    sim = SimConfig.from_dict(decode_setting(block.attrs, "simulation_config", "fit(): the cube"))
    images = {s: block[f"image_{s}"].values for s in ("lsst", "euclid")}
    weights = {s: block[f"weight_{s}"].values for s in ("lsst", "euclid")}
    psf_fwhm = ({s: block[f"psf_fwhm_{s}"].values for s in ("lsst", "euclid")}
                if all(v in block for v in _PSF_TRUTH) else None)
    wcs = ({s: (block[f"wcs_rotation_{s}"].values, block[f"wcs_assumed_offset_{s}"].values) for s in ("lsst", "euclid")}
           if all(v in block for v in _WCS_TRUTH) else None)
    if wcs is None and all(v in block for v in _SCENE_TRUTH):
        wcs = {s: (np.zeros(block.sizes["galaxy"]), block[f"stamp_offset_{s}"].values) for s in ("lsst", "euclid")}
    surveys = {"lsst": sim.lsst, "euclid": sim.euclid}
    res = None
    if config.deblend == "none":
        res = fit_galaxies(images, weights, block["e_lensed"].values, block["galaxy"].values, seed, config=config,
                           surveys=surveys, psf_fwhm=psf_fwhm, wcs=wcs)
    if sim.scene != "isolated":
        from shapecube.fit.blends import fit_scene_galaxies
        from shapecube.sim.scenes import n_per_scene, scene_tile

        tile = scene_tile(sim)
        res = fit_scene_galaxies(images, weights, block["e_lensed"].values, block["galaxy"].values, seed, config,
                                 surveys, {s: block[f"stamp_offset_{s}"].values for s in ("lsst", "euclid")},
                                 block["scene"].values, block["position"].values,
                                 tile.side if tile.periodic else None, psf_fwhm=psf_fwhm, single=res,
                                 per_scene=n_per_scene(sim))
    out = xr.Dataset(coords=_out_coords(block, config, sim))
    variables = _variables(config, sim)
    for name, (dims, dtype, _, _) in variables.items():
        out[name] = xr.Variable(("galaxy",) + dims, np.asarray(res[name], dtype=dtype), _fit_attrs(name, variables))
    return out


def _fit_template(ds: xr.Dataset, config, sim) -> xr.Dataset:
    import dask.array as da

    chunks = ds.chunks["galaxy"]
    n = ds.sizes["galaxy"]
    coords = _out_coords(ds, config, sim)
    out = xr.Dataset(coords=coords)
    variables = _variables(config, sim)
    for name, (dims, dtype, _, _) in variables.items():
        shape = (n,) + tuple(out.sizes[d] for d in dims)
        out[name] = xr.Variable(("galaxy",) + dims, da.empty(shape, chunks=(chunks,) + shape[1:], dtype=dtype),
                                _fit_attrs(name, variables))
    return out


def check_psf_models(sim, config) -> None:
    """Refuse, before any work, fits whose PSF model cannot describe the stamps' PSF: the exact
    Gaussian (``fit.psf_ngauss = 0``) of a survey whose PSF is not Gaussian, and a mixture
    fitted to an image that does not resolve a survey's nominal PSF (an integer
    ``fit.psf_oversample`` too small, ``shapecube.fit.psf.psf_resolved``: every galaxy's PSF
    would be flagged ``PSF_FLAG_UNDERSAMPLED``)."""
    from shapecube.fit.psf import PSF_SAMPLES_PER_SIGMA, exact_gaussian_psf, psf_resolved, psf_sampling

    if config.psf_ngauss == 0:
        for survey in (sim.lsst, sim.euclid):
            exact_gaussian_psf(survey)  # the ConfigError that names both keys
        return
    for survey in (sim.lsst, sim.euclid):
        over = psf_sampling(survey, config.psf_oversample)
        if not psf_resolved(survey, None, over):
            raise ConfigError(
                f"fit.psf_oversample = {over} samples the {survey.name} PSF too coarsely for its mixture fit: "
                f"its core (sigma = FWHM / 2.3548) spans fewer than {PSF_SAMPLES_PER_SIGMA:g} of the "
                f"{survey.pixel_scale / over:g}\" samples, so the image is aliased and its moments wrong; "
                f"set fit.psf_oversample = auto (it would take {psf_sampling(survey, 'auto')} for {survey.name}) "
                f"or larger")


def fit_cube(ds: xr.Dataset, config=None) -> xr.Dataset:
    """Add the fit variables of the four methods, lazily (``xr.map_blocks`` over galaxy chunks).

    config: ``shapecube.FitConfig`` (default: the paper's settings). The MCMC streams derive
    from the cube's ``seed`` attribute, so one seed drives the whole run; independent chains of
    the same galaxies come from ``FitConfig(repeat=k)``.
    """
    from shapecube.fit.config import FitConfig
    from shapecube.sim.stamps import SimConfig

    _require(ds, STAMP_VARIABLES + ("e_lensed",), "fit()")
    config = config or FitConfig()
    if not isinstance(config, FitConfig):
        raise ConfigError(f"config must be a shapecube.FitConfig, got {type(config).__name__}")
    seed = run_seed(ds.attrs, "fit(): the cube")
    if ds.chunks is None or "galaxy" not in ds.chunks:
        ds = ds.chunk({"galaxy": min(256, ds.sizes["galaxy"])})
    inputs = ds[list(STAMP_VARIABLES) + ["e_lensed"]
                + [v for v in _PSF_TRUTH + _WCS_TRUTH + _SCENE_TRUTH + _GROUP_TRUTH if v in ds]]
    inputs.attrs = {k: v for k, v in ds.attrs.items() if k == "simulation_config"}
    sim = SimConfig.from_dict(decode_setting(ds.attrs, "simulation_config", "fit(): the cube"))
    check_psf_models(sim, config)
    from shapecube.fit.blends import check_deblend

    check_deblend(sim, config)
    config_json = encode_setting(config.to_dict())
    fitted = xr.map_blocks(fit_block, inputs, kwargs={"seed": seed, "config_json": config_json},
                           template=_fit_template(ds, config, sim))
    out = xr.merge([ds, fitted], combine_attrs="override")
    out.attrs = dict(ds.attrs)
    out.attrs["fit_config"] = config_json
    out["method"].attrs = {"long_name": "shape measurement method", "units": "1"}
    return out
