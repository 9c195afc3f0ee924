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

``build_fingerprint()`` says which build this process's numba kernels are compiled for (what
decides their bits) and ``build_id`` hashes it; every chunk of a store records the id of the
build that computed it (docs/decisions.md, "Reproducibility").
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys

__all__ = ["numba_cpu_features", "select_simd_width", "build_fingerprint", "build_id", "build_hex",
           "describe_build", "NOTABLE_FEATURES"]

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


#: the CPU features named in a fingerprint (the full feature string is kept as its sha)
NOTABLE_FEATURES = ("avx2", "avx512f", "fma", "prefer-256-bit")


def _feature_summary(features: str) -> dict:
    flags = {f[1:]: f[0] for f in features.split(",") if f[:1] in "+-" and len(f) > 1}
    out = {name: flags.get(name) == "+" for name in ("avx2", "avx512f", "fma")}
    out["prefer-256-bit"] = flags.get("prefer-256-bit")  # "+", "-" or None (the CPU's own tuning)
    return out


def build_fingerprint() -> dict:
    """What decides the bits of this process's numba kernels (their fastmath 'reassoc' sums are
    vectorised to the build's width), as numba itself sees it:

    - ``cpu``: the CPU name numba compiles for (``NUMBA_CPU_NAME`` or LLVM's host CPU name; it also
      selects LLVM's tuning, e.g. 256-bit vectors on Intel's AVX-512 CPUs);
    - ``features_sha``: a short sha256 of the feature string numba compiles for
      (``NUMBA_CPU_FEATURES``, or the host's features as numba reads them, ``NUMBA_ENABLE_AVX``
      included), and ``features``: the notable ones (avx2, avx512f, fma: True/False;
      prefer-256-bit: "+", "-" or None);
    - ``vector_width``: the effective setting, "512" where the features ask for 512-bit vectors
      (``SHAPECUBE_SIMD_WIDTH=512`` applied, or ``-prefer-256-bit`` set by hand), else "default";
      the environment variable itself is not recorded, since where it falls back (no AVX-512F,
      numba imported first...) it changes nothing;
    - ``numba``, ``llvmlite``, ``llvm``: the versions that generate the code;
    - ``opt``, ``loop_vectorize``, ``slp_vectorize``: numba's code-generation settings
      (``NUMBA_OPT``, ``NUMBA_LOOP_VECTORIZE``, ``NUMBA_SLP_VECTORIZE``);
    - ``arch``: the machine (``platform.machine()``).

    Not included, on purpose: numpy (numba compiles its own versions of the numpy functions the
    kernels call), scipy, GalSim, emcee and shapecube's version, and the operating system's libm
    (none of them is part of the kernels' code generation; docs/decisions.md says what is not
    guaranteed across them). Importing numba here is what makes the answer exact (it is imported
    by every shapecube worker anyway); this module itself imports nothing heavy."""
    import llvmlite
    import llvmlite.binding as ll
    import numba
    from numba.core import codegen, config

    cpu = config.CPU_NAME or ll.get_host_cpu_name()
    features = config.CPU_FEATURES if config.CPU_FEATURES is not None else codegen.get_host_cpu_features()
    notable = _feature_summary(features)
    return {
        "arch": platform.machine(),
        "cpu": cpu,
        "features_sha": hashlib.sha256(features.encode()).hexdigest()[:12],
        "features": notable,
        "vector_width": "512" if notable["avx512f"] and notable["prefer-256-bit"] == "-" else "default",
        "numba": numba.__version__,
        "llvmlite": llvmlite.__version__,
        "llvm": ".".join(map(str, ll.llvm_version_info)),
        "opt": int(config.OPT),
        "loop_vectorize": int(config.LOOP_VECTORIZE),
        "slp_vectorize": int(config.SLP_VECTORIZE),
    }


def build_id(fp: dict) -> int:
    """A stable 63-bit id of a fingerprint (the first 8 bytes of the sha256 of its canonical
    JSON, top bit cleared): fits an int64 variable; never 0 (0 marks "not recorded")."""
    text = json.dumps(fp, sort_keys=True, separators=(",", ":"))
    value = int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big") & (2**63 - 1)
    return value or 1


def build_hex(bid: int) -> str:
    """The id as 16 hex digits (the keys of a store's ``builds`` attribute)."""
    return f"{int(bid):016x}"


#: Intel AVX-512 CPUs for which LLVM's tuning prefers 256-bit vectors (benchmarks/RESULTS.md, "Issue 12")
_PREFER_256_CPUS = ("skylake-avx512", "cascadelake", "cooperlake", "cannonlake", "icelake", "tigerlake",
                    "rocketlake", "sapphirerapids", "emeraldrapids", "graniterapids")


def describe_build(fp: dict | None) -> str:
    """A fingerprint in words: "x86_64 skylake-avx512, 256-bit vectors, numba 0.62.1, llvmlite 0.45.0"."""
    if not fp:
        return "fingerprint not recorded"
    feats = fp.get("features") or {}
    if fp.get("vector_width") == "512":
        width = "512-bit vectors"
    elif feats.get("avx512f") and feats.get("prefer-256-bit") is None \
            and not str(fp.get("cpu", "")).startswith(_PREFER_256_CPUS):
        width = "AVX-512, LLVM's default vector width"
    elif feats.get("avx2"):
        width = "256-bit vectors"
    else:
        width = "no AVX2"
    extra = [] if fp.get("opt", 3) == 3 and fp.get("loop_vectorize", 1) == 1 and fp.get("slp_vectorize", 0) == 0 \
        else [f"NUMBA_OPT={fp.get('opt')} loop/slp vectorize {fp.get('loop_vectorize')}/{fp.get('slp_vectorize')}"]
    return ", ".join([f"{fp.get('arch', '?')} {fp.get('cpu', '?')}", width, f"numba {fp.get('numba', '?')}",
                      f"llvmlite {fp.get('llvmlite', '?')}", f"features {fp.get('features_sha', '?')}"] + extra)


select_simd_width()  # at import, i.e. when shapecube is first imported
