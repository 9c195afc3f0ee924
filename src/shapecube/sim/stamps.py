"""GalSim stamps of every galaxy in both surveys (paper 2.1; docs/decisions.md#stamps): the
settings (``SimConfig``) and the lazy cube (``simulate``).

Each galaxy is drawn by ``shapecube.sim.drawing`` (its Sersic profile, the survey's PSF, the
drawing method and the noise) into a stamp centred on it, or, in a blended scene, cut from its
scene's tile (``shapecube.sim.scenes``); the sky is subtracted; stamps are rescaled to surface
brightness in the common flux unit F0 (flux of an AB 24 source) per arcsec^2
(``Survey.electrons_per_flux_unit``), and carry inverse-variance weights in the same unit.

Randomness: galaxy i's noise in survey S comes from ``galaxy_seed(seed, i, "noise:S")`` only, and
its PSF FWHM (where it varies) from the stream ``"psf:S"`` only, so any chunk recomputes
bit-identically whatever the chunking. The PSF drawn is recorded per galaxy (``psf_fwhm_S``,
``psf_e_S``): ``shapecube.sim.psf.psf_image(survey, fwhm)`` redraws it from those and the run's
recorded survey.

Registration (``SimConfig.registration``, docs/decisions.md#registration): by default every
stamp's pixel grid is aligned with the sky and centred on the galaxy. With "random", survey S's
frame of galaxy i has its own known WCS, drawn from the stream ``"wcs:S"``: the galaxy sits at
the offset (dx, dy) (arcsec along the frame's pixel axes, uniform in [-0.5, 0.5) pixels) from
the stamp centre, and the frame's pixel grid is rotated by theta (uniform in [0, 2 pi)) against
the sky, so the galaxy is drawn rotated by -theta (a counter-clockwise rotation of the grid
turns the sky clockwise in the image). The PSF belongs to the telescope, hence to the detector
frame: it is drawn as the survey describes it, unrotated (``psf_e_S`` is the detector frame's).
The fitter's assumed offset (``wcs_assumed_offset_S``) is the true one plus a Gaussian error
of ``registration_error`` arcsec rms per axis (stream ``"wcs-error:S"``). See :func:`wcs_truth`.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field

import galsim
import numpy as np
import xarray as xr

from shapecube.errors import ConfigError
from shapecube.schema import SHEAR_SIGMA, encode_setting, pixel_centres
from shapecube.sim import scenes
from shapecube.sim.drawing import SIZE_CONVENTIONS, draw_stamp, galaxy_profile
from shapecube.sim.population import EMBEDDED_DENSITY
from shapecube.sim.psf import galsim_psf, psf_fwhm_draws
from shapecube.sim.seeds import galaxy_rng, galaxy_seed
from shapecube.sim.survey import EUCLID, LSST, SURVEY_NAMES, Survey

__all__ = ["REGISTRATIONS", "SimConfig", "simulate", "wcs_truth"]

#: How each survey's frame is registered on the sky (module docstring, ``wcs_truth``)
REGISTRATIONS = ("aligned", "random")
@dataclass(frozen=True)
class SimConfig:
    """Simulation settings.

    surveys: the two survey descriptions; random_rotation: rotate each galaxy randomly instead of
    the catalogue's orientation (docs/decisions.md#population); weight_includes_source: add the source's Poisson
    variance (from the noiseless image) to the weights (default: sky only, docs/decisions.md#stamps);
    shear_sigma: per-component rms of the applied shear; catalogue: path of a user's GalSim
    COSMOS catalogue, or None for the embedded sample; size_convention: how the catalogue's
    major-axis half-light radius ``size`` becomes GalSim's ``half_light_radius`` (one of
    :data:`SIZE_CONVENTIONS`; see :func:`galaxy_profile` and docs/decisions.md#population).
    registration: "aligned" (every frame's pixel grid on the sky's axes, the galaxy at the stamp
    centre; the paper's) or "random" (per galaxy and survey a sub-pixel offset and a rotation of
    the pixel grid, :func:`wcs_truth`); registration_error: rms per axis (arcsec, >= 0) of the
    error of the offset the fitter assumes (docs/decisions.md#registration).
    scene: one of ``scenes.SCENES`` (docs/decisions.md#scenes): "isolated" (the default, one galaxy
    per stamp), "pairs" (each galaxy 2k with a neighbour, galaxy 2k + 1, at a separation drawn
    uniformly in ``pair_separation`` = (lo, hi) arcsec, a number being a fixed separation, at a
    uniform angle) or "field" (``field_galaxies`` galaxies uniform on a periodic square tile of
    area field_galaxies / field_density; field_density in galaxies per arcmin^2, default the
    embedded catalogue's own, ``population.EMBEDDED_DENSITY``). Scenes need aligned frames.
    """

    lsst: Survey = LSST
    euclid: Survey = EUCLID
    random_rotation: bool = False
    weight_includes_source: bool = False
    shear_sigma: float = SHEAR_SIGMA
    catalogue: str | None = None
    size_convention: str = "circularised"
    registration: str = "aligned"
    registration_error: float = 0.0
    scene: str = "isolated"
    pair_separation: tuple[float, float] = (0.2, 3.0)
    field_density: float = EMBEDDED_DENSITY
    field_galaxies: int = 8
    surveys: tuple = field(default=SURVEY_NAMES, repr=False)

    def __post_init__(self):
        if not isinstance(self.lsst, Survey) or not isinstance(self.euclid, Survey):
            raise ConfigError("SimConfig: lsst and euclid must be shapecube.Survey instances")
        if not (self.shear_sigma >= 0):
            raise ConfigError(f"SimConfig: shear_sigma must be >= 0, got {self.shear_sigma!r}")
        if self.size_convention not in SIZE_CONVENTIONS:
            raise ConfigError(f"SimConfig: size_convention must be one of {SIZE_CONVENTIONS}, "
                              f"got {self.size_convention!r}")
        if self.registration not in REGISTRATIONS:
            raise ConfigError(f"SimConfig: registration must be one of {REGISTRATIONS}, got {self.registration!r}")
        err = self.registration_error
        if (isinstance(err, bool) or not isinstance(err, (int, float, np.integer, np.floating))
                or not (math.isfinite(err) and err >= 0)):
            raise ConfigError(f"SimConfig: registration_error must be a finite number >= 0 (arcsec), got {err!r}")
        object.__setattr__(self, "registration_error", float(err))
        self._check_scene()

    def _check_scene(self):
        """The scene fields (``shapecube.sim.scenes.scene_fields``; each refusal names its field)."""
        for key, value in scenes.scene_fields(self).items():
            object.__setattr__(self, key, value)
        scenes.scene_tile(self)  # a layout that cannot be cut into stamps is refused before any work

    @property
    def registered(self) -> bool:
        """Whether the frames carry a WCS of their own (a random registration or an error of the
        assumed offset): then the cube records it (``wcs_truth``) and the fitter uses it."""
        return self.registration != "aligned" or self.registration_error > 0

    def survey(self, name: str) -> Survey:
        return {"lsst": self.lsst, "euclid": self.euclid}[name]

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("surveys")
        return d

    @classmethod
    def from_dict(cls, d: dict) -> SimConfig:
        d = dict(d)
        d["lsst"] = Survey.from_dict(d["lsst"])
        d["euclid"] = Survey.from_dict(d["euclid"])
        return cls(**d)


def _simulate_arrays(truth: dict, index: np.ndarray, seed: int, config: SimConfig) -> dict:
    """Stamps and weights (float32, common unit) for the galaxies of one block; with a registration
    (``config.registered``) ``truth`` holds ``wcs_offset_S`` and ``wcs_rotation_S`` (``wcs_truth``)."""
    out = {}
    e_abs = np.hypot(truth["e_true"][:, 0], truth["e_true"][:, 1])
    for name in SURVEY_NAMES:
        survey = config.survey(name)
        psf_fwhm = psf_fwhm_draws(survey, seed, index)
        n = survey.stamp_size
        epfu = survey.electrons_per_flux_unit
        images = np.empty((len(index), n, n), dtype=np.float32)
        weights = np.empty((len(index), n, n), dtype=np.float32)
        sky_var = survey.sky_electrons
        for k, i in enumerate(index):
            electrons = survey.electrons(truth["mag"][k])
            gal = galaxy_profile(truth["size"][k], truth["sersic_n"][k], e_abs[k], truth["e_lensed"][k], electrons,
                                 config.size_convention)
            offset = None
            if config.registered:
                # the frame's grid is rotated by theta against the sky: the galaxy (not the PSF,
                # fixed in the detector) appears rotated by -theta, at the offset in pixels
                gal = gal.rotate(-float(truth[f"wcs_rotation_{name}"][k]) * galsim.radians)
                offset = np.asarray(truth[f"wcs_offset_{name}"][k], dtype=np.float64) / survey.pixel_scale
            noisy, noiseless = draw_stamp(
                survey, gal, galaxy_seed(seed, int(i), f"noise:{name}"), need_noiseless=config.weight_includes_source,
                psf=galsim_psf(survey, float(psf_fwhm[k])), offset=offset,
            )
            images[k] = noisy / epfu
            var = sky_var + (np.clip(noiseless, 0.0, None) if config.weight_includes_source else 0.0)
            weights[k] = epfu**2 / var
        out[f"image_{name}"] = images
        out[f"weight_{name}"] = weights
    return out


# --- the lazy cube -------------------------------------------------------------------------

_TRUTH_ATTRS = {
    "mag": ("mag", "true F814W (i-like) AB magnitude"),
    "size": ("arcsec", "true half-light radius along the major axis"),
    "sersic_n": ("1", "true Sersic index (GalSim-clipped to [0.3, 6], rounded to 0.05)"),
    "source_id": ("1", "row of the input catalogue this galaxy was drawn from"),
    "e_true": ("1", "intrinsic ellipticity, (a-b)/(a+b) convention"),
    "g_true": ("1", "applied reduced shear"),
    "e_lensed": ("1", "lensed ellipticity"),
    "flux": ("F0", "true total flux in the common unit of the stamps (F0 = flux of an AB 24 source)"),
    **{f"psf_fwhm_{name}": ("arcsec", f"{name.upper()}-like PSF drawn: total FWHM before the pixel")
       for name in SURVEY_NAMES},
    **{f"psf_e_{name}": ("1", f"{name.upper()}-like PSF drawn: ellipticity, (a-b)/(a+b) convention (reduced shear g)")
       for name in SURVEY_NAMES},
}

#: the truth of a registration (``wcs_truth``), recorded only when ``SimConfig.registered``
_WCS_ATTRS = {
    **{f"wcs_offset_{name}": ("arcsec", f"{name.upper()}-like frame: the galaxy's true position from the stamp centre "
                                        f"(dx, dy along the frame's pixel columns, rows)") for name in SURVEY_NAMES},
    **{f"wcs_rotation_{name}": ("rad", f"{name.upper()}-like frame: rotation of its pixel grid against the sky "
                                       f"(counter-clockwise; the galaxy is drawn rotated by minus it)")
       for name in SURVEY_NAMES},
    **{f"wcs_assumed_offset_{name}": ("arcsec", f"{name.upper()}-like frame: the offset the fitter assumes, the true "
                                                f"one plus the registration error") for name in SURVEY_NAMES},
}


def wcs_truth(config: SimConfig, seed: int, n_galaxies: int) -> dict:
    """Each frame's registration, per survey S (arrays over the n galaxies):

    ``wcs_offset_S`` ([n, 2], arcsec): the galaxy's position (dx, dy) from the stamp's true centre,
    along the frame's pixel axes (x: columns, y: rows); ``wcs_rotation_S`` ([n], rad): the angle
    theta of the frame's pixel grid against the sky, counter-clockwise, so that a sky vector v is
    R(-theta) v in the frame; ``wcs_assumed_offset_S`` ([n, 2], arcsec): the offset the fitter
    uses, ``wcs_offset_S`` plus a N(0, registration_error^2) error per axis.

    "random": offset uniform in [-0.5, 0.5) pixels per axis, then theta uniform in [0, 2 pi), from
    ``galaxy_rng(seed, i, "wcs:S")``; "aligned": both 0. The error comes from
    ``galaxy_rng(seed, i, "wcs-error:S")`` (0 without one). New streams: the population, noise and
    PSF draws are those of an aligned run with the same seed.
    """
    out = {}
    for name in SURVEY_NAMES:
        h = config.survey(name).pixel_scale
        offset = np.zeros((n_galaxies, 2))
        theta = np.zeros(n_galaxies)
        error = np.zeros((n_galaxies, 2))
        for i in range(n_galaxies):
            if config.registration == "random":
                rng = galaxy_rng(seed, i, f"wcs:{name}")
                offset[i] = rng.uniform(-0.5, 0.5, 2) * h
                theta[i] = rng.uniform(0.0, 2.0 * math.pi)
            if config.registration_error > 0:
                error[i] = galaxy_rng(seed, i, f"wcs-error:{name}").normal(0.0, config.registration_error, 2)
        out[f"wcs_offset_{name}"] = offset
        out[f"wcs_rotation_{name}"] = theta
        out[f"wcs_assumed_offset_{name}"] = offset + error
    return out


def psf_truth(config: SimConfig, seed: int, n_galaxies: int) -> dict:
    """The PSF each galaxy's stamps are drawn with, per survey S: ``psf_fwhm_S`` (arcsec, [n])
    and ``psf_e_S`` ([n, 2]), the truth variables from which ``psf_image`` redraws it."""
    index = np.arange(n_galaxies, dtype=np.int64)
    out = {}
    for name in SURVEY_NAMES:
        survey = config.survey(name)
        out[f"psf_fwhm_{name}"] = psf_fwhm_draws(survey, seed, index)
        out[f"psf_e_{name}"] = np.tile(np.array([survey.psf_e1, survey.psf_e2], dtype=np.float64), (n_galaxies, 1))
    return out


def stamp_attrs(name: str, survey: Survey) -> dict:
    return {
        f"image_{name}": {
            "units": "F0 arcsec-2",
            "long_name": f"{survey.name.upper()}-like stamp: sky-subtracted surface brightness",
            "pixel_scale_arcsec": survey.pixel_scale,
            "ancillary_variables": f"weight_{name}",
        },
        f"weight_{name}": {"units": "F0-2 arcsec4", "long_name": f"{survey.name.upper()}-like inverse-variance weight"},
    }


def truth_dataset(pop: dict, n_galaxies: int, extra_attrs: dict | None = None) -> xr.Dataset:
    """The truth variables as an in-memory Dataset over (galaxy, component); ``extra_attrs``:
    {name: (units, long_name)} of further truth variables (a scene's)."""
    coords = {"galaxy": np.arange(n_galaxies, dtype=np.int64), "component": np.array([1, 2], dtype=np.int64)}
    data_vars = {}
    for key, (units, long_name) in {**_TRUTH_ATTRS, **_WCS_ATTRS, **(extra_attrs or {})}.items():
        if key not in pop:  # the registration or the scene, only where there is one
            continue
        arr = pop[key]
        dims = ("galaxy", "component") if arr.ndim == 2 else ("galaxy",)
        data_vars[key] = xr.Variable(dims, arr, {"units": units, "long_name": long_name})
    ds = xr.Dataset(data_vars, coords=coords)
    ds["galaxy"].attrs = {"long_name": "galaxy index (seeds derive from it)", "units": "1"}
    ds["component"].attrs = {"long_name": "ellipticity / shear component", "units": "1"}
    return ds


#: the truth variables the stamps are drawn from (plus the registration's, ``_stamp_inputs``)
_STAMP_INPUTS = ("mag", "size", "sersic_n", "e_true", "e_lensed")


def _stamp_inputs(config: SimConfig) -> list:
    wcs = [f"wcs_{q}_{name}" for name in SURVEY_NAMES for q in ("offset", "rotation")] if config.registered else []
    scene = ["position"] + [f"psf_fwhm_{name}" for name in SURVEY_NAMES] if config.scene != "isolated" else []
    return list(_STAMP_INPUTS) + wcs + scene


def _blend_attrs(config: SimConfig) -> dict:
    """{name: (dtype, attrs)} of the variables a scene's drawing adds beside the stamps (none for
    isolated galaxies)."""
    if config.scene == "isolated":
        return {}
    return {k: (scenes.SCENE_BLEND_DTYPES[k], {"units": u, "long_name": ln})
            for k, (u, ln) in scenes.SCENE_BLEND_ATTRS.items()}


def _stamp_block(block: xr.Dataset, seed: int, config_json: str) -> xr.Dataset:
    config = SimConfig.from_dict(json.loads(config_json))
    truth = {k: block[k].values for k in _stamp_inputs(config)}
    if config.scene == "isolated":
        arrays = _simulate_arrays(truth, block["galaxy"].values, seed, config)
    else:
        arrays = scenes.scene_arrays(truth, block["galaxy"].values, seed, config)
    out = xr.Dataset(coords={"galaxy": block["galaxy"]})
    for name in SURVEY_NAMES:
        survey = config.survey(name)
        dims = ("galaxy", f"{name}_y", f"{name}_x")
        attrs = stamp_attrs(name, survey)
        for var in (f"image_{name}", f"weight_{name}"):
            out[var] = xr.Variable(dims, arrays[var], attrs[var])
    for var, (_, attrs) in _blend_attrs(config).items():
        out[var] = xr.Variable(("galaxy",), arrays[var], attrs)
    return out


def _stamp_template(truth: xr.Dataset, config: SimConfig) -> xr.Dataset:
    import dask.array as da

    chunks = truth.chunks["galaxy"]
    n_galaxies = truth.sizes["galaxy"]
    out = xr.Dataset(coords={"galaxy": truth["galaxy"]})
    for name in SURVEY_NAMES:
        survey = config.survey(name)
        n = survey.stamp_size
        dims = ("galaxy", f"{name}_y", f"{name}_x")
        attrs = stamp_attrs(name, survey)
        for var in (f"image_{name}", f"weight_{name}"):
            out[var] = xr.Variable(dims, da.empty((n_galaxies, n, n), chunks=(chunks, n, n), dtype=np.float32), attrs[var])
    for var, (dtype, attrs) in _blend_attrs(config).items():
        out[var] = xr.Variable(("galaxy",), da.empty(n_galaxies, chunks=(chunks,), dtype=dtype), attrs)
    return out


#: memory the client holds per galaxy of a lazy cube (truth, graph, bookkeeping): 245 B measured
#: for 2^21 galaxies with fits; rounded up
CLIENT_BYTES_PER_GALAXY = 400


def _available_memory() -> int | None:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(n_galaxies: int):
    """Refuse up front a cube whose truth and graph would not fit in this machine's memory."""
    if not isinstance(n_galaxies, (int, np.integer)) or isinstance(n_galaxies, bool) or n_galaxies <= 0:
        raise ConfigError(f"n_galaxies must be a positive integer, got {n_galaxies!r}")
    need = int(n_galaxies) * CLIENT_BYTES_PER_GALAXY
    have = _available_memory()
    if have is not None and need > have:
        raise ConfigError(f"{int(n_galaxies):,} galaxies need about {need / 2**30:,.1f} GiB of memory for the cube's "
                          f"truth and task graph ({CLIENT_BYTES_PER_GALAXY} bytes per galaxy), but only "
                          f"{have / 2**30:,.1f} GiB are available: split the run into several stores")


def simulate(n_galaxies: int = 4096, seed: int = 1, chunk: int = 256, config: SimConfig | None = None) -> xr.Dataset:
    """The lazy, dask-backed cube of truth + stamps (docs/cube.md), generated chunk by chunk.

    n_galaxies: number of galaxies; seed: master seed; chunk: galaxies per dask chunk;
    config: SimConfig (default: Table 1 surveys, the embedded COSMOS sample).
    The truth is drawn eagerly (cheap); the stamps are ``xr.map_blocks`` with a template. With a
    scene (``config.scene``, ``shapecube.sim.scenes``) n_galaxies and chunk must be multiples of
    the galaxies per scene, and a chunk draws its scenes whole.
    """
    from shapecube._version import __version__
    from shapecube.sim.population import draw_population, load_default_catalogue, load_galsim_catalogue

    config = config or SimConfig()
    if not isinstance(chunk, (int, np.integer)) or chunk <= 0:
        raise ConfigError(f"chunk must be a positive integer, got {chunk!r}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    check_memory(n_galaxies)
    in_scenes = config.scene != "isolated"
    if in_scenes:
        scenes.check_scene_chunks(n_galaxies, chunk, config)
    catalogue = load_galsim_catalogue(config.catalogue) if config.catalogue else load_default_catalogue()
    pop = draw_population(
        n_galaxies, seed, catalogue, random_rotation=config.random_rotation, shear_sigma=config.shear_sigma
    )
    pop = {**pop, **psf_truth(config, int(seed), n_galaxies)}
    if config.registered:
        pop = {**pop, **wcs_truth(config, int(seed), n_galaxies)}
    if in_scenes:
        pop = scenes.scene_truth(config, int(seed), pop)
    truth = truth_dataset(pop, n_galaxies, scenes.SCENE_TRUTH_ATTRS if in_scenes else None).chunk({"galaxy": int(chunk)})
    config_json = encode_setting(config.to_dict())
    stamps = xr.map_blocks(
        _stamp_block, truth[_stamp_inputs(config)],
        kwargs={"seed": int(seed), "config_json": config_json}, template=_stamp_template(truth, config),
    )
    cube = xr.merge([truth, stamps], combine_attrs="override")
    for name in SURVEY_NAMES:
        s = config.survey(name)
        for ax in ("y", "x"):
            n = s.stamp_size
            cube = cube.assign_coords({f"{name}_{ax}": (f"{name}_{ax}", pixel_centres(n, s.pixel_scale),
                                                         {"units": "arcsec", "long_name": f"{name.upper()} pixel-centre {ax} offset"})})
    cube.attrs = {
        "title": "shapecube: LSST-like x Euclid-like shape measurement cube",
        "shapecube_version": __version__,
        "seed": int(seed),
        "n_galaxies": int(n_galaxies),
        "catalogue": encode_setting(catalogue.meta),
        "simulation_config": config_json,
        "references": "Schuhmann, Heymans & Zuntz 2019, MNRAS; GalSim (Rowe et al. 2015)",
    }
    if in_scenes:
        cube.attrs["scene_tile_side"] = scenes.scene_tile(config).side  # arcsec, docs/cube.md
    return cube


# --- depth ---------------------------------------------------------------------------------


