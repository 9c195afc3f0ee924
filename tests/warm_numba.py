"""Compile shapecube's numba kernels once, into their on-disk caches, before the test workers
start (tests/conftest.py runs ``python tests/warm_numba.py fit`` and ``... analysis`` side by side
in the pytest-xdist controller): on a fresh clone every worker would otherwise compile the same
kernels at the same time (~85 CPU-seconds each, measured on 2 cores). Nothing is asserted here;
the tests that use the kernels check them."""

import sys

import numpy as np


def fit():
    import shapecube as sc
    from shapecube.fit.psf import fit_psf_mixture

    cheap = dict(nwalkers=12, nburn=2, nsteps=2, thin=1)
    for sampler in ("emcee", "stretch", "stretch-da"):
        sc.simulate(2, seed=1, chunk=2).shapecube.fit(config=sc.FitConfig(sampler=sampler, **cheap)).compute()
    fit_psf_mixture(np.outer(np.hanning(16), np.hanning(16)) + 1e-3, 0.1, 2)
    from shapecube.fit.multi import fit_group

    blobs = {n: np.outer(np.hanning(m), np.hanning(m)) + 1e-3 for n, m in (("lsst", 32), ("euclid", 64))}
    for sampler in ("emcee", "stretch"):  # the group fits' kernels (stretch-da runs as stretch there)
        fit_group(blobs, {n: np.ones_like(b) for n, b in blobs.items()}, None, None, [[0.0, 0.0], [0.5, 0.0]],
                  sc.FitConfig(sampler=sampler, **cheap))


def analysis():
    from shapecube.testing import synthetic_cube

    ds = synthetic_cube(3000, seed=1, noise=0.1, chunk=1000)
    cal = ds.shapecube.calibrate()
    ds.shapecube.with_delta_e(cal).shapecube.neff()


if __name__ == "__main__":
    {"fit": fit, "analysis": analysis}[sys.argv[1]]()
