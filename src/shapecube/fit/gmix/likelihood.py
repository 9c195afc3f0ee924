"""numba kernels: batched log-posteriors, ``logpost_batch`` (log prior + log likelihood
of many parameter vectors), with its two stamp kernels and the truncation that the MCMC uses.

Likelihood: log L = -1/2 sum_stamps sum_pixels w (d - m)^2, written as sum(w d^2) +
sum_{model>0} w m (m - 2 d), so pixels where the model is negligible cost nothing. The prior is
``prior.log_prior_nb`` (``prior.Prior``, docs/decisions.md#priors); -inf outside its support.

Speed (see benchmarks/RESULTS.md):
* no exp per pixel. Column kernel (``_stamp_cols``, the default): over the bounding box of a
  component's ellipse, row i+1 of the component is row i times S_j T_i, with S_j =
  exp(-B h dx_j) per column and T_{i+1} = T_i exp(-C h^2): one vectorisable loop per box row,
  v[:] *= S[:] T_i; model_row[:] += v[:] (two multiplies and an add per pixel and component,
  4 pixels per AVX2 instruction); it starts on the box's first row (row recurrence along it)
  and runs down. Components with |correlation| > RHO_MAX or A h^2, C h^2 > NARROW_MAX (range
  safety, see ``_stamp_cols``) send a one-Gaussian-PSF stamp to the row kernel
  (``_stamp_cross``, on the row recurrence of ``mixture``); on a mixture-PSF stamp only those
  components take the row kernel's loops and the others stay in columns (``_stamp_mixed``:
  an elongated galaxy through a narrow PSF core has its small components refused while the PSF
  wing's, which carry most of the pixel work, are nearly round; sending the whole stamp to the
  row kernel made such walkers up to ~3x dearer, benchmarks/RESULTS.md);
* mixture-PSF stamps (n_psf > 1, ``_cols_fused``): the same boxes and per-component values,
  other roundings. Components whose boxes are identical (a wide PSF Gaussian makes all its
  ncomp_gal components cover the whole stamp: ~2/3 of the pixel work with the realistic PSFs'
  fits) are swept together, up to NFUSE = 3 per sweep, in the split form value = u_j P_i
  (u_j *= S_j per row, the row factor P_i = prod T: one multiply and one fused multiply-add per
  pixel and component instead of two multiplies and an add), four rows per sweep; the first rows
  as four chains. With the exact model's cuts results agree with the per-component kernel to
  ~1e-13 relative (tested, tests/fit/test_psf_fused.py); one-Gaussian stamps keep the
  per-component kernel bit for bit. Truncated, ``_share_boxes`` also gives a component the
  box of its PSF neighbour (galaxy component k through PSF Gaussian j + 1 or j) where that
  contains its own, is at most SHARE_MAX times its area and lies inside its box at CHI2_CUT,
  so that the two are swept together (~1.3% more pixel work, ~22% of it moved from
  single-component sweeps to fused ones; measured 1.01-1.04x per evaluation): a superset of
  the pixels, so the truncation bound holds as it is and log-posteriors move by ~1e-8 within
  it (tested against the exact log-posterior, tests/fit/test_psf_engine.py,
  tests/fit/test_psf_fused.py).
  Range of the split form (cut <= CHI2_CUT, |rho| <= RHO_MAX): in the box |ln P_i| <=
  cut / (2 (1 - rho^2)) < 133 and u_j = value / P_i, so u in [norm e^-624, norm e^133]: no
  overflow for norm <= SPLIT_NORM_MAX (stamps with a larger norm take the per-component path),
  subnormal intermediates only for norm < ~1e-37 (speed only: their values are < 1e-265);
* exact mode (tol = 0): each component is evaluated where its value exceeds
  exp(-CHI2_CUT / 2) = 1e-16 of its own peak (row kernel: ranges computed analytically, see
  ``mixture``; column kernel: the ellipse's bounding box, a superset);
* truncated mode (tol > 0, used by the MCMC, ``shapecube.fit.config.MCMC_LOGL_TOL``): see "Truncation";
* one kernel call evaluates a whole batch of parameter vectors (all emcee walkers of a
  half-step), priors included, so Python is entered once per half-step.

Truncation (``logpost_batch(..., tol)``, ``_cuts``). Per stamp (tol_s = tol / n_stamps),
K = number of convolved components (ncomp_gal x n_psf: galaxy component k through PSF
Gaussian j, ``mixture._setup``), M = sum_k norm_k over all of them (>= the model's maximum:
every component is <= its peak norm_k), SW = sum w, SWD = sum w |d|; tau = min(tol_s / (2 K (SWD + M SW)),
sqrt(tol_s / SW) / K). Component k is evaluated wherever norm_k exp(-chi^2/2) >= tau, i.e.
chi^2 < cut_k = 2 ln(norm_k / tau) (capped at CHI2_CUT, the exact mode's level; no pixel at
all if norm_k <= tau). Claim: |loglike_trunc - loglike_exact| <= tol_s per stamp, so <= tol
in all. Proof: at every pixel p the dropped model delta_p = m_p - t_p (t the truncated model)
is a sum over dropped components of values < tau each, so 0 <= delta_p < K tau, and
0 <= t_p <= m_p <= M. With L(x) = -1/2 sum w (d - x)^2,
  L(t) - L(m) = sum_p w_p delta_p (t_p - d_p) + 1/2 sum_p w_p delta_p^2,
  |L(t) - L(m)| <= K tau (sum w |d| + M sum w) + 1/2 K^2 tau^2 sum w
               <= tol_s / 2 + tol_s / 2.
(Pixels dropped only by the CHI2_CUT cap belong to the exact model's own 1e-16 truncation.)
The proof needs only that every pixel where component k is >= tau is evaluated: a kernel may
evaluate k over any larger set (the column kernel's boxes, ``_share_boxes``'s shared boxes).
The proof uses only that every convolved component is >= 0 (so 0 <= delta_p and t_p <= m_p)
and <= its peak norm_k: it holds for a mixture PSF as for the round Gaussian, with K and M
counted over the ncomp_gal x n_psf convolved components, provided that every PSF weight w_j
is > 0 (then norm = F p_k w_j / (2 pi sqrt det) >= 0 for F >= 0, the prior's support).
``psfmix.PsfMixture`` refuses weights <= 0 (a mixture with negative Gaussians would need
|norm| in M and two-sided deltas; not needed for the EM fits of ``shapecube.fit.psf``, whose
weights are positive by construction). Tested on noisy, masked stamps for random parameters,
with the round PSF and with a 3-Gaussian elliptical, offset PSF (tests/fit/test_gmix.py,
tests/fit/test_psf_engine.py). The bound is conservative: measured differences at
tol = 1e-3 are ~1e-8.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from .mixture import (
    _JIT,
    _JIT_NORC,
    CHI2_CUT,
    G_JAC,
    G_NPSF,
    G_NX,
    G_NY,
    G_SUM_W,
    G_SUM_WABSD,
    G_SUM_WD2,
    G_WCONST,
    Comps,
    _accumulate_row,
    _comps,
    _grid,
    _ncomp_max,
    _prepass,
    _prepass_some,
    _setup,
    _to_pixel_frame,
    _workspace,
    vexp_fma,
)
from .prior import log_prior_nb

__all__ = ["NARROW_MAX", "RHO_MAX", "ColWork", "logpost_batch"]

#: the column kernel's scratch (``_col_workspace``): the model of the largest stamp (kept
#: zeroed between calls), per-column values v and factors S (NFUSE rows of the largest stamp's
#: width: one per component of a fused sweep, ``_cols_fused``), the exps (with vexp's int
#: scratch), the per-component boxes (ilo, ihi, jlo, jhi) and the fused path's component order
ColWork = namedtuple("ColWork", ["mbuf", "v", "S", "ex", "bits", "box", "order"])


@njit(**_JIT_NORC)
def _stamp_cross(data, wts, g, cm, ncomp, rw, cut):
    """sum over the stamp ``g`` (``mixture.Grid``) of w m (m - 2 d) (chi^2 minus sum w d^2),
    for the first ``ncomp`` components of ``cm`` (``mixture.Comps``), with the row kernel
    (scratch ``rw``: ``mixture.RowWork``)."""
    _prepass(g, cm, ncomp, rw, cut)
    off, ny, nx = g.off, g.ny, g.nx
    norm, q = cm.norm, cm.q
    buf, jlo, jhi, ex = rw.buf, rw.jlo, rw.jhi, rw.ex
    acc = 0.0
    for i in range(ny):
        ulo = nx
        uhi = -1
        for k in range(ncomp):
            t = k * ny + i
            lo = jlo[t]
            hi = jhi[t]
            if lo > hi:
                continue
            _accumulate_row(buf, lo, hi, norm[k] * ex[2 * t], ex[2 * t + 1], q[k])
            ulo = min(ulo, lo)
            uhi = max(uhi, hi)
        base = off + i * nx
        for j in range(ulo, uhi + 1):
            m = buf[j]
            acc += wts[base + j] * m * (m - 2.0 * data[base + j])
            buf[j] = 0.0
    return acc


#: column kernel applicability (see _stamp_cols): |correlation| of each component <= RHO_MAX
#: and A h^2, C h^2 <= NARROW_MAX; otherwise the stamp goes through the row kernel.
RHO_MAX = 0.85
NARROW_MAX = 50.0
NEX_COL = 6
#: the most components one fused sweep of ``_cols_fused`` carries
NFUSE = 3
#: ``_cols_fused`` (the split form) for stamps whose components all have norm <= SPLIT_NORM_MAX
SPLIT_NORM_MAX = 1e200
#: ``_share_boxes``: a component takes its PSF neighbour's box where that is at most this many
#: times its own area
SHARE_MAX = 1.3


@njit(**_JIT)
def _col_workspace(geoms, ncomp):
    """The column kernel's scratch (``ColWork``) for the largest stamp of ``geoms``."""
    maxnx = 1
    maxpix = 1
    for s in range(geoms.shape[0]):
        maxnx = max(maxnx, int(geoms[s, G_NX]))
        maxpix = max(maxpix, int(geoms[s, G_NY]) * int(geoms[s, G_NX]))
    return ColWork(np.zeros(maxpix), np.empty(NFUSE * maxnx), np.empty(NFUSE * maxnx),
                   np.empty(NEX_COL * ncomp), np.empty(NEX_COL * ncomp, np.int64),
                   np.empty(4 * ncomp, np.int64), np.empty(2 * ncomp, np.int64))


@njit(**_JIT, inline="always")
def _col_first_row(row, v, S, nb, va, e1, qk, sa, sr):
    """The first box row of one component, as ``_stamp_cols`` computes it: row[:nb] += its
    values, v[:nb] = them, S[:nb] = the column factors (va: the value at the box's first
    column, e1 the ratio to the next, qk = exp(-A h^2), sa the first column factor and sr its
    ratio; two interleaved chains, even and odd columns)."""
    vb = va * e1
    ra = e1 * e1 * qk
    rb = ra * qk * qk
    q4 = qk * qk
    q4 = q4 * q4
    sb = sa * sr
    sr2 = sr * sr
    one = np.uint64(1)
    for m in range(nb // 2):  # unsigned indices: no negative-index wraparound per access
        j = np.uint64(2 * m)
        v[j] = va
        S[j] = sa
        row[j] += va
        v[j + one] = vb
        S[j + one] = sb
        row[j + one] += vb
        va *= ra
        vb *= rb
        ra *= q4
        rb *= q4
        sa *= sr2
        sb *= sr2
    if nb % 2:
        j = np.uint64(nb - 1)
        v[j] = va
        S[j] = sa
        row[j] += va


@njit(**_JIT, inline="always")
def _col_first_row4(row, v, S, nb, va, e1, qk, sa, sr):
    """``_col_first_row`` as four interleaved chains (columns j, j+1, j+2, j+3; from j to j + 4
    the value's ratio is r_j^4 q^6, updated by q^16, as in ``mixture._accumulate_row``), which
    LLVM can put in one vector: for nb >= 8 and q >= 1e-17 (q^16 >= 1e-272; the ratios are
    ratios of box values, so no overflow)."""
    q2 = qk * qk
    q4 = q2 * q2
    q16 = q4 * q4
    q16 = q16 * q16
    a = va
    b = a * e1
    c = b * e1 * qk
    d = c * e1 * q2
    r4 = e1 * e1
    r4 = r4 * r4
    Ra = r4 * q4 * q2
    Rb = Ra * q4
    Rc = Rb * q4
    Rd = Rc * q4
    s0 = sa
    s1 = s0 * sr
    s2 = s1 * sr
    s3 = s2 * sr
    sr4 = sr * sr
    sr4 = sr4 * sr4
    one = np.uint64(1)
    two = np.uint64(2)
    three = np.uint64(3)
    for m in range(nb // 4):  # unsigned indices: no negative-index wraparound per access
        j = np.uint64(4 * m)
        v[j] = a
        v[j + one] = b
        v[j + two] = c
        v[j + three] = d
        S[j] = s0
        S[j + one] = s1
        S[j + two] = s2
        S[j + three] = s3
        row[j] += a
        row[j + one] += b
        row[j + two] += c
        row[j + three] += d
        a *= Ra
        b *= Rb
        c *= Rc
        d *= Rd
        Ra *= q16
        Rb *= q16
        Rc *= q16
        Rd *= q16
        s0 *= sr4
        s1 *= sr4
        s2 *= sr4
        s3 *= sr4
    j = np.uint64(nb - nb % 4)
    n = np.uint64(nb)
    if j < n:
        v[j] = a
        S[j] = s0
        row[j] += a
    if j + one < n:
        v[j + one] = b
        S[j + one] = s1
        row[j + one] += b
    if j + two < n:
        v[j + two] = c
        S[j + two] = s2
        row[j + two] += c


@njit(**_JIT, inline="always")
def _same_box(box, a, b):
    return (box[4 * a] == box[4 * b] and box[4 * a + 1] == box[4 * b + 1]
            and box[4 * a + 2] == box[4 * b + 2] and box[4 * a + 3] == box[4 * b + 3])


@njit(**_JIT_NORC)
def _cols_fused(mbuf, v, S, ex, box, order, norm, q, ncomp, nx):
    """The pixel loops of ``_stamp_cols`` for a mixture PSF's stamp (``fuse``; module
    docstring, "Speed"): every component over the same box as there, its first row as there
    (``_col_first_row4`` / ``_col_first_row``), its other rows in the split form u_j P_i
    (``_fsweep1``); components with identical boxes (``box``, sorted by one integer key, stable)
    swept together, up to NFUSE at a time (``_fsweep2``, ``_fsweep3``: the row gets their summed
    values, loaded and stored once). Values and sums in other roundings than the per-component
    path (~1e-16 relative per value). ``order``: int scratch (>= 2 ncomp)."""
    n = 0
    key = order[ncomp: 2 * ncomp]  # one int per box: (ilo, ihi, jlo, jhi) in 15 bits each
    for k in range(ncomp):
        if box[4 * k] <= box[4 * k + 1]:
            order[n] = k
            key[n] = ((box[4 * k] * 32768 + box[4 * k + 1]) * 32768 + box[4 * k + 2]) * 32768 + box[4 * k + 3]
            n += 1
    for a in range(1, n):  # insertion sort by box (stable): identical boxes adjacent, in component order
        k = order[a]
        kk = key[a]
        b = a
        while b > 0 and kk < key[b - 1]:
            order[b] = order[b - 1]
            key[b] = key[b - 1]
            b -= 1
        order[b] = k
        key[b] = kk
    nv = v.size // NFUSE
    a = 0
    while a < n:
        k0 = order[a]
        e = a + 1
        while e < n and _same_box(box, order[e], k0):
            e += 1
        ilo = box[4 * k0]
        ihi = box[4 * k0 + 1]
        jlo = box[4 * k0 + 2]
        nb = box[4 * k0 + 3] - jlo + 1
        first = mbuf[ilo * nx + jlo: ilo * nx + jlo + nb]
        while a < e:
            m = min(e - a, NFUSE)
            for u in range(m):
                k = order[a + u]
                t = NEX_COL * k
                if nb >= 8 and q[k] >= 1e-17:
                    _col_first_row4(first, v[u * nv: u * nv + nb], S[u * nv: u * nv + nb], nb, norm[k] * ex[t],
                                    ex[t + 1], q[k], ex[t + 2], ex[t + 3])
                else:
                    _col_first_row(first, v[u * nv: u * nv + nb], S[u * nv: u * nv + nb], nb, norm[k] * ex[t],
                                   ex[t + 1], q[k], ex[t + 2], ex[t + 3])
            ta = NEX_COL * order[a]
            if m == 1:
                _fsweep1(mbuf, v[:nb], S[:nb], nb, nx, jlo, ilo, ihi, ex[ta + 4], ex[ta + 5])
            elif m == 2:
                tb = NEX_COL * order[a + 1]
                _fsweep2(mbuf, v[:nb], S[:nb], v[nv: nv + nb], S[nv: nv + nb], nb, nx, jlo, ilo, ihi,
                         ex[ta + 4], ex[ta + 5], ex[tb + 4], ex[tb + 5])
            else:
                tb = NEX_COL * order[a + 1]
                tc = NEX_COL * order[a + 2]
                _fsweep3(mbuf, v[:nb], S[:nb], v[nv: nv + nb], S[nv: nv + nb], v[2 * nv: 2 * nv + nb],
                         S[2 * nv: 2 * nv + nb], nb, nx, jlo, ilo, ihi, ex[ta + 4], ex[ta + 5], ex[tb + 4],
                         ex[tb + 5], ex[tc + 4], ex[tc + 5])
            a += m


@njit(**_JIT, inline="always")
def _fsweep1(mbuf, u, S, nb, nx, jlo, ilo, ihi, T, qc):
    """Rows ilo + 1 ... ihi of one component's box in the split form (``_cols_fused``): value
    u_j P_i with u_j *= S_j per row and the row factor P (P *= T, T *= qc); four rows at a time.
    The model rows are indexed from unsigned offsets into ``mbuf`` (no slice per row, no
    negative-index wraparound: ~1.15x on boxes of 7-40 columns, benchmarks/RESULTS.md)."""
    P = T
    i = ilo + 1
    while i + 3 <= ihi:
        T = T * qc
        P2 = P * T
        T = T * qc
        P3 = P2 * T
        T = T * qc
        P4 = P3 * T
        T = T * qc
        r1 = np.uint64(i * nx + jlo)
        r2 = r1 + np.uint64(nx)
        r3 = r2 + np.uint64(nx)
        r4 = r3 + np.uint64(nx)
        for jj in range(nb):
            j = np.uint64(jj)
            sj = S[j]
            x1 = u[j] * sj
            x2 = x1 * sj
            x3 = x2 * sj
            x4 = x3 * sj
            u[j] = x4
            mbuf[r1 + j] += x1 * P
            mbuf[r2 + j] += x2 * P2
            mbuf[r3 + j] += x3 * P3
            mbuf[r4 + j] += x4 * P4
        P = P4 * T
        i += 4
    while i <= ihi:
        r1 = np.uint64(i * nx + jlo)
        for jj in range(nb):
            j = np.uint64(jj)
            x1 = u[j] * S[j]
            u[j] = x1
            mbuf[r1 + j] += x1 * P
        T = T * qc
        P = P * T
        i += 1


@njit(**_JIT, inline="always")
def _fsweep2(mbuf, ua, Sa, ub, Sb, nb, nx, jlo, ilo, ihi, Ta, qa, Tb, qb):
    """``_fsweep1`` for two components of one box, their values summed per pixel."""
    Pa = Ta
    Pb = Tb
    i = ilo + 1
    while i + 3 <= ihi:
        Ta = Ta * qa
        Pa2 = Pa * Ta
        Ta = Ta * qa
        Pa3 = Pa2 * Ta
        Ta = Ta * qa
        Pa4 = Pa3 * Ta
        Ta = Ta * qa
        Tb = Tb * qb
        Pb2 = Pb * Tb
        Tb = Tb * qb
        Pb3 = Pb2 * Tb
        Tb = Tb * qb
        Pb4 = Pb3 * Tb
        Tb = Tb * qb
        r1 = np.uint64(i * nx + jlo)
        r2 = r1 + np.uint64(nx)
        r3 = r2 + np.uint64(nx)
        r4 = r3 + np.uint64(nx)
        for jj in range(nb):
            j = np.uint64(jj)
            sa = Sa[j]
            a1 = ua[j] * sa
            a2 = a1 * sa
            a3 = a2 * sa
            a4 = a3 * sa
            ua[j] = a4
            sb = Sb[j]
            b1 = ub[j] * sb
            b2 = b1 * sb
            b3 = b2 * sb
            b4 = b3 * sb
            ub[j] = b4
            mbuf[r1 + j] += a1 * Pa + b1 * Pb
            mbuf[r2 + j] += a2 * Pa2 + b2 * Pb2
            mbuf[r3 + j] += a3 * Pa3 + b3 * Pb3
            mbuf[r4 + j] += a4 * Pa4 + b4 * Pb4
        Pa = Pa4 * Ta
        Pb = Pb4 * Tb
        i += 4
    while i <= ihi:
        r1 = np.uint64(i * nx + jlo)
        for jj in range(nb):
            j = np.uint64(jj)
            a1 = ua[j] * Sa[j]
            ua[j] = a1
            b1 = ub[j] * Sb[j]
            ub[j] = b1
            mbuf[r1 + j] += a1 * Pa + b1 * Pb
        Ta = Ta * qa
        Pa = Pa * Ta
        Tb = Tb * qb
        Pb = Pb * Tb
        i += 1


@njit(**_JIT, inline="always")
def _fsweep3(mbuf, ua, Sa, ub, Sb, uc, Sc, nb, nx, jlo, ilo, ihi, Ta, qa, Tb, qb, Tc, qc):
    """``_fsweep1`` for three components of one box, their values summed per pixel."""
    Pa = Ta
    Pb = Tb
    Pc = Tc
    i = ilo + 1
    while i + 3 <= ihi:
        Ta = Ta * qa
        Pa2 = Pa * Ta
        Ta = Ta * qa
        Pa3 = Pa2 * Ta
        Ta = Ta * qa
        Pa4 = Pa3 * Ta
        Ta = Ta * qa
        Tb = Tb * qb
        Pb2 = Pb * Tb
        Tb = Tb * qb
        Pb3 = Pb2 * Tb
        Tb = Tb * qb
        Pb4 = Pb3 * Tb
        Tb = Tb * qb
        Tc = Tc * qc
        Pc2 = Pc * Tc
        Tc = Tc * qc
        Pc3 = Pc2 * Tc
        Tc = Tc * qc
        Pc4 = Pc3 * Tc
        Tc = Tc * qc
        r1 = np.uint64(i * nx + jlo)
        r2 = r1 + np.uint64(nx)
        r3 = r2 + np.uint64(nx)
        r4 = r3 + np.uint64(nx)
        for jj in range(nb):
            j = np.uint64(jj)
            sa = Sa[j]
            a1 = ua[j] * sa
            a2 = a1 * sa
            a3 = a2 * sa
            a4 = a3 * sa
            ua[j] = a4
            sb = Sb[j]
            b1 = ub[j] * sb
            b2 = b1 * sb
            b3 = b2 * sb
            b4 = b3 * sb
            ub[j] = b4
            sc = Sc[j]
            c1 = uc[j] * sc
            c2 = c1 * sc
            c3 = c2 * sc
            c4 = c3 * sc
            uc[j] = c4
            mbuf[r1 + j] += a1 * Pa + b1 * Pb + c1 * Pc
            mbuf[r2 + j] += a2 * Pa2 + b2 * Pb2 + c2 * Pc2
            mbuf[r3 + j] += a3 * Pa3 + b3 * Pb3 + c3 * Pc3
            mbuf[r4 + j] += a4 * Pa4 + b4 * Pb4 + c4 * Pc4
        Pa = Pa4 * Ta
        Pb = Pb4 * Tb
        Pc = Pc4 * Tc
        i += 4
    while i <= ihi:
        r1 = np.uint64(i * nx + jlo)
        for jj in range(nb):
            j = np.uint64(jj)
            a1 = ua[j] * Sa[j]
            ua[j] = a1
            b1 = ub[j] * Sb[j]
            ub[j] = b1
            c1 = uc[j] * Sc[j]
            uc[j] = c1
            mbuf[r1 + j] += a1 * Pa + b1 * Pb + c1 * Pc
        Ta = Ta * qa
        Pa = Pa * Ta
        Tb = Tb * qb
        Pb = Pb * Tb
        Tc = Tc * qc
        Pc = Pc * Tc
        i += 1


@njit(**_JIT, inline="always")
def _box_start(ex, t, Ak, Bk, Ck, dx, dy, h):
    """The column kernel's exponents of component k's box (t = NEX_COL k; dx, dy: the box's first
    pixel minus the centre): the value at the first pixel, its ratio to the next along the row,
    the column factor S at the first column and its ratio, the row factor T at the first row and
    its ratio (``_stamp_cols``)."""
    h2 = h * h
    ex[t] = -0.5 * (Ak * dx * dx + 2.0 * Bk * dx * dy + Ck * dy * dy)
    ex[t + 1] = -0.5 * (Ak * (2.0 * dx * h + h2) + 2.0 * Bk * h * dy)
    ex[t + 2] = -Bk * h * dx
    ex[t + 3] = -Bk * h2
    ex[t + 4] = -0.5 * Ck * (2.0 * dy * h + h2)
    ex[t + 5] = -Ck * h2


@njit(**_JIT, inline="always")
def _inside(box, a, b):
    """Box a (``ColWork.box`` index) inside box b."""
    return (box[4 * b] <= box[4 * a] and box[4 * a + 1] <= box[4 * b + 1]
            and box[4 * b + 2] <= box[4 * a + 2] and box[4 * a + 3] <= box[4 * b + 3])


@njit(**_JIT, inline="always")
def _area(box, a):
    return (box[4 * a + 1] - box[4 * a] + 1) * (box[4 * a + 3] - box[4 * a + 2] + 1)


@njit(**_JIT_NORC)
def _share_boxes(g, cm, ncomp, npsf, cut, box, ex):
    """Mixture-PSF stamps (``_cols_fused``): galaxy component k through PSF Gaussians j and j + 1
    (components t, t + 1) usually have boxes of nearly one size; where one box lies inside the
    other, the other is no more than SHARE_MAX times its area and still inside the smaller
    one's box at chi^2 = CHI2_CUT, the smaller one takes the larger box (its exponents ``ex``
    recomputed), so that the two are swept together. Allowed by the proofs (module docstring):
    a component evaluated over any box between its own box (chi^2 < cut) and its box at
    CHI2_CUT drops only values < its tau (the truncation bound holds) and meets the range
    conditions of ``_stamp_cols`` and of the split form as at cut = CHI2_CUT."""
    off, ny, nx, x0, y0, h = g
    A, B, C, Syy, norm, q, cx, cy = cm
    for t in range(ncomp - 1):
        if t % npsf == npsf - 1 or not (cut[t] > 0.0 and cut[t + 1] > 0.0):
            continue
        if box[4 * t] > box[4 * t + 1] or box[4 * t + 1 + 4] < box[4 * t + 4] or _same_box(box, t, t + 1):
            continue
        if _inside(box, t, t + 1):
            o, n = t, t + 1
        elif _inside(box, t + 1, t):
            o, n = t + 1, t
        else:
            continue
        if _area(box, n) > SHARE_MAX * _area(box, o):
            continue
        Ak = A[o]
        Bk = B[o]
        Ck = C[o]
        hx = math.sqrt(CHI2_CUT * Ck / (Ak * Ck - Bk * Bk))
        hy = math.sqrt(CHI2_CUT * Syy[o])
        if not (box[4 * n + 2] >= np.ceil((cx[o] - hx - x0) / h) and box[4 * n + 3] <= np.floor((cx[o] + hx - x0) / h)
                and box[4 * n] >= np.ceil((cy[o] - hy - y0) / h) and box[4 * n + 1] <= np.floor((cy[o] + hy - y0) / h)):
            continue
        for e in range(4):
            box[4 * o + e] = box[4 * n + e]
        _box_start(ex, NEX_COL * o, Ak, Bk, Ck, x0 + box[4 * o + 2] * h - cx[o], y0 + box[4 * o] * h - cy[o], h)


@njit(**_JIT, inline="always")
def _col_ok(Ak, Bk, Ck, h2):
    """The column kernel's range safety for one component (``_stamp_cols``): |correlation| <=
    RHO_MAX and A h^2, C h^2 <= NARROW_MAX; ``_stamp_mixed`` splits a stamp's components by it."""
    return Bk * Bk <= RHO_MAX * RHO_MAX * Ak * Ck and Ak * h2 <= NARROW_MAX and Ck * h2 <= NARROW_MAX


@njit(**_JIT_NORC)
def _stamp_cols(data, wts, g, cm, ncomp, cw, cut, wconst, npsf=1):
    """Same quantity as ``_stamp_cross`` (sum over the stamp of w m (m - 2 d), components
    k < ``ncomp`` of ``cm``), computed with
    SIMD-friendly column recurrences (scratch ``cw``: ``ColWork``; ``wconst``: the stamp's one
    weight, or 0); returns NaN (and touches nothing) where not applicable.

    Component k is evaluated over the bounding box (clipped to the stamp) of its ellipse
    chi^2 < cut[k] (CHI2_CUT in exact mode; see "Truncation"), i.e. |dx| <= sqrt(cut Sxx),
    |dy| <= sqrt(cut Syy): a superset of the row kernel's pixels, so every dropped value is
    again < norm_k exp(-cut[k]/2) (the extra box pixels are simply evaluated). From row i to
    row i+1 the exponent changes by -B h dx_j - C h (dy_i + h/2): the value of column j is
    multiplied by S_j T_i with S_j = exp(-B h dx_j) (fixed per column) and T_i
    (T_{i+1} = T_i exp(-C h^2)), so a whole box row is v[:] *= S[:] * T_i; mbuf_row[:] += v[:]
    (independent across j: vectorised by LLVM; two rows per sweep). The recurrence starts on
    the box's first row (values from the row recurrence along it) and runs down to its last:
    one sweep, two arrays (v, S).

    Range safety (cut[k] <= CHI2_CUT): in the box chi^2 <= 2 cut / (1 - |rho|) (corners), rho
    the component's correlation coefficient, so with |rho| <= RHO_MAX every box value is
    >= exp(-CHI2_CUT / (1 - RHO_MAX)) ~ 1e-214 of the peak (no underflow to 0 or denormals);
    the per-row/per-column factors are bounded by exp(sqrt(NARROW_MAX CHI2_CUT / (1 - rho^2)))
    < 1e51, the first row's factors over two columns by their square (no overflow); every value
    computed on the way is a box value. Rounding: <= ~2 multiplies per row step (<= ny steps):
    relative error ~ 4 ny eps of the value (tested against the exact model and the row
    kernel)."""
    off, ny, nx, x0, y0, h = g
    A, B, C, Syy, norm, q, cx, cy = cm
    mbuf, v, S, ex, bits, box, order = cw
    h2 = h * h
    uilo = ny
    uihi = -1
    ujlo = nx
    ujhi = -1
    for k in range(ncomp):
        c1 = cx[k]
        c2 = cy[k]
        Ak = A[k]
        Bk = B[k]
        Ck = C[k]
        if not _col_ok(Ak, Bk, Ck, h2):
            return np.nan
        ck = cut[k]
        if not (ck > 0.0):  # component below the truncation level everywhere
            box[4 * k] = 1
            box[4 * k + 1] = 0
            continue
        idet = Ak * Ck - Bk * Bk
        hx = math.sqrt(ck * Ck / idet)
        hy = math.sqrt(ck * Syy[k])
        fjlo = min(max(np.ceil((c1 - hx - x0) / h), 0.0), nx * 1.0)
        fjhi = max(min(np.floor((c1 + hx - x0) / h), nx - 1.0), -1.0)
        film = min(max(np.ceil((c2 - hy - y0) / h), 0.0), ny * 1.0)
        fihi = max(min(np.floor((c2 + hy - y0) / h), ny - 1.0), -1.0)
        jlo = int(fjlo)
        jhi = int(fjhi)
        ilo = int(film)
        ihi = int(fihi)
        if jlo > jhi or ilo > ihi:
            box[4 * k] = 1
            box[4 * k + 1] = 0
            continue
        box[4 * k] = ilo
        box[4 * k + 1] = ihi
        box[4 * k + 2] = jlo
        box[4 * k + 3] = jhi
        uilo = min(uilo, ilo)
        uihi = max(uihi, ihi)
        ujlo = min(ujlo, jlo)
        ujhi = max(ujhi, jhi)
        _box_start(ex, NEX_COL * k, Ak, Bk, Ck, x0 + fjlo * h - c1, y0 + film * h - c2, h)
    if uihi < 0:
        return 0.0
    fuse = npsf > 1
    if fuse:  # (boxes are sorted by 15-bit edges: stamps of < 32768 pixels a side)
        fuse = nx < 32768 and ny < 32768
        for k in range(ncomp):
            fuse = fuse and norm[k] <= SPLIT_NORM_MAX
    if fuse:
        _share_boxes(g, cm, ncomp, npsf, cut, box, ex)
    vexp_fma(ex, bits, NEX_COL * ncomp)
    if fuse:
        _cols_fused(mbuf, v, S, ex, box, order, norm, q, ncomp, nx)
    for k in range(0 if fuse else ncomp):
        ilo = box[4 * k]
        ihi = box[4 * k + 1]
        if ilo > ihi:
            continue
        jlo = box[4 * k + 2]
        jhi = box[4 * k + 3]
        nb = jhi - jlo + 1
        t = NEX_COL * k
        ic = ilo
        # first row: two-multiply recurrence along the row and the column factors S_j, as two
        # interleaved chains (even and odd columns); from column j to j + 2 the value is
        # multiplied by r_j r_{j+1} = r_j^2 q, which itself is multiplied by q^4
        qk = q[k]
        va = norm[k] * ex[t]
        vb = va * ex[t + 1]
        ra = ex[t + 1] * ex[t + 1] * qk
        rb = ra * qk * qk
        q4 = qk * qk
        q4 = q4 * q4
        sa = ex[t + 2]
        sr = ex[t + 3]
        sb = sa * sr
        sr2 = sr * sr
        row = mbuf[ic * nx + jlo: ic * nx + jlo + nb]
        j = 0
        while j + 1 < nb:
            v[j] = va
            S[j] = sa
            row[j] += va
            v[j + 1] = vb
            S[j + 1] = sb
            row[j + 1] += vb
            va *= ra
            vb *= rb
            ra *= q4
            rb *= q4
            sa *= sr2
            sb *= sr2
            j += 2
        if j < nb:
            v[j] = va
            S[j] = sa
            row[j] += va
        T = ex[t + 4]
        qc = ex[t + 5]
        # two rows per sweep over the columns (fewer loads/stores of v and S per pixel)
        i = ic + 1
        while i + 1 <= ihi:
            T2 = T * qc
            row = mbuf[i * nx + jlo: i * nx + jlo + nb]
            row2 = mbuf[(i + 1) * nx + jlo: (i + 1) * nx + jlo + nb]
            for j in range(nb):
                sj = S[j]
                x = v[j] * (sj * T)
                y = x * (sj * T2)
                v[j] = y
                row[j] += x
                row2[j] += y
            T = T2 * qc
            i += 2
        if i <= ihi:
            row = mbuf[i * nx + jlo: i * nx + jlo + nb]
            for j in range(nb):
                x = v[j] * (S[j] * T)
                v[j] = x
                row[j] += x
    # the reduction over whole rows uilo..uihi: one long contiguous loop (the pixels outside
    # the union box's columns hold m = 0 and add exactly 0); a stamp of one weight (wconst >
    # 0) reads no weights (two streams instead of three: ~2x faster where they exceed L1)
    acc = 0.0
    b = uilo * nx
    n = (uihi - uilo + 1) * nx
    mrow = mbuf[b: b + n]
    drow = data[off + b: off + b + n]
    if wconst > 0.0:
        for j in range(n):
            m = mrow[j]
            acc += m * (m - 2.0 * drow[j])
            mrow[j] = 0.0
        return wconst * acc
    wrow = wts[off + b: off + b + n]
    for j in range(n):
        m = mrow[j]
        acc += wrow[j] * m * (m - 2.0 * drow[j])
        mrow[j] = 0.0
    return acc


#: ``_stamp_mixed``'s scratch: the accepted components (``mixture.Comps``) and their cuts, and
#: per row the span (lo, hi) of the refused components' pixel ranges
MixWork = namedtuple("MixWork", ["cm2", "cut2", "span"])


@njit(**_JIT)
def _mix_workspace(geoms, ncomp):
    """``MixWork`` for ncomp components and the largest stamp of ``geoms`` (two allocations: the
    floats are views of one)."""
    maxny = 1
    for s in range(geoms.shape[0]):
        maxny = max(maxny, int(geoms[s, G_NY]))
    n = ncomp
    f = np.empty(9 * n)
    return MixWork(Comps(f[:n], f[n: 2 * n], f[2 * n: 3 * n], f[3 * n: 4 * n], f[4 * n: 5 * n], f[5 * n: 6 * n],
                         f[6 * n: 7 * n], f[7 * n: 8 * n]), f[8 * n:], np.empty(2 * maxny, np.int64))


@njit(**_JIT_NORC)
def _stamp_mixed(data, wts, g, cm, ncomp, cw, rw, mw, cut, wconst, npsf):
    """``_stamp_cols``'s quantity on a mixture-PSF stamp where it refuses some components (it
    returned NaN): those (range safety, ``_stamp_cols``) go into the model buffer ``cw.mbuf``
    with the row kernel's loops over each row's chi^2 < cut range (``_prepass_some``,
    ``_accumulate_row``: the row kernel's own pixels); the others are copied, with their cuts,
    to ``cm2`` / ``cut2`` and given to ``_stamp_cols``, which adds them and reduces the rows its
    boxes span (the whole model there: both parts are in the buffer), leaving them zeroed; the
    refused components' pixels in the other rows are reduced here (per row over the span of
    their ranges: the pixels the row kernel would reduce). Each component covers at least its
    pixels above its truncation level, so the bound holds as it is (module docstring). ``rw``:
    row scratch for >= ncomp components; ``mw``: ``MixWork`` (``_mix_workspace``)."""
    off, ny, nx, x0, y0, h = g
    A, B, C = cm.A, cm.B, cm.C
    cm2, cut2, span = mw
    h2 = h * h
    rowk = cw.order  # the refused components' indices (order's first half; _stamp_cols is not yet running)
    nrow = 0
    n2 = 0
    for k in range(ncomp):
        if _col_ok(A[k], B[k], C[k], h2):
            cm2.A[n2] = A[k]
            cm2.B[n2] = B[k]
            cm2.C[n2] = C[k]
            cm2.Syy[n2] = cm.Syy[k]
            cm2.norm[n2] = cm.norm[k]
            cm2.q[n2] = cm.q[k]
            cm2.cx[n2] = cm.cx[k]
            cm2.cy[n2] = cm.cy[k]
            cut2[n2] = cut[k]
            n2 += 1
        else:
            rowk[nrow] = k
            nrow += 1
    mbuf = cw.mbuf
    _prepass_some(g, cm, rowk, nrow, rw, cut)
    jl, jh, er = rw.jlo, rw.jhi, rw.ex
    norm, q = cm.norm, cm.q
    for i in range(ny):
        row = mbuf[i * nx: i * nx + nx]
        ulo = nx
        uhi = -1
        for m in range(nrow):
            t = m * ny + i
            lo = jl[t]
            hi = jh[t]
            if lo > hi:
                continue
            k = rowk[m]
            _accumulate_row(row, lo, hi, norm[k] * er[2 * t], er[2 * t + 1], q[k])
            ulo = min(ulo, lo)
            uhi = max(uhi, hi)
        span[2 * i] = ulo
        span[2 * i + 1] = uhi
    acc = 0.0
    if n2 > 0:
        acc = _stamp_cols(data, wts, g, cm2, n2, cw, cut2, wconst, npsf)
    # the refused components' pixels that _stamp_cols did not reduce (those it did are zero now)
    rest = 0.0
    for i in range(ny):
        base = i * nx
        for j in range(span[2 * i], span[2 * i + 1] + 1):
            m = mbuf[base + j]
            w = wconst if wconst > 0.0 else wts[off + base + j]
            rest += w * m * (m - 2.0 * data[off + base + j])
            mbuf[base + j] = 0.0
    return acc + rest


@njit(**_JIT_NORC)
def _cuts(tol, sum_w_absd, sum_w, ncomp, norm, cut):
    """Per-component chi^2 cuts such that truncating the stamp's model changes its
    log-likelihood by at most ``tol`` (proof: module docstring, "Truncation"):
    tau = min(tol / (2 K (sum w|d| + M sum w)), sqrt(tol / sum w) / K), M = sum_k norm_k,
    K = ncomp; component k is kept where norm_k exp(-chi^2/2) >= tau, i.e.
    chi^2 < 2 ln(norm_k / tau), capped at CHI2_CUT (the exact-model level); <= 0: dropped."""
    M = 0.0
    for k in range(ncomp):
        M += norm[k]
    tau = min(tol / (2.0 * ncomp * (sum_w_absd + M * sum_w)), math.sqrt(tol / sum_w) / ncomp)
    for k in range(ncomp):
        if norm[k] > tau:
            cut[k] = min(CHI2_CUT, 2.0 * math.log(norm[k] / tau))
        else:
            cut[k] = 0.0


@njit(**_JIT)
def logpost_batch(pars, data, wts, geoms, pk, fk, prior, tol, out):
    """out[w] = log prior + log likelihood (up to a constant) for each row of ``pars`` (nw, 6).

    prior: ``Prior.packed()``, evaluated by ``log_prior_nb`` (-inf outside its support, and
    then no likelihood). Likelihood: -0.5 sum_stamps sum_pixels w (d - m)^2, with each stamp's
    model truncated to change its log-likelihood by at most tol / n_stamps (tol = 0: exact).

    Mixture-PSF stamps where the column kernel refuses a component are noted in the loop and
    evaluated after it (``_deferred_mixed``, ``_stamp_mixed``): a call to ``_stamp_mixed`` inside
    the loop made every evaluation ~10% slower, measured (benchmarks/RESULTS.md).
    """
    nw = pars.shape[0]
    nst = geoms.shape[0]
    kmax = _ncomp_max(geoms, pk.size)
    cm = _comps(kmax)
    rw = _workspace(geoms, kmax)
    cw = _col_workspace(geoms, kmax)
    cut = np.full(kmax, CHI2_CUT)
    tol_s = tol / nst
    pend = np.empty(nw * nst, np.int64)  # (walker, stamp) pairs left to _deferred_mixed
    npend = 0
    for iw in range(nw):
        c1 = pars[iw, 0]
        c2 = pars[iw, 1]
        e1 = pars[iw, 2]
        e2 = pars[iw, 3]
        T = pars[iw, 4]
        F = pars[iw, 5]
        lp = log_prior_nb(c1, c2, e1, e2, T, F, prior)
        if lp == -np.inf:
            out[iw] = -np.inf
            continue
        chi2 = 0.0
        ok = True
        for s in range(nst):
            g = _grid(geoms, s)
            nc = _setup(c1, c2, e1, e2, T, F, geoms, s, pk, fk, cm)
            if nc == 0:
                ok = False
                break
            if geoms[s, G_JAC] != 0.0:
                _to_pixel_frame(geoms, s, cm, nc)
            if tol_s > 0.0:
                _cuts(tol_s, geoms[s, G_SUM_WABSD], geoms[s, G_SUM_W], nc, cm.norm, cut)
            cr = _stamp_cols(data, wts, g, cm, nc, cw, cut, geoms[s, G_WCONST], int(geoms[s, G_NPSF]))
            if cr != cr:  # column kernel not applicable (very elongated / narrow component)
                if geoms[s, G_NPSF] > 1.0:
                    pend[npend] = iw * nst + s
                    npend += 1
                    continue
                cr = _stamp_cross(data, wts, g, cm, nc, rw, cut)
            chi2 += geoms[s, G_SUM_WD2] + cr
        out[iw] = lp - 0.5 * chi2 if ok else -np.inf
    if npend > 0:
        _deferred_mixed(pars, data, wts, geoms, pk, fk, tol_s, pend, npend, cm, cw, rw, cut, out)


@njit(**_JIT)
def _deferred_mixed(pars, data, wts, geoms, pk, fk, tol_s, pend, npend, cm, cw, rw, cut, out):
    """The (walker, stamp) pairs ``pend[:npend]`` (walker x n_stamps + stamp) that
    ``logpost_batch`` left out: each stamp's chi^2 by ``_stamp_mixed``, subtracted (x 1/2) from
    its walker's ``out`` (which holds the prior and the other stamps' terms), unless the walker is
    already -inf."""
    nst = geoms.shape[0]
    mw = _mix_workspace(geoms, cm.A.size)
    for u in range(npend):
        iw = pend[u] // nst
        s = pend[u] % nst
        if out[iw] == -np.inf:
            continue
        nc = _setup(pars[iw, 0], pars[iw, 1], pars[iw, 2], pars[iw, 3], pars[iw, 4], pars[iw, 5], geoms, s, pk, fk,
                    cm)
        if geoms[s, G_JAC] != 0.0:
            _to_pixel_frame(geoms, s, cm, nc)
        if tol_s > 0.0:
            _cuts(tol_s, geoms[s, G_SUM_WABSD], geoms[s, G_SUM_W], nc, cm.norm, cut)
        cr = _stamp_mixed(data, wts, _grid(geoms, s), cm, nc, cw, rw, mw, cut, geoms[s, G_WCONST],
                          int(geoms[s, G_NPSF]))
        out[iw] -= 0.5 * (geoms[s, G_SUM_WD2] + cr)
