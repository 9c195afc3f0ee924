"""Importable test helpers: synthetic cubes with known bias and noise, and laziness guards.

``synthetic_cube`` draws the truth from simple distributions and the estimates from the
calibration model itself, e^D = e_true + (1 + m^D) g + c^D + N(0, noise^D), so the calibration
(:mod:`shapecube.analysis.calibration`) must give back the injected m, c and noise.
"""

from __future__ import annotations

import contextlib

import numpy as np
import xarray as xr

from shapecube.schema import METHODS, SHEAR_SIGMA, SIGMA_SN

__all__ = ["assert_stores_equal", "poison_stamps", "raise_if_dask_computes", "synthetic_cube"]



def _per_method(value, method, mag, size):
    """A scalar, a callable f(mag, size) -> per-galaxy array, or a dict of those per method."""
    if isinstance(value, dict):
        value = value[method]
    if callable(value):
        return np.broadcast_to(np.asarray(value(mag, size), dtype=float), mag.shape)
    return np.full(mag.shape, float(value))


def synthetic_cube(
    n_galaxies: int = 20000,
    seed: int = 0,
    m=0.0,
    c=0.0,
    noise=0.1,
    e_err_scale=1.0,
    chunk: int | None = None,
    methods=METHODS,
    sigma_e: float = SIGMA_SN,
    shear_sigma: float = SHEAR_SIGMA,
    mag_range=(20.0, 25.2),
    log_size_mean: float = -0.5,
    log_size_sigma: float = 0.3,
    flag_fraction: float = 0.0,
    stamps: bool = False,
) -> xr.Dataset:
    """A cube following the schema of docs/cube.md (no fit chains), with known biases.

    Truth: mag uniform in ``mag_range`` (AB mag); log10(size/arcsec) ~ N(log_size_mean,
    log_size_sigma) clipped to [0.03", 5"]; sersic_n uniform 0.5..4; e_true with per-component
    rms ``sigma_e`` (Gaussian components, redrawn until |e| < 0.95); g_true ~ N(0, shear_sigma)
    per component; e_lensed by the complex lensing formula.
    Estimates per method D: e = e_true + (1 + m) g + c + N(0, noise) per component;
    e_err = e_err_scale * noise (the "fitter's" error, mis-scaled when e_err_scale != 1);
    s2n = 20 (0.2 / noise) 10^(-0.4 (mag - 24.5)) (catcomb: sqrt(s2n_L^2 + s2n_E^2));
    fit_flags: 0, except a random ``flag_fraction`` set to 1 with e = NaN.
    m, c, noise, e_err_scale: scalars, callables f(mag, size) -> per-galaxy arrays (e.g.
    piecewise constant on a calibration grid), or dicts of those per method.
    chunk: dask-chunk the galaxy axis. stamps: add small lazy ``image_*``/``weight_*`` variables.
    """
    rng = np.random.default_rng(seed)
    n = int(n_galaxies)
    mag = rng.uniform(mag_range[0], mag_range[1], n)
    size = np.clip(10 ** rng.normal(log_size_mean, log_size_sigma, n), 0.03, 5.0)
    sersic_n = rng.uniform(0.5, 4.0, n)
    e_true = rng.normal(0.0, sigma_e, (n, 2))
    while True:
        bad = np.hypot(e_true[:, 0], e_true[:, 1]) >= 0.95
        if not bad.any():
            break
        e_true[bad] = rng.normal(0.0, sigma_e, (int(bad.sum()), 2))
    g = rng.normal(0.0, shear_sigma, (n, 2))
    ec = e_true[:, 0] + 1j * e_true[:, 1]
    gc = g[:, 0] + 1j * g[:, 1]
    el = (ec + gc) / (1 + np.conj(gc) * ec)
    e_lensed = np.stack([el.real, el.imag], axis=1)

    k = len(methods)
    e = np.empty((n, k, 2))
    e_err = np.empty((n, k))
    s2n = np.empty((n, k))
    flags = np.zeros((n, k), dtype=np.int32)
    depth = 10 ** (-0.4 * (mag - 24.5))  # S/N ~ 20 at m = 24.5 for noise 0.2
    for i, meth in enumerate(methods):
        mi, ci, si = (_per_method(v, meth, mag, size) for v in (m, c, noise))
        scale = _per_method(e_err_scale, meth, mag, size)
        e[:, i, :] = e_true + (1 + mi)[:, None] * g + ci[:, None] + si[:, None] * rng.normal(size=(n, 2))
        e_err[:, i] = scale * si
        s2n[:, i] = 20.0 * depth * 0.2 / np.maximum(si, 1e-3)
        if flag_fraction > 0:
            f = rng.random(n) < flag_fraction
            flags[f, i] = 1
            e[f, i, :] = np.nan
    if "catcomb" in methods and "lsst" in methods and "euclid" in methods:
        il, ie, icc = (list(methods).index(x) for x in ("lsst", "euclid", "catcomb"))
        s2n[:, icc] = np.hypot(s2n[:, il], s2n[:, ie])

    gal = ("galaxy",)
    gm = ("galaxy", "method")
    gc_ = ("galaxy", "component")
    ds = xr.Dataset(
        {
            "mag": (gal, mag, {"units": "mag", "long_name": "true F814W AB magnitude"}),
            "size": (gal, size, {"units": "arcsec", "long_name": "true half-light radius along the major axis"}),
            "sersic_n": (gal, sersic_n, {"units": "1", "long_name": "true Sersic index"}),
            "source_id": (gal, rng.integers(0, 58074, n), {"units": "1", "long_name": "input catalogue row"}),
            "e_true": (gc_, e_true, {"units": "1", "long_name": "intrinsic ellipticity"}),
            "g_true": (gc_, g, {"units": "1", "long_name": "applied reduced shear"}),
            "e_lensed": (gc_, e_lensed, {"units": "1", "long_name": "lensed ellipticity"}),
            "e": (gm + ("component",), e, {"units": "1", "long_name": "estimated ellipticity"}),
            "e_err": (gm, e_err, {"units": "1", "long_name": "fitter's ellipticity error Delta_e"}),
            "s2n": (gm, s2n, {"units": "1", "long_name": "signal-to-noise of the fit"}),
            "fit_flags": (gm, flags, {"units": "1", "long_name": "fit status bits (0 = good)"}),
        },
        coords={
            "galaxy": ("galaxy", np.arange(n), {"units": "1", "long_name": "galaxy index"}),
            "method": ("method", list(methods), {"units": "1", "long_name": "shape measurement method"}),
            "component": ("component", [1, 2], {"units": "1", "long_name": "ellipticity component"}),
        },
        attrs={"seed": int(seed), "synthetic": 1, "config": "{}"},
    )
    if stamps:
        ds = ds.assign(poison_stamps(n, chunk or n))
    if chunk:
        ds = ds.chunk({"galaxy": int(chunk)})
    return ds


def _explode(block):
    raise AssertionError("a stamp variable was computed")


def poison_stamps(n_galaxies: int, chunk: int, shapes=(("lsst", 32), ("euclid", 64))) -> dict:
    """Lazy ``image_*``/``weight_*`` DataArrays that raise AssertionError if ever computed."""
    import dask.array as da

    out = {}
    for survey, npix in shapes:
        dims = ("galaxy", f"{survey}_y", f"{survey}_x")
        for kind in ("image", "weight"):
            arr = da.zeros((n_galaxies, npix, npix), chunks=(chunk, npix, npix), dtype="f4")
            arr = arr.map_blocks(_explode, dtype="f4")
            out[f"{kind}_{survey}"] = xr.DataArray(
                arr, dims=dims, attrs={"units": "1", "long_name": f"{survey} {kind} (poisoned)"}
            )
    return out


@contextlib.contextmanager
def raise_if_dask_computes(max_computes: int = 0):
    """Raise if dask computes more than ``max_computes`` times inside the block (as flox's)."""
    import dask

    count = {"n": 0}

    def scheduler(dsk, keys, **kwargs):
        count["n"] += 1
        if count["n"] > max_computes:
            raise RuntimeError(f"too many dask computations: {count['n']} > {max_computes}")
        return dask.get(dsk, keys, **kwargs)

    with dask.config.set(scheduler=scheduler):
        yield


def assert_stores_equal(a, b, ignore=("compute_seconds", "done_at")):
    """Assert two stores hold the same variables with identical values (the timing
    bookkeeping ignored): what a resumed, repaired or distributed run must end as."""
    from shapecube.store.group import open_cube

    da, db = open_cube(a).drop_vars(list(ignore)).compute(), open_cube(b).drop_vars(list(ignore)).compute()
    assert set(da.variables) == set(db.variables), set(da.variables) ^ set(db.variables)
    for v in da.variables:
        np.testing.assert_array_equal(da[v].values, db[v].values, err_msg=v)
