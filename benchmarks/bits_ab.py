"""Bit-for-bit A/B of two shapecube versions' fit numbers (not a test).

    PYTHONPATH=<old src> python benchmarks/bits_ab.py old.npz
    PYTHONPATH=<new src> python benchmarks/bits_ab.py new.npz
    python benchmarks/bits_ab.py --compare old.npz new.npz

Saves, for LSST, Euclid and joint noisy stamps (``tests/fit/test_gmix.random_stamps``, per-pixel
and one weight): 300 log-posteriors exact and at tol = 1e-3 (20 of them through the row
kernel), the model image and the residuals at the truth; and a joint ``fit_one`` (LM + 40 + 30
steps of 20 walkers) with each sampler (emcee, stretch, stretch-da): its LM point and chain.
``--compare`` names the arrays that differ in any bit.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "fit"))

TRUTH = np.array([0.03, -0.02, 0.2, 0.1, 0.25, 3.0])


def numbers() -> dict:
    """The arrays compared (module docstring), by name."""
    from test_gmix import random_stamps, stampset_of  # tests/fit/

    from shapecube.fit.batch import fit_one
    from shapecube.fit.config import FitConfig
    from shapecube.sim.survey import EUCLID, LSST

    out = {}
    for name, surv in {"lsst": [LSST], "euclid": [EUCLID], "joint": [LSST, EUCLID]}.items():
        for ow in (False, True):
            rng = np.random.default_rng(7)
            ss = stampset_of(random_stamps(rng, surv, TRUTH, ow))
            pars = TRUTH + rng.normal(0, 1, (300, 6)) * np.array([0.1, 0.1, 0.3, 0.3, 0.2, 1.0])
            pars[:20, 3] = 0.97  # |rho| > RHO_MAX: the row kernel
            key = f"{name}_{int(ow)}"
            out[key + "_lp0"] = ss.log_posterior(pars)
            out[key + "_lp3"] = ss.log_posterior(pars, tol=1e-3)
            out[key + "_img"] = ss.model_flat(TRUTH)
            out[key + "_res"] = ss.residuals(TRUTH)
    for sampler in ("emcee", "stretch", "stretch-da"):
        cfg = FitConfig(nburn=40, nsteps=30, nwalkers=20, sampler=sampler)
        rng = np.random.default_rng(1)
        ims, wts = {}, {}
        for k, s in (("lsst", LSST), ("euclid", EUCLID)):
            d, w, _, _ = random_stamps(rng, [s], TRUTH, True)[0]
            ims[k], wts[k] = d, w
        r = fit_one(ims, wts, (0.2, 0.1), 5, 42, "jointpix", cfg, return_chain=True)
        out["chain_" + sampler] = r["chain"]
        out["lm_" + sampler] = r["lm_params"]
    return out


def compare(a_path, b_path):
    a, b = np.load(a_path), np.load(b_path)
    bad = [k for k in a.files if not np.array_equal(a[k], b[k], equal_nan=True)]
    print(f"{len(a.files) - len(bad)} of {len(a.files)} arrays identical; differing: {bad}")


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--compare":
        compare(sys.argv[2], sys.argv[3])
    else:
        out = numbers()
        np.savez(sys.argv[1], **out)
        print("saved", len(out))
