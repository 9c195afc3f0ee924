"""A fixed small run's store is bit-identical to the one recorded before the package's layout
changed (issue 19): one sha256 per variable (values, dtype, dims) and one over the store's attrs.

The digests in ``tests/store/data/store_digests.json`` were recorded by running this file as a
script (``python tests/store/test_store_digests.py --record``) on the flat layout's last commit; a
change that moves numbers on purpose records them again and says why in its commit. The MCMC's
moments differ between builds in their last bits (``BUILD_DEPENDENT``): ``--record-build`` adds
this machine's build to the file, and a build not recorded must agree with the recorded values
to ``BUILD_RTOL``.
"""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import xarray as xr

DIGESTS = Path(__file__).parent / "data" / "store_digests.json"
#: the run: small, two chunks, every method, short chains
RUN = ["--galaxies", "6", "--chunk", "3", "--walkers", "12", "--burn", "10", "--steps", "10", "--seed", "3",
       "--scheduler", "synchronous", "--no-progress"]
#: written per session, not part of the run's result; ``build`` (the id of the build that computed
#: each chunk) depends on the machine (CPU, vector width, numba/llvmlite versions), not on the run
VOLATILE = {"compute_seconds", "done_at", "build"}
#: root attributes that depend on the machine: ``builds`` (the fingerprints of the chunks' builds)
VOLATILE_ATTRS = {"builds"}
#: volatile variables added to the store after the digests were recorded: left out of its variable list too
ADDED_SINCE_RECORDING = {"build"}
#: variables added since, with digests recorded when they were added (issue 21: the PSF each
#: galaxy was drawn with): left out of the attrs' variable list, so the attrs digest stays the
#: recorded one; their own digests were added to the file beside the others
NEW_VARIABLES = {"psf_fwhm_lsst", "psf_fwhm_euclid", "psf_e_lsst", "psf_e_euclid"}
#: Survey fields added since (issue 21: the PSF profiles), all at their defaults in this run: left
#: out of the recorded simulation_config, so the attrs digest stays the recorded one
NEW_SURVEY_FIELDS = {"psf_profile", "psf_beta", "psf_lam_nm", "psf_diam_m", "psf_obscuration", "psf_nstruts",
                     "psf_jitter_fwhm", "psf_e1", "psf_e2", "psf_fwhm_scatter"}
#: FitConfig fields added since (issue 21: the PSF model, its star's S/N and the start; issue 22: the blend
#: fits), at their defaults (the exact Gaussian PSF, no star, the true start, no deblending) in this run: left
#: out of the recorded fit_config likewise
NEW_FIT_FIELDS = {"psf_ngauss", "psf_oversample", "psf_images", "psf_s2n", "start", "deblend", "detection"}
#: SimConfig fields added since (issue 21: the registration; issue 22: the scenes), at their defaults
#: (aligned frames, no error, isolated galaxies) in this run: left out of the recorded
#: simulation_config likewise; an aligned run of isolated galaxies records no registration or scene
#: variables (``schema.WCS_VARIABLES``, ``schema.SCENE_VARIABLES``), so there are no new digests
NEW_SIM_FIELDS = {"registration", "registration_error", "scene", "pair_separation", "field_density", "field_galaxies"}


def store_digests(path) -> dict:
    ds = xr.open_zarr(path, consolidated=False)
    out = {}
    for name in sorted(ds.variables):
        if name in VOLATILE:
            continue
        v = ds[name]
        values = np.asarray(v.values)
        h = hashlib.sha256(f"{values.dtype.str}|{v.dims}|{values.shape}".encode())
        h.update("\x00".join(map(str, values.ravel().tolist())).encode() if values.dtype.kind in "TUO" else values.tobytes())
        out[name] = h.hexdigest()
    # the machine-dependent record is left out of the attrs digest the same way as the variables:
    # the ``builds`` attribute, and ``build`` in the list of the store's variables (recorded before
    # stores had it); every other attribute must be unchanged
    attrs = {k: v for k, v in ds.attrs.items() if k not in VOLATILE_ATTRS}
    if "shapecube_variables" in attrs:
        attrs["shapecube_variables"] = [v for v in attrs["shapecube_variables"]
                                        if v not in ADDED_SINCE_RECORDING | NEW_VARIABLES]
    if "simulation_config" in attrs:
        config = json.loads(attrs["simulation_config"])
        for survey in ("lsst", "euclid"):
            config[survey] = {k: v for k, v in config[survey].items() if k not in NEW_SURVEY_FIELDS}
        config = {k: v for k, v in config.items() if k not in NEW_SIM_FIELDS}
        attrs["simulation_config"] = json.dumps(config, sort_keys=True)
    if "fit_config" in attrs:
        config = {k: v for k, v in json.loads(attrs["fit_config"]).items() if k not in NEW_FIT_FIELDS}
        attrs["fit_config"] = json.dumps(config, sort_keys=True)
    out["attrs"] = hashlib.sha256(json.dumps(attrs, sort_keys=True, default=str).encode()).hexdigest()
    return out


def _run(path):
    from shapecube.cli import main

    assert main(["run", "--store", str(path), *RUN]) == 0


#: the MCMC's posterior moments: their last bits depend on the build that computed them (CPU,
#: vector width, numba/llvmlite: docs/decisions.md#reproducibility), everything else does not
#: (the truth, the stamps, the LM point, the acceptance and the flags are bit-identical across
#: the builds recorded). Recorded per build (``BUILD_KEY``: {build id: {variable: digest}}) with
#: one build's values (``VALUES_KEY``): on a build not recorded they must agree to ``BUILD_RTOL``
BUILD_DEPENDENT = {"e", "e_err", "T", "T_err", "F", "F_err"}
BUILD_KEY, VALUES_KEY = "build_dependent_digests", "build_dependent_values"
BUILD_RTOL = 1e-9


def _build_of(path) -> str:
    from shapecube.simd import build_hex

    builds = set(np.asarray(xr.open_zarr(path, consolidated=False)["build"].values).tolist())
    assert len(builds) == 1, builds
    return build_hex(builds.pop())


def _values(path) -> dict:
    ds = xr.open_zarr(path, consolidated=False)
    return {k: np.asarray(ds[k].values).tolist() for k in sorted(BUILD_DEPENDENT)}


def test_fixed_run_is_bit_identical_to_the_recorded_store(tmp_path):
    path = tmp_path / "s.zarr"
    _run(path)
    recorded = json.loads(DIGESTS.read_text())
    per_build, values = recorded.pop(BUILD_KEY), recorded.pop(VALUES_KEY)
    got = store_digests(path)
    assert set(got) == set(recorded)
    changed = sorted(k for k in got if k not in BUILD_DEPENDENT and got[k] != recorded[k])
    assert not changed, f"variables whose bits changed: {changed}"
    mine = {k: got[k] for k in BUILD_DEPENDENT}
    builds = [{k: recorded[k] for k in BUILD_DEPENDENT}, *per_build.values()]  # the first recording's build, then the others
    if mine in builds:
        return
    # a build not recorded: the same numbers but for the last bits
    now = _values(path)
    for k in sorted(BUILD_DEPENDENT):
        np.testing.assert_allclose(np.array(now[k], dtype=float), np.array(values[k], dtype=float), rtol=BUILD_RTOL,
                                   atol=0, equal_nan=True, err_msg=f"{k} on build {_build_of(path)} (not recorded)")


if __name__ == "__main__" and {"--record", "--record-build"} & set(sys.argv):
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "s.zarr"
        _run(path)
        got = store_digests(path)
        if "--record" in sys.argv:  # everything anew (a change that moves numbers on purpose)
            out = {**got, BUILD_KEY: {_build_of(path): {k: got[k] for k in sorted(BUILD_DEPENDENT)}},
                   VALUES_KEY: _values(path)}
        else:  # this build's digests of the build-dependent variables added, nothing else touched
            out = json.loads(DIGESTS.read_text())
            assert all(got[k] == out[k] for k in got if k not in BUILD_DEPENDENT), "not a build difference"
            out.setdefault(BUILD_KEY, {})[_build_of(path)] = {k: got[k] for k in sorted(BUILD_DEPENDENT)}
            out.setdefault(VALUES_KEY, _values(path))
        DIGESTS.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
    print(f"recorded {DIGESTS}")
