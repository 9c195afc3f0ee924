"""Convergence checks of the MCMC fits (paper 2.2; docs/decisions.md#convergence): Gelman-Rubin R.

:func:`gelman_rubin_statistic` is pure numpy. :func:`gelman_rubin` is the driver: it fits the
first galaxies of a simulated cube ``repeats`` times from different walker starts
(``FitConfig.repeat``) and compares the repeats.

Formula (Gelman & Rubin 1992, the potential scale reduction factor, without the Student-t
degrees-of-freedom correction): for m chains of n samples,
W = mean of the within-chain variances (ddof = 1), B/n = variance of the chain means (ddof = 1),
V = (n - 1)/n W + (1 + 1/m) B/n, R = sqrt(V / W).
Chains of one distribution give R -> 1 (R - 1 ~ 1/(m n) for independent samples); chains that
do not overlap give R >> 1.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from shapecube.errors import ConfigError, CubeError
from shapecube.schema import run_seed

__all__ = ["E_PARAMS", "gelman_rubin", "gelman_rubin_statistic"]

#: Positions of e1, e2 in the fit parameter vector (c1, c2, e1, e2, T, F).
E_PARAMS = (2, 3)


def gelman_rubin_statistic(chains, axis_chain: int = 0, axis_sample: int = 1):
    """Gelman-Rubin potential scale reduction R of ``chains``.

    chains: array of shape (n_chains, n_samples[, ...]); any trailing axes (parameters,
    galaxies) are kept. Needs at least 2 chains of at least 2 samples. Returns R with the
    chain and sample axes removed (NaN where the within-chain variance is zero).
    """
    x = np.asarray(chains, dtype=float)
    x = np.moveaxis(x, (axis_chain, axis_sample), (0, 1))
    m, n = x.shape[:2]
    if m < 2 or n < 2:
        raise ConfigError(f"Gelman-Rubin needs >= 2 chains of >= 2 samples, got shape {x.shape}")
    means = x.mean(axis=1)
    w = x.var(axis=1, ddof=1).mean(axis=0)
    b_over_n = means.var(axis=0, ddof=1)
    v = (n - 1) / n * w + (1 + 1 / m) * b_over_n
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.where(w > 0, v / w, np.nan))


def _pooled(chain, nsteps=None):
    """(n_gal, steps, walkers, n_par) -> (n_gal, samples, n_par): the post-burn-in samples of all
    walkers pooled (the last ``nsteps`` steps if the chain is longer)."""
    chain = np.asarray(chain, dtype=float)
    if nsteps is not None and chain.shape[1] > nsteps:
        chain = chain[:, -nsteps:]
    return chain.reshape(chain.shape[0], -1, chain.shape[-1])


def gelman_rubin(
    cube: xr.Dataset,
    galaxies: int = 1024,
    repeats: int = 32,
    config=None,
    methods=("lsst", "euclid", "jointpix"),
    seed=None,
) -> xr.Dataset:
    """Gelman-Rubin R per galaxy and method from ``repeats`` independent fits (docs/decisions.md#convergence).

    cube: a simulated cube with ``image_lsst``, ``weight_lsst``, ``image_euclid``,
    ``weight_euclid`` and ``e_lensed``; its first ``galaxies`` galaxies are fitted ``repeats``
    times with ``shapecube.fit.fit_galaxies(..., config=config.replace(repeat=r),
    return_chains=True)``; each repeat's post-burn-in samples, pooled over walkers, form one
    chain. Decision: R is computed for e1 and e2 separately (``R_e``, over ``component``) and
    ``R`` is the larger of the two, the conservative choice.
    Returns a Dataset with R (galaxy, method), R_e (galaxy, method, component) and the summary
    ``R_mean``, ``R_median``, ``R_p95`` (method); paper: all within 1% of unity.
    """
    from shapecube.fit import batch as _fit  # the fitting engine (shapecube.fit)

    needed = ["image_lsst", "weight_lsst", "image_euclid", "weight_euclid", "e_lensed"]
    missing = [v for v in needed if v not in cube.variables]
    if missing:
        raise CubeError(f"the cube lacks {', '.join(repr(v) for v in missing)} for the Gelman-Rubin check")
    if repeats < 2:
        raise ConfigError(f"repeats must be at least 2, not {repeats}")
    n = min(int(galaxies), cube.sizes["galaxy"])
    sub = cube[needed].isel(galaxy=slice(0, n)).compute()
    images = {"lsst": sub["image_lsst"].values, "euclid": sub["image_euclid"].values}
    weights = {"lsst": sub["weight_lsst"].values, "euclid": sub["weight_euclid"].values}
    e_start = sub["e_lensed"].transpose("galaxy", "component").values
    galaxy_index = (sub["galaxy"].values if "galaxy" in sub.coords else np.arange(n)).astype(np.int64)
    if seed is None:
        seed = run_seed(cube.attrs, "gelman_rubin(): the cube")
    if config is None:
        config = _fit.FitConfig()
    nsteps = getattr(config, "nsteps", None)
    methods = list(methods)

    chains = {meth: [] for meth in methods}
    for r in range(repeats):
        res = _fit.fit_galaxies(images, weights, e_start, galaxy_index, seed,
                                config=config.replace(repeat=r), return_chains=True)
        for meth in methods:
            chains[meth].append(_pooled(res["chains"][meth], nsteps)[:, :, list(E_PARAMS)])
    r_e = np.stack(
        [gelman_rubin_statistic(np.stack(chains[meth]), 0, 2) for meth in methods], axis=1
    )  # (n, method, 2)
    r_max = r_e.max(axis=-1)
    ds = xr.Dataset(
        {
            "R_e": (("galaxy", "method", "component"), r_e,
                    {"units": "1", "long_name": "Gelman-Rubin R of e1, e2"}),
            "R": (("galaxy", "method"), r_max,
                  {"units": "1", "long_name": "Gelman-Rubin R, max over e1 and e2"}),
        },
        coords={"galaxy": galaxy_index, "method": methods, "component": [1, 2]},
        attrs={"repeats": int(repeats), "galaxies": int(n), "formula": "Gelman & Rubin 1992 PSRF, no df correction"},
    )
    ds["R_mean"] = ds["R"].mean("galaxy").assign_attrs(units="1", long_name="mean R")
    ds["R_median"] = ds["R"].median("galaxy").assign_attrs(units="1", long_name="median R")
    ds["R_p95"] = ds["R"].quantile(0.95, "galaxy").drop_vars("quantile").assign_attrs(
        units="1", long_name="95th percentile of R")
    return ds
