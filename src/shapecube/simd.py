"""Opt-in 512-bit vectors for the numba kernels (``SHAPECUBE_SIMD_WIDTH=512``).

LLVM's tuning for recent Intel CPUs (Skylake-X to Emerald Rapids) prefers 256-bit vectors even
where AVX-512 exists, and numba has no per-function vector width. With
``SHAPECUBE_SIMD_WIDTH=512`` in the environment, importing shapecube (whose first import is
this module) sets numba's
``NUMBA_CPU_FEATURES`` to the host's features plus ``-prefer-256-bit``, so every numba
function of the process may use 512-bit vectors (measured in benchmarks/RESULTS.md, "Issue 12",
step 3). Clean fallback, nothing changed, when: the variable is unset or not "512"; the CPU
has no AVX-512F; the user already set ``NUMBA_CPU_FEATURES`` or ``NUMBA_CPU_NAME``; or numba
was imported before shapecube (its code generator may already exist, so the setting could
apply to some functions only). Numba's on-disk cache is keyed by the CPU features, so the two
builds never mix. Results are reproducible for a given seed and setting on a given machine;
between the settings they differ in the last bits (other summation orders in the reductions).
"""

from __future__ import annotations

import os
import sys

__all__ = ["numba_cpu_features", "select_simd_width"]

ENV = "SHAPECUBE_SIMD_WIDTH"


def numba_cpu_features(width: str | None, host_features: str, env: dict, numba_imported: bool):
    """The ``NUMBA_CPU_FEATURES`` value to set for the requested ``width`` ("512" or anything
    else), or None to leave numba's default."""
    if width != "512" or numba_imported:
        return None
    if env.get("NUMBA_CPU_FEATURES") or env.get("NUMBA_CPU_NAME"):
        return None
    feats = host_features.split(",")
    if "+avx512f" not in feats:
        return None
    return ",".join([f for f in feats if f not in ("+prefer-256-bit", "-prefer-256-bit")] + ["-prefer-256-bit"])


def select_simd_width() -> str | None:
    """Apply ``SHAPECUBE_SIMD_WIDTH`` (see the module docstring); returns the features set."""
    width = os.environ.get(ENV)
    if width != "512":
        return None
    from llvmlite import binding

    feats = numba_cpu_features(width, binding.get_host_cpu_features().flatten(), os.environ,
                               "numba" in sys.modules)
    if feats is not None:
        os.environ["NUMBA_CPU_FEATURES"] = feats
    return feats


select_simd_width()  # at import, i.e. when shapecube is first imported
