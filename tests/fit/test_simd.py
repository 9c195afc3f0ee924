"""The opt-in 512-bit vector setting and its fallbacks (no timing)."""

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
