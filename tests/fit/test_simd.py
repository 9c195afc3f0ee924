"""The opt-in 512-bit vector setting and its fallbacks (no timing)."""

from pathlib import Path

import pytest

from shapecube.simd import numba_cpu_features

HOST = "+64bit,+avx,+avx2,+avx512f,+avx512bw,+fma"


def test_512_sets_host_features_without_prefer_256():
    f = numba_cpu_features("512", HOST, {}, numba_imported=False)
    assert f.split(",")[:-1] == HOST.split(",")
    assert f.endswith(",-prefer-256-bit")


def test_fallbacks_leave_numba_default():
    assert numba_cpu_features(None, HOST, {}, False) is None
    assert numba_cpu_features("256", HOST, {}, False) is None
    assert numba_cpu_features("512", HOST, {}, numba_imported=True) is None
    assert numba_cpu_features("512", HOST, {"NUMBA_CPU_FEATURES": "+avx2"}, False) is None
    assert numba_cpu_features("512", HOST, {"NUMBA_CPU_NAME": "generic"}, False) is None
    assert numba_cpu_features("512", "+64bit,+avx,+avx2,+fma", {}, False) is None  # no AVX-512


# -- reproducibility across vector widths (issue 20; docs/decisions.md#reproducibility) --------

#: a small fixed computation through the numba kernels: log-posteriors of a batch (exact and
#: truncated: column kernel, row kernel where it falls back, truncation cuts), the model images
#: and residuals (row kernel); prints one sha256 over all the output bits
_FIXED = """
import hashlib
import numpy as np
import shapecube  # noqa: F401  (applies SHAPECUBE_SIMD_WIDTH before numba is imported)
from shapecube.fit.gmix.stamps import StampSet
import sys
sys.path.insert(0, sys.argv[1])  # tests/fit/: the numpy reference renderer
from gmix_reference import model_image_reference
from shapecube.fit.gmix.models import psf_variance

rng = np.random.default_rng(7)
truth = np.array([0.05, -0.03, 0.25, -0.15, 0.6, 8.0])
ims, wts = [], []
for n, h, ps in ((31, 0.2, 0.3), (63, 0.1, 0.08)):
    m = model_image_reference(truth, (n, n), h, psf_variance(ps, h))
    sig = m.max() / 15
    ims.append(m + rng.normal(0, sig, m.shape))
    wts.append(np.full(m.shape, sig ** -2) * np.where(rng.random(m.shape) < 0.05, 0.5, 1.0))
ims.append(ims[0])
wts.append(np.full(ims[0].shape, 3.0))  # one weight: the column kernel's weight-free sum
ss = StampSet(ims, wts, [0.2, 0.1, 0.2], [0.3, 0.08, 0.3])
pars = truth + rng.normal(0, 1, (64, 6)) * np.array([0.05, 0.05, 0.3, 0.3, 0.1, 0.5])
pars[:, 4] = np.abs(pars[:, 4])
h = hashlib.sha256()
for tol in (0.0, 1e-3):
    h.update(ss.log_posterior(pars, tol).tobytes())
h.update(ss.residuals(truth).tobytes())
print(h.hexdigest())
"""


def _host_features():
    from llvmlite import binding

    return set(binding.get_host_cpu_features().flatten().split(","))


@pytest.mark.slow  # ~30 s: two fresh compiles; a strict xfail that documents a choice
@pytest.mark.xfail(strict=True, reason="the kernels keep fastmath 'reassoc' (issue 20 item 3, option B): "
                   "sums differ in the last bits between vector widths; docs/decisions.md#reproducibility")
def test_kernels_bit_identical_across_vector_widths(tmp_path):
    """The same computation compiled for two vector widths gives the same bits: numba's
    default for this CPU (256-bit vectors, LLVM's preference on AVX-512 Intel CPUs) and 512-bit
    vectors (SHAPECUBE_SIMD_WIDTH=512), each in its own process with its own fresh numba cache
    (so each compiles its own machine code); skipped on CPUs without AVX-512. Fails (strict
    xfail) while the kernels let LLVM reassociate sums: the vectoriser then splits a sum into
    as many partial sums as its vectors have lanes. Passed at the commit that removed
    'reassoc' (option A, measured 12-20% slower MCMC kernel and reverted: benchmarks/RESULTS.md,
    "Named kernel arguments (issue 19)"); a change that makes it pass drops the xfail."""
    import os
    import subprocess
    import sys

    if "+avx512f" not in _host_features():
        pytest.skip("this CPU has no AVX-512: no second vector width to compare")
    settings = {"default": {}, "512-bit": {"SHAPECUBE_SIMD_WIDTH": "512"}}
    procs = {}
    for name, extra in settings.items():
        env = {k: v for k, v in os.environ.items()
               if k not in ("SHAPECUBE_SIMD_WIDTH", "NUMBA_CPU_NAME", "NUMBA_CPU_FEATURES")}
        env.update(extra, NUMBA_CACHE_DIR=str(tmp_path / name), NUMBA_NUM_THREADS="1")
        procs[name] = subprocess.Popen([sys.executable, "-c", _FIXED, str(Path(__file__).parent)], env=env, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True)
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=300)
        assert p.returncode == 0, stderr
        out[name] = stdout.strip().splitlines()[-1]
    assert len(set(out.values())) == 1, out
