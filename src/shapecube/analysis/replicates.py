"""Counter-based Poisson(1) bootstrap replicate weights (pure numba, no xarray).

A replicate's weight of an entry is the Poisson(1) inverse CDF of a splitmix64 hash of (seed,
replicate, entry id), so any chunk of the cube draws the same weights independently of the
others and of the chunking: the calibration's bootstrap (``shapecube.analysis.calibration``, docs/
decisions.md#calibration) sums them per shear bin chunk by chunk. splitmix64: Steele, Lea &
Flood (2014), "Fast splittable pseudorandom number generators", OOPSLA.
"""

from __future__ import annotations

from math import exp, factorial

import numpy as np
from numba import njit

__all__ = ["replicate_weights", "bootstrap_group_sums"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


@njit(cache=True, nogil=True)
def _splitmix64(x):
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


#: Poisson(1) inverse CDF on a 64-bit uniform z: the weight is the number of thresholds
#: floor(P(X <= j) 2^64), j = 0, 1, ..., that z reaches (P(X > 19) < 2^-64).
_POISSON_T = np.array([min(int(sum(exp(-1.0) / factorial(i) for i in range(j + 1)) * 2.0**64), 2**64 - 1)
                       for j in range(20)], dtype=np.uint64)
# the same by the top 16 bits of z, 255 where a threshold falls inside that 2^48-wide slice
_lo16 = np.arange(65536, dtype=np.uint64) << np.uint64(48)
_POISSON_TOP = np.where(np.searchsorted(_POISSON_T, _lo16, side="right")
                        == np.searchsorted(_POISSON_T, _lo16 | np.uint64(2**48 - 1), side="right"),
                        np.searchsorted(_POISSON_T, _lo16, side="right"), 255).astype(np.uint8)
del _lo16


@njit(cache=True, nogil=True)
def _poisson1(z):
    p = _POISSON_TOP[z >> np.uint64(48)]
    if p == 255:
        p = 0
        while p < 20 and z >= _POISSON_T[p]:
            p += 1
    return p


@njit(cache=True, nogil=True)
def _replicate_bases(n_bootstrap, seed):
    bases = np.empty(n_bootstrap, dtype=np.uint64)
    for b in range(n_bootstrap):
        bases[b] = _splitmix64(np.uint64(seed) * np.uint64(1000003) + np.uint64(b))
    return bases


@njit(cache=True, nogil=True)
def replicate_weights(entry_ids, n_bootstrap, seed):
    """Poisson(1) bootstrap weight of each entry in each replicate, (n, n_bootstrap) uint8.

    Counter-based: the weight of entry ``i`` (``2 * galaxy + component - 1``) in replicate
    ``b`` is the Poisson(1) inverse CDF of z = splitmix64(splitmix64(seed * 1000003 + b) + i),
    a function of (seed, replicate, entry) alone, so any chunk of galaxies draws its own weights
    independently and the same seed gives the same weights whatever the chunking."""
    bases = _replicate_bases(n_bootstrap, seed)
    out = np.empty((entry_ids.size, n_bootstrap), dtype=np.uint8)
    for i in range(entry_ids.size):
        for b in range(n_bootstrap):
            out[i, b] = _poisson1(_splitmix64(bases[b] + np.uint64(entry_ids[i])))
    return out


#: counter offset between the copies of an entry counted more than once (copy 0 is the entry's
#: own counter, so frequency weights of 1 give exactly the weights of ``replicate_weights``)
COPY_STRIDE = np.uint64(1 << 40)


@njit(cache=True, nogil=True)
def bootstrap_group_sums(group_idx, entry_ids, counts, values, n_groups, n_bootstrap, seed):
    """Per group and replicate, the sums of the replicate weights and of weight * values.

    group_idx: (N,) group of each entry (outside [0, n_groups): left out); entry_ids: (N,) its
    counter (:func:`replicate_weights`); counts: (N,) its frequency weight c (an entry drawn c
    times by an outer resampling, 0: left out); values: (N, Q), per copy. An entry of count c
    gets the weight P = P_0 + ... + P_{c-1} ~ Poisson(c), one Poisson(1) per copy (copy k on
    counter id + k * COPY_STRIDE): the bootstrap of the c copies as c entries, not c * P_0,
    whose variance c^2 would inflate a frequency-weighted replicate's spread.
    Returns (n_bootstrap, 1 + Q, n_groups): row 0 the sum of the weights P (the replicate's
    number of entries), rows 1.. sum(P values). The same as ``replicate_weights`` multiplied and
    summed per group (for counts of 1), without the (N, n_bootstrap, Q) product: the entries
    are sorted by group and each group's replicates accumulated in cache. Chunks of entries give
    partial sums that add up (flox's combine).
    """
    n, q_cols = values.shape
    start = np.zeros(n_groups + 1, dtype=np.int64)
    for i in range(n):
        g = group_idx[i]
        if g >= 0 and g < n_groups and counts[i] > 0:
            start[g + 1] += 1
    for g in range(n_groups):
        start[g + 1] += start[g]
    fill = start[:-1].copy()
    vals = np.empty((start[n_groups], q_cols))
    ids = np.empty(start[n_groups], dtype=np.uint64)
    cnt = np.empty(start[n_groups], dtype=np.int64)
    for i in range(n):
        g = group_idx[i]
        if g >= 0 and g < n_groups and counts[i] > 0:
            j = fill[g]
            fill[g] += 1
            ids[j] = np.uint64(entry_ids[i])
            cnt[j] = counts[i]
            for q in range(q_cols):
                vals[j, q] = values[i, q]
    bases = _replicate_bases(n_bootstrap, seed)
    out = np.zeros((n_bootstrap, q_cols + 1, n_groups))
    acc = np.empty((n_bootstrap, q_cols + 1))
    for g in range(n_groups):
        acc[:] = 0.0
        for j in range(start[g], start[g + 1]):
            idj = ids[j]
            for b in range(n_bootstrap):
                p = 0.0
                for k in range(cnt[j]):
                    p += np.float64(_poisson1(_splitmix64(bases[b] + idj + np.uint64(k) * COPY_STRIDE)))
                acc[b, 0] += p
                for q in range(q_cols):
                    acc[b, q + 1] += p * vals[j, q]
        for b in range(n_bootstrap):
            for q in range(q_cols + 1):
                out[b, q, g] = acc[b, q]
    return out
