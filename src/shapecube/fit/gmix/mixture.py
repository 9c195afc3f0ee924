"""numba kernels: one Gaussian mixture on a pixel grid, the pieces that the likelihood
(``likelihood``) and the model images (``render``) share.

Stamps are passed packed: all pixels of all stamps of one fit in one flat float64 array
(``data``, ``wts``), and one row of ``geoms`` per stamp (``NGEOM`` columns):

    geoms[s] = (ny, nx, offset, x0, y0, h, n_psf, sum_w_d2, sum_w_absd, sum_w, w_const,
                psf_0, ..., psf_{NPSF_MAX-1}, has_jac, J00, J01, J10, J11, o_x, o_y)

(columns ``G_NY`` ... ``G_WCONST``, then from ``G_PSF`` the stamp's PSF, then from ``G_JAC`` its
Jacobian, see "Registration" below: the kernels index
``geoms`` by these names only; numba reads module-level ints as compile-time constants)

(x0, y0) the sky position (arcsec) of pixel (0, 0), h the pixel scale, n_psf the number of
Gaussians of the stamp's PSF (1 ... NPSF_MAX), sum_w_d2 = sum(w d^2), sum_w_absd = sum(w |d|),
sum_w = sum(w) of the stamp (precomputed once, ``stamps.StampSet``), w_const the weight where
all of the stamp's pixels have one weight (> 0; sky-limited stamps, the simulation's default),
else 0. The PSF is a mixture of n_psf Gaussians, Gaussian j in the PSF_NCOL columns from
``G_PSF + PSF_NCOL j``: (w, dx, dy, Ixx, Ixy, Iyy) at the offsets ``PSF_W`` ... ``PSF_IYY`` (weight,
centre offset in arcsec, covariance in arcsec^2; ``psfmix.PsfMixture.packed``; rows j >= n_psf
are zero and never read). The round Gaussian PSF of variance s^2 per axis is the one-row
mixture (1, 0, 0, s^2, 0, s^2).

The PSF convolution is analytic (the convolution of two Gaussians is the Gaussian of the summed
means and covariances): galaxy component k (flux F p_k, covariance Sigma_k, centre c) through
PSF Gaussian j is the Gaussian of flux F p_k w_j, covariance Sigma_k + Psi_j, centre c + d_j, so
a stamp's model is a mixture of K = ncomp_gal n_psf Gaussians (``_setup``; convolved component
t = k n_psf + j), and every kernel below works on those K components whatever their origin.

Registration (a per-stamp Jacobian): a stamp whose pixel grid is rotated, sheared or offset
from the sky frame has sky position x = o + J p at pixel p = (column - (nx-1)/2,
row - (ny-1)/2), J the 2 x 2 Jacobian (arcsec per pixel), o the sky position of the stamp
centre: columns ``G_JAC`` (1: the stamp has one), ``G_J`` (J00, J01, J10, J11) and ``G_JO``
(o_x, o_y); its grid columns then hold the pixel frame, x0 = -(nx-1)/2, y0 = -(ny-1)/2, h = 1.
``_setup`` maps each convolved component into that frame: centre J^-1 (c + d_j - o), inverse
covariance J^T (Sigma_k + Psi_j)^-1 J; its normalisation stays the sky density's (the value at
a pixel centre is the sky surface brightness there), and the kernels run on the unit,
axis-aligned grid with their recurrences unchanged (the column kernel's range conditions are
then those of the pixel frame). The prior and the LM start stay in the sky frame.

The kernels pass their data in small named tuples (numba passes a tuple's fields as separate
machine arguments, so this costs nothing): ``Grid`` (one stamp's pixel grid, ``_grid``),
``Comps`` (the per-component arrays that ``_setup`` fills, ``_comps``), ``RowWork`` (the row
kernel's scratch, ``_workspace``).

Here: ``_setup`` (each convolved component's centre, inverse covariance, marginal y variance,
normalisation and row ratio from (c1, c2, e1, e2, T, F) and the stamp's PSF); ``vexp`` (exp as
a vectorisable loop); the row kernel's pieces ``_prepass`` and ``_accumulate_row``, and
``_workspace`` (its scratch arrays); ``_ncomp_max`` (the scratch's number of components).

* No exp per pixel. Along a pixel row a Gaussian is a geometric recurrence, g_{j+1} = g_j r_j,
  r_{j+1} = r_j q with q = exp(-A h^2): two multiplies per pixel and component, plus two exps
  per row and component to start it (``_prepass``, all of them in one ``vexp`` call). Model
  images and residuals always use this row kernel; the log-posterior uses it where its column
  kernel does not apply (``likelihood``).
* Exact mode: each component is evaluated where its value exceeds exp(-CHI2_CUT / 2) = 1e-16 of
  its own peak (ranges computed analytically from the row's conditional Gaussian, so no
  underflow/overflow in the recurrence). The model value ignored at any pixel is < 1e-16 of the
  sum of the component peaks, i.e. at the float64 rounding level of the model itself.
* Single-threaded (``nogil``): parallelism is over galaxies.
* ``_JIT`` (the kernels' numba options): fastmath omits 'nnan'/'ninf', so the NaN checks
  (``not (det > 0)``, the column kernel's NaN return) stay valid; ``cache=True``. ``_JIT_NORC``
  adds "no reference counting" for the per-stamp kernels that allocate nothing
  (``_no_refcount``). numba checks
  only the source file of a cached function itself, not those of the functions it calls, so
  ``gmix/__init__`` drops the whole folder's cached kernels whenever any of its sources changed
  (``gmix/_cache.py``).
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

__all__ = ["CHI2_CUT", "G_H", "G_J", "G_JAC", "G_JO", "G_NPSF", "G_NX", "G_NY", "G_OFF", "G_PSF", "G_SUM_W",
           "G_SUM_WABSD", "G_SUM_WD2", "G_WCONST", "G_X0", "G_Y0", "NGEOM", "NPSF_MAX", "PSF_DX", "PSF_DY",
           "PSF_IXX", "PSF_IXY", "PSF_IYY", "PSF_NCOL", "PSF_W", "Comps", "Grid", "RowWork", "vexp", "vexp_fma"]

#: components are evaluated where chi^2 < CHI2_CUT, i.e. value > exp(-CHI2_CUT/2) ~ 1e-16 peak
CHI2_CUT = 73.7
#: columns of ``geoms`` (module docstring): pixel rows, columns, offset of the stamp's first
#: pixel in the flat arrays (stored as floats, read with int()), sky position of pixel (0, 0)
#: (arcsec), pixel scale, number of PSF Gaussians, sum(w d^2), sum(w |d|), sum(w), the one
#: weight, the first column of the PSF's Gaussians
G_NY = 0
G_NX = 1
G_OFF = 2
G_X0 = 3
G_Y0 = 4
G_H = 5
G_NPSF = 6
G_SUM_WD2 = 7
G_SUM_WABSD = 8
G_SUM_W = 9
G_WCONST = 10
G_PSF = 11
#: the most Gaussians of one stamp's PSF
NPSF_MAX = 5
#: one PSF Gaussian's columns, offsets from G_PSF + PSF_NCOL j: weight, centre offset (arcsec),
#: covariance (arcsec^2)
PSF_W = 0
PSF_DX = 1
PSF_DY = 2
PSF_IXX = 3
PSF_IXY = 4
PSF_IYY = 5
PSF_NCOL = 6
#: the per-stamp Jacobian (module docstring, "Registration"): flag, J00 J01 J10 J11, centre o
G_JAC = G_PSF + PSF_NCOL * NPSF_MAX
G_J = G_JAC + 1
G_JO = G_J + 4
NGEOM = G_JO + 2

#: one stamp's pixel grid (``_grid``): flat offset, rows, columns, pixel (0, 0)'s position, scale
Grid = namedtuple("Grid", ["off", "ny", "nx", "x0", "y0", "h"])
#: per-component arrays (size >= the stamp's number of convolved components) filled by
#: ``_setup``: quadratic-form terms A, B, C, marginal y variance Syy, normalisation norm, row
#: ratio factor q, centre (cx, cy)
Comps = namedtuple("Comps", ["A", "B", "C", "Syy", "norm", "q", "cx", "cy"])
#: the row kernel's scratch (``_workspace``): one model row, per (component, row) pixel ranges
#: and exps (with vexp's int scratch)
RowWork = namedtuple("RowWork", ["buf", "jlo", "jhi", "ex", "bits"])

_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}
_JIT = {"fastmath": _FM, "cache": True, "nogil": True}


def _no_refcount() -> dict:
    """numba options that compile a kernel without reference counting ("_nrt": False, where
    this numba has that option; else none). For kernels that allocate nothing: numba otherwise
    increments and decrements (atomically) the reference count of every array argument and
    every slice, ~0.3 us per call of the column kernel here (benchmarks/RESULTS.md)."""
    from numba.core import cpu

    return {"_nrt": False} if hasattr(cpu.CPUTargetOptions, "_nrt") else {}


#: ``_JIT`` for kernels that allocate nothing and are called per parameter vector and stamp
_JIT_NORC = {**_JIT, **_no_refcount()}
_TWO_PI = 2.0 * math.pi


@njit(**_JIT, inline="always")
def _grid(geoms, s):
    """Stamp s's ``Grid`` from its row of ``geoms``."""
    return Grid(int(geoms[s, G_OFF]), int(geoms[s, G_NY]), int(geoms[s, G_NX]), geoms[s, G_X0],
                geoms[s, G_Y0], geoms[s, G_H])


@njit(**_JIT)
def _comps(ncomp):
    """An uninitialised ``Comps`` for ncomp components."""
    return Comps(np.empty(ncomp), np.empty(ncomp), np.empty(ncomp), np.empty(ncomp),
                 np.empty(ncomp), np.empty(ncomp), np.empty(ncomp), np.empty(ncomp))


@njit(**_JIT)
def _ncomp_max(geoms, ngal):
    """The most convolved components of any stamp of ``geoms``: ngal x its most PSF Gaussians."""
    npsf = 1
    for s in range(geoms.shape[0]):
        npsf = max(npsf, int(geoms[s, G_NPSF]))
    return ngal * npsf


@njit(**_JIT)
def _setup(c1, c2, e1, e2, T, F, geoms, s, pk, fk, cm):
    """Fill ``cm`` (``Comps``) with the K = pk.size n_psf components of the galaxy (c1, c2, e1,
    e2, T, F) convolved with stamp s's PSF (``geoms`` row s; module docstring): component
    t = k n_psf + j has centre c + d_j, covariance Sigma_k + Psi_j (Sigma_k: ``models``), its
    inverse-covariance terms (quadratic form A dx^2 + 2B dx dy + C dy^2), marginal y variance,
    normalisation (F p_k w_j / (2 pi sqrt det)) and row ratio factor q = exp(-A h^2). Returns K,
    or 0 when the parameters give no valid Gaussian. In the sky frame: a stamp with a Jacobian
    (``G_JAC``) needs ``_to_pixel_frame`` after it (its callers do that, so that this function
    and the stamps without one run exactly the code they ran before Jacobians existed).

    A one-Gaussian PSF (the round PSF of every simulated stamp) has its own loop, the general
    one's body with the PSF's six numbers loaded once before it: so compiled, LLVM fuses the
    multiply-adds as it did in the round-PSF kernel this generalises (PSF variance a scalar
    argument), and the results are that kernel's bit for bit (log-posteriors, images, LM points
    and the three samplers' chains, compared old against new); written as the general loop with
    n_psf = 1, some covariances differ from them in the last bit (the fused operations differ)."""
    A, B, C, Syy, norm, q, cx, cy = cm
    esq = e1 * e1 + e2 * e2
    if not (esq < 1.0):
        return 0
    fac = 2.0 / (1.0 + esq)
    d1 = fac * e1
    d2 = fac * e2
    h = geoms[s, G_H]
    npsf = int(geoms[s, G_NPSF])
    if npsf == 1:  # the PSF's numbers loaded once: the round-PSF kernel's roundings (docstring)
        w0 = geoms[s, G_PSF + PSF_W]
        pxx = geoms[s, G_PSF + PSF_IXX]
        pxy = geoms[s, G_PSF + PSF_IXY]
        pyy = geoms[s, G_PSF + PSF_IYY]
        dx0 = geoms[s, G_PSF + PSF_DX]
        dy0 = geoms[s, G_PSF + PSF_DY]
        for k in range(pk.size):
            half = 0.5 * T * fk[k]
            sxx = half * (1.0 + d1) + pxx
            syy = half * (1.0 - d1) + pyy
            sxy = half * d2 + pxy
            det = sxx * syy - sxy * sxy
            if not (det > 0.0):
                return 0
            idet = 1.0 / det
            A[k] = syy * idet
            B[k] = -sxy * idet
            C[k] = sxx * idet
            Syy[k] = syy
            norm[k] = F * pk[k] * w0 / (_TWO_PI * math.sqrt(det))
            q[k] = math.exp(-A[k] * h * h)
            cx[k] = c1 + dx0
            cy[k] = c2 + dy0
        return pk.size
    t = 0
    for k in range(pk.size):
        half = 0.5 * T * fk[k]
        for j in range(npsf):
            col = G_PSF + PSF_NCOL * j
            sxx = half * (1.0 + d1) + geoms[s, col + PSF_IXX]
            syy = half * (1.0 - d1) + geoms[s, col + PSF_IYY]
            sxy = half * d2 + geoms[s, col + PSF_IXY]
            det = sxx * syy - sxy * sxy
            if not (det > 0.0):
                return 0
            idet = 1.0 / det
            A[t] = syy * idet
            B[t] = -sxy * idet
            C[t] = sxx * idet
            Syy[t] = syy
            norm[t] = F * pk[k] * geoms[s, col + PSF_W] / (_TWO_PI * math.sqrt(det))
            q[t] = math.exp(-A[t] * h * h)
            cx[t] = c1 + geoms[s, col + PSF_DX]
            cy[t] = c2 + geoms[s, col + PSF_DY]
            t += 1
    return t


@njit(**_JIT)
def _to_pixel_frame(geoms, s, cm, nc):
    """Map the nc sky-frame components of ``cm`` into stamp s's pixel frame (module docstring,
    "Registration"): inverse covariance P -> J^T P J, centre c -> J^-1 (c - o), Syy and q from
    the new P (h = 1); norm unchanged."""
    A, B, C, Syy, norm, q, cx, cy = cm
    j00 = geoms[s, G_J]
    j01 = geoms[s, G_J + 1]
    j10 = geoms[s, G_J + 2]
    j11 = geoms[s, G_J + 3]
    idet = 1.0 / (j00 * j11 - j01 * j10)
    ox = geoms[s, G_JO]
    oy = geoms[s, G_JO + 1]
    for t in range(nc):
        a0 = A[t] * j00 + B[t] * j10  # (P J)[:, 0] and (P J)[:, 1]
        b0 = B[t] * j00 + C[t] * j10
        a1 = A[t] * j01 + B[t] * j11
        b1 = B[t] * j01 + C[t] * j11
        Ap = j00 * a0 + j10 * b0
        Bp = j00 * a1 + j10 * b1
        Cp = j01 * a1 + j11 * b1
        A[t] = Ap
        B[t] = Bp
        C[t] = Cp
        Syy[t] = Ap / (Ap * Cp - Bp * Bp)
        q[t] = math.exp(-Ap)
        dx = cx[t] - ox
        dy = cy[t] - oy
        cx[t] = idet * (j11 * dx - j01 * dy)
        cy[t] = idet * (j00 * dy - j10 * dx)


_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # Cody & Waite split of ln 2 (fdlibm's constants)
_LN2_LO = 1.90821492927058770002e-10
# Taylor coefficients 1/n! of exp on |r| <= ln2/2 (degree 12: truncation < 2e-16 relative)
_C = (1.0, 1.0, 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 720, 1 / 5040, 1 / 40320, 1 / 362880,
      1 / 3628800, 1 / 39916800, 1 / 479001600)


@njit(inline="always")
def _vexp_body(x, bits, n):
    """The loop of ``vexp`` and ``vexp_fma`` (inlined: compiled with their options)."""
    for t in range(n):
        v = x[t]
        v = min(max(v, -700.0), 700.0)
        k = np.floor(v * _LOG2E + 0.5)
        r = (v - k * _LN2_HI) - k * _LN2_LO
        p = _C[12]
        p = p * r + _C[11]
        p = p * r + _C[10]
        p = p * r + _C[9]
        p = p * r + _C[8]
        p = p * r + _C[7]
        p = p * r + _C[6]
        p = p * r + _C[5]
        p = p * r + _C[4]
        p = p * r + _C[3]
        p = p * r + _C[2]
        p = p * r + _C[1]
        p = p * r + _C[0]
        x[t] = p
        bits[t] = (np.int64(k) + 1023) << 52
    scale = bits.view(np.float64)
    for t in range(n):
        x[t] *= scale[t]


@njit(fastmath=False, cache=True, nogil=True)
def vexp(x, bits, n):
    """x[:n] = exp(x[:n]) in place, as a loop LLVM can vectorise (numba's math.exp is a scalar
    libm call, ~14 ns here): Cody-Waite range reduction x = k ln2 + r, degree-12 Taylor
    polynomial for exp(r), 2^k built from its IEEE bits (``bits``: int64 scratch of size >= n).
    Arguments are clamped to [-700, 700]; accuracy ~2 ulp (tested against math.exp). No
    fastmath (reassociation would undo the Cody-Waite split)."""
    _vexp_body(x, bits, n)


@njit(fastmath={"contract"}, cache=True, nogil=True)
def vexp_fma(x, bits, n):
    """``vexp`` with fused multiply-adds (each Horner step one FMA; contraction only): 1.5x
    faster at the same accuracy (tested), other last bits. Used by the MCMC's column kernel;
    ``vexp`` keeps the exact model's bits (LM, S/N, model images) as they were."""
    _vexp_body(x, bits, n)


@njit(**_JIT, inline="always")
def _prepass_comp(g, cm, k, slot, rw, cut):
    """``_prepass``'s work for component k, into rows slot ny .. slot ny + ny - 1 of ``rw``."""
    ny, nx, x0, y0, h = g.ny, g.nx, g.x0, g.y0, g.h
    jlo, jhi, ex = rw.jlo, rw.jhi, rw.ex
    c1 = cm.cx[k]
    c2 = cm.cy[k]
    Ak = cm.A[k]
    Bk = cm.B[k]
    Ck = cm.C[k]
    iS = 1.0 / cm.Syy[k]
    iA = 1.0 / Ak
    ck = cut[k]
    for i in range(ny):
        t = slot * ny + i
        dy = y0 + i * h - c2
        my = dy * dy * iS
        hw = math.sqrt(max(ck - my, 0.0) * iA)
        xc = c1 - Bk * dy * iA
        flo = max(np.ceil((xc - hw - x0) / h), 0.0)
        fhi = min(np.floor((xc + hw - x0) / h), nx - 1.0)
        flo = min(flo, nx - 1.0)
        fhi = max(fhi, -1.0)
        if not (my < ck):
            fhi = -1.0
        jlo[t] = np.int64(flo)
        jhi[t] = np.int64(fhi)
        dx = x0 + flo * h - c1
        ex[2 * t] = -0.5 * (Ak * dx * dx + 2.0 * Bk * dx * dy + Ck * dy * dy)
        ex[2 * t + 1] = -0.5 * (Ak * (2.0 * dx * h + h * h) + 2.0 * Bk * h * dy)


@njit(**_JIT)
def _prepass(g, cm, nc, rw, cut):
    """For every (component k < nc, row i) of the stamp ``g`` (``Grid``) and the components ``cm``
    (``Comps``): the pixel range [jlo, jhi] (``rw``: ``RowWork``) where the component exceeds
    the cut (jlo > jhi: none; the range is where the row's chi^2 = A (dx - dx*)^2 + dy^2/Syy
    is < cut[k]), and exp of the value at jlo and of the ratio to the next pixel, in
    ex[2 (k ny + i)], ex[2 (k ny + i) + 1]. All loops branch-free (vectorisable)."""
    for k in range(nc):
        _prepass_comp(g, cm, k, k, rw, cut)
    vexp(rw.ex, rw.bits, 2 * nc * g.ny)


@njit(**_JIT)
def _prepass_some(g, cm, comps, n, rw, cut):
    """``_prepass`` for the n components ``comps[:n]`` only (component comps[m] in rows
    m ny .. m ny + ny - 1): the column kernel's components that it leaves to the row kernel."""
    for m in range(n):
        _prepass_comp(g, cm, comps[m], m, rw, cut)
    vexp(rw.ex, rw.bits, 2 * n * g.ny)


@njit(**_JIT)
def _accumulate_row(buf, lo, hi, v0, r0, q):
    """buf[lo..hi] += v0 * prod of ratios (r0, r0 q, r0 q^2, ...): the component on one row.
    Four interleaved chains (pixels j, j+1, j+2, j+3; ratio over 4 pixels r^4 q^(4m+6),
    updated by q^16) break the multiply latency chain; narrow components (A h^2 > 40, where
    q^16 could underflow and r0^4 overflow; such ranges span <= 3 pixels) and short ranges use
    the plain two-multiply recurrence. Indices are unsigned (lo >= 0 always): numba then emits
    no negative-index wraparound per access (measured 1.6x on this loop)."""
    n = hi - lo + 1
    if n < 8 or q < 1e-17:
        val = v0
        r = r0
        for j in range(lo, hi + 1):
            buf[np.uint64(j)] += val
            val *= r
            r *= q
        return
    q2 = q * q
    q4 = q2 * q2
    q16 = q4 * q4
    q16 = q16 * q16
    a = v0
    b = a * r0
    c = b * r0 * q
    d = c * r0 * q2
    r4 = r0 * r0
    r4 = r4 * r4
    Ra = r4 * q4 * q2
    Rb = Ra * q4
    Rc = Rb * q4
    Rd = Rc * q4
    j = np.uint64(lo)
    end = np.uint64(hi + 1)
    one = np.uint64(1)
    two = np.uint64(2)
    three = np.uint64(3)
    four = np.uint64(4)
    while j + four <= end:
        buf[j] += a
        buf[j + one] += b
        buf[j + two] += c
        buf[j + three] += d
        a *= Ra
        b *= Rb
        c *= Rc
        d *= Rd
        Ra *= q16
        Rb *= q16
        Rc *= q16
        Rd *= q16
        j += four
    if j < end:
        buf[j] += a
    if j + one < end:
        buf[j + one] += b
    if j + two < end:
        buf[j + two] += c


@njit(**_JIT)
def _workspace(geoms, ncomp):
    """The row kernel's scratch (``RowWork``) for the largest stamp of ``geoms`` and ncomp
    (convolved) components."""
    maxnx = 1
    maxny = 1
    for s in range(geoms.shape[0]):
        maxny = max(maxny, int(geoms[s, G_NY]))
        maxnx = max(maxnx, int(geoms[s, G_NX]))
    m = ncomp * maxny
    return RowWork(np.zeros(maxnx), np.empty(m, np.int64), np.empty(m, np.int64), np.empty(2 * m),
                   np.empty(2 * m, np.int64))
