"""numba kernels: Gaussian-mixture model images, residuals and batched log-posteriors.

Stamps are passed packed: all pixels of all stamps of one fit in one flat float64 array
(``data``, ``wts``), and one row of ``geoms`` per stamp:

    geoms[s] = (ny, nx, offset, x0, y0, h, psf_var, sum_w_d2, sum_w_absd, sum_w)

(x0, y0) the sky position (arcsec) of pixel (0, 0), h the pixel scale, psf_var the per-axis PSF
variance added to each component, sum_w_d2 = sum(w d^2), sum_w_absd = sum(w |d|), sum_w =
sum(w) of the stamp (precomputed once).

Speed (see benchmarks/RESULTS.md):
* no exp per pixel. Log-posterior (``_stamp_cols``, the default): over the bounding box of a
  component's ellipse, row i+1 of the component is row i times S_j T_i, with S_j =
  exp(-B h dx_j) per column and T_{i+1} = T_i exp(-C h^2): one vectorisable loop per box row,
  v[:] *= S[:] T_i; model_row[:] += v[:] (two multiplies and an add per pixel and component,
  4 pixels per AVX2 instruction); it starts on the centre row (row recurrence along it, below)
  and runs down, then up. Components with |correlation| > RHO_MAX or A h^2, C h^2 > NARROW_MAX
  (range safety, see ``_stamp_cols``) send their stamp to the row kernel (``_stamp_cross``):
  along a pixel row a Gaussian is a geometric recurrence, g_{j+1} = g_j r_j, r_{j+1} = r_j q
  with q = exp(-A h^2) — two multiplies per pixel and component, plus two exps per row and
  component to start it (model images, residuals: always the row kernel);
* exact mode (tol = 0): each component is evaluated where its value exceeds
  exp(-CHI2_CUT / 2) = 1e-16 of its own peak (row kernel: ranges computed analytically from
  the row's conditional Gaussian, so no underflow/overflow in the recurrence; column kernel:
  the ellipse's bounding box, a superset). The model value ignored at any pixel is < 1e-16 of
  the sum of the component peaks, i.e. at the float64 rounding level of the model itself; the
  chi^2 is written as sum(w d^2) + sum_{model>0} w m (m - 2 d), so pixels where the model is
  negligible cost nothing;
* truncated mode (tol > 0, used by the MCMC, ``fit.MCMC_LOGL_TOL``): see "Truncation";
* one kernel call evaluates a whole batch of parameter vectors (all emcee walkers of a
  half-step), priors included, so Python is entered once per half-step;
* single-threaded (``nogil``): parallelism is over galaxies.

Truncation (``logpost_batch(..., tol)``, ``_cuts``). Per stamp (tol_s = tol / n_stamps),
K = number of components, M = sum_k norm_k (>= the model's maximum: every component is <=
its peak norm_k), SW = sum w, SWD = sum w |d|; tau = min(tol_s / (2 K (SWD + M SW)),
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
Tested on noisy, masked stamps for random parameters (tests/test_gmix.py). The bound is
conservative: measured differences at tol = 1e-3 are ~1e-8.
fastmath omits 'nnan'/'ninf' so the prior's NaN/inf checks stay valid.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["CHI2_CUT", "NGEOM", "logpost_batch", "render_flat", "residuals_flat", "stretch_run", "vexp"]

#: components are evaluated where chi^2 < CHI2_CUT, i.e. value > exp(-CHI2_CUT/2) ~ 1e-16 peak
CHI2_CUT = 73.7
NGEOM = 10

_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}
_JIT = {"fastmath": _FM, "cache": True, "nogil": True}
_TWO_PI = 2.0 * math.pi


@njit(**_JIT)
def _setup(e1, e2, T, F, psf_var, h, pk, fk, A, B, C, Syy, norm, q):
    """Per-component inverse-covariance terms (quadratic form A dx^2 + 2B dx dy + C dy^2),
    marginal y variance, normalisation (F p_k / (2 pi sqrt det)) and row ratio factor q.
    Returns False when the parameters give no valid Gaussian."""
    esq = e1 * e1 + e2 * e2
    if not (esq < 1.0):
        return False
    fac = 2.0 / (1.0 + esq)
    d1 = fac * e1
    d2 = fac * e2
    for k in range(pk.size):
        half = 0.5 * T * fk[k]
        sxx = half * (1.0 + d1) + psf_var
        syy = half * (1.0 - d1) + psf_var
        sxy = half * d2
        det = sxx * syy - sxy * sxy
        if not (det > 0.0):
            return False
        idet = 1.0 / det
        A[k] = syy * idet
        B[k] = -sxy * idet
        C[k] = sxx * idet
        Syy[k] = syy
        norm[k] = F * pk[k] / (_TWO_PI * math.sqrt(det))
        q[k] = math.exp(-A[k] * h * h)
    return True


_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # Cody & Waite split of ln 2 (fdlibm's constants)
_LN2_LO = 1.90821492927058770002e-10
# Taylor coefficients 1/n! of exp on |r| <= ln2/2 (degree 12: truncation < 2e-16 relative)
_C = (1.0, 1.0, 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 720, 1 / 5040, 1 / 40320, 1 / 362880,
      1 / 3628800, 1 / 39916800, 1 / 479001600)


@njit(fastmath=False, cache=True, nogil=True)
def vexp(x, bits, n):
    """x[:n] = exp(x[:n]) in place, as a loop LLVM can vectorise (numba's math.exp is a scalar
    libm call, ~14 ns here): Cody-Waite range reduction x = k ln2 + r, degree-12 Taylor
    polynomial for exp(r), 2^k built from its IEEE bits (``bits``: int64 scratch of size >= n).
    Arguments are clamped to [-700, 700]; accuracy ~2 ulp (tested against math.exp)."""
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


@njit(**_JIT)
def _prepass(c1, c2, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, jlo, jhi, ex, bits, cut):
    """For every (component k, row i): the pixel range [jlo, jhi] where the component exceeds
    the cut (jlo > jhi: none; the range is where the row's chi^2 = A (dx - dx*)^2 + dy^2/Syy
    is < cut[k]), and exp of the value at jlo and of the ratio to the next pixel, in
    ex[2 (k ny + i)], ex[2 (k ny + i) + 1]. All loops branch-free (vectorisable)."""
    for k in range(ncomp):
        Ak = A[k]
        Bk = B[k]
        Ck = C[k]
        iS = 1.0 / Syy[k]
        iA = 1.0 / Ak
        ck = cut[k]
        for i in range(ny):
            t = k * ny + i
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
    vexp(ex, bits, 2 * ncomp * ny)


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
def _stamp_cross(c1, c2, data, wts, off, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, norm, q, buf,
                 jlo, jhi, ex, bits, cut):
    """sum over the stamp of w m (m - 2 d) (chi^2 minus sum w d^2)."""
    _prepass(c1, c2, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, jlo, jhi, ex, bits, cut)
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
NEX_COL = 8


@njit(**_JIT)
def _stamp_cols(c1, c2, data, wts, off, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, norm, q,
                mbuf, v, w, S, Si, ex, bits, box, cut):
    """Same quantity as ``_stamp_cross`` (sum over the stamp of w m (m - 2 d)), computed with
    SIMD-friendly column recurrences; returns NaN (and touches nothing) where not applicable.

    Component k is evaluated over the bounding box (clipped to the stamp) of its ellipse
    chi^2 < cut[k] (CHI2_CUT in exact mode; see "Truncation"), i.e. |dx| <= sqrt(cut Sxx),
    |dy| <= sqrt(cut Syy): a superset of the row kernel's pixels, so every dropped value is
    again < norm_k exp(-cut[k]/2) (the extra box pixels are simply evaluated). From row i to
    row i+1 the exponent changes by -B h dx_j - C h (dy_i + h/2): the value of column j is
    multiplied by S_j T_i with S_j = exp(-B h dx_j) (fixed per column) and T_i
    (T_{i+1} = T_i exp(-C h^2)), so a whole box row is v[:] *= S[:] * T_i; mbuf_row[:] += v[:]
    (independent across j: vectorised by LLVM; two rows per sweep). The recurrence starts on
    the box row nearest the centre (values from the row recurrence along it; the same row for
    all components) and runs down, then up (factors 1/S_j, 1/T_{i-1}).

    Range safety (cut[k] <= CHI2_CUT): in the box chi^2 <= 2 cut / (1 - |rho|) (corners), rho
    the component's correlation coefficient, so with |rho| <= RHO_MAX every box value is
    >= exp(-CHI2_CUT / (1 - RHO_MAX)) ~ 1e-214 of the peak (no underflow to 0 or denormals);
    the per-row/per-column factors are bounded by exp(sqrt(NARROW_MAX CHI2_CUT / (1 - rho^2)))
    < 1e51 (no overflow). Rounding: <= ~2 multiplies per row step (<= ny steps): relative error
    ~ 4 ny eps of the value (tested against the exact model and the row kernel)."""
    h2 = h * h
    uilo = ny
    uihi = -1
    ujlo = nx
    ujhi = -1
    for k in range(ncomp):
        Ak = A[k]
        Bk = B[k]
        Ck = C[k]
        if not (Bk * Bk <= RHO_MAX * RHO_MAX * Ak * Ck and Ak * h2 <= NARROW_MAX
                and Ck * h2 <= NARROW_MAX):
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
        fic = min(max(np.floor((c2 - y0) / h + 0.5), film), max(fihi, film))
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
        dy = y0 + fic * h - c2
        dx = x0 + fjlo * h - c1
        t = NEX_COL * k
        ex[t] = -0.5 * (Ak * dx * dx + 2.0 * Bk * dx * dy + Ck * dy * dy)
        ex[t + 1] = -0.5 * (Ak * (2.0 * dx * h + h2) + 2.0 * Bk * h * dy)
        ex[t + 2] = -Bk * h * dx
        ex[t + 3] = -Bk * h2
        ex[t + 4] = -0.5 * Ck * (2.0 * dy * h + h2)
        ex[t + 5] = -Ck * h2
        ex[t + 6] = 0.5 * Ck * (2.0 * dy * h - h2)
        ex[t + 7] = 0.0
    if uihi < 0:
        return 0.0
    vexp(ex, bits, NEX_COL * ncomp)
    for k in range(ncomp):
        ilo = box[4 * k]
        ihi = box[4 * k + 1]
        if ilo > ihi:
            continue
        jlo = box[4 * k + 2]
        jhi = box[4 * k + 3]
        nb = jhi - jlo + 1
        t = NEX_COL * k
        c2i = (c2 - y0) / h + 0.5
        ic = int(min(max(np.floor(c2i), ilo * 1.0), ihi * 1.0))
        # centre row: plain two-multiply recurrence along the row; column factors
        val = norm[k] * ex[t]
        r = ex[t + 1]
        qk = q[k]
        sv = ex[t + 2]
        sr = ex[t + 3]
        siv = 1.0 / sv
        sir = 1.0 / sr
        for j in range(nb):  # independent multiply chains (latency-bound, run in parallel)
            v[j] = val
            w[j] = val
            S[j] = sv
            Si[j] = siv
            val *= r
            r *= qk
            sv *= sr
            siv *= sir
        row = mbuf[ic * nx + jlo: ic * nx + jlo + nb]
        for j in range(nb):
            row[j] += v[j]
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
        U = ex[t + 6]
        i = ic - 1
        while i - 1 >= ilo:
            U2 = U * qc
            row = mbuf[i * nx + jlo: i * nx + jlo + nb]
            row2 = mbuf[(i - 1) * nx + jlo: (i - 1) * nx + jlo + nb]
            for j in range(nb):
                sj = Si[j]
                x = w[j] * (sj * U)
                y = x * (sj * U2)
                w[j] = y
                row[j] += x
                row2[j] += y
            U = U2 * qc
            i -= 2
        if i >= ilo:
            row = mbuf[i * nx + jlo: i * nx + jlo + nb]
            for j in range(nb):
                x = w[j] * (Si[j] * U)
                w[j] = x
                row[j] += x
    acc = 0.0
    n = ujhi - ujlo + 1
    for i in range(uilo, uihi + 1):
        b = i * nx + ujlo
        mrow = mbuf[b: b + n]
        drow = data[off + b: off + b + n]
        wrow = wts[off + b: off + b + n]
        for j in range(n):
            m = mrow[j]
            acc += wrow[j] * m * (m - 2.0 * drow[j])
            mrow[j] = 0.0
    return acc


@njit(**_JIT)
def _render_stamp(c1, c2, out, off, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, norm, q,
                  jlo, jhi, ex, bits, cut):
    """out[off + i*nx + j] += model (out must be zeroed by the caller)."""
    _prepass(c1, c2, ny, nx, x0, y0, h, ncomp, A, B, C, Syy, jlo, jhi, ex, bits, cut)
    for i in range(ny):
        row = out[off + i * nx: off + (i + 1) * nx]
        for k in range(ncomp):
            t = k * ny + i
            if jlo[t] > jhi[t]:
                continue
            _accumulate_row(row, jlo[t], jhi[t], norm[k] * ex[2 * t], ex[2 * t + 1], q[k])


@njit(**_JIT)
def _workspace(geoms, ncomp):
    maxnx = 1
    maxny = 1
    for s in range(geoms.shape[0]):
        maxny = max(maxny, int(geoms[s, 0]))
        maxnx = max(maxnx, int(geoms[s, 1]))
    m = ncomp * maxny
    return (np.zeros(maxnx), np.empty(m, np.int64), np.empty(m, np.int64), np.empty(2 * m),
            np.empty(2 * m, np.int64))


@njit(**_JIT)
def _cuts(tol, sum_w_absd, sum_w, ncomp, norm, cut):
    """Per-component chi^2 cuts such that truncating the stamp's model changes its
    log-likelihood by at most ``tol`` (proof in the module docstring, "Truncation"):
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

    prior = (sigma_c, T_max, F_max): c1, c2 ~ Normal(0, sigma_c); (e1, e2) uniform in the open
    unit disk; T uniform in [0, T_max]; F uniform in [0, F_max]; outside: -inf.
    Likelihood: -0.5 sum_stamps sum_pixels w (d - m)^2.
    """
    nw = pars.shape[0]
    nst = geoms.shape[0]
    ncomp = pk.size
    A = np.empty(ncomp)
    B = np.empty(ncomp)
    C = np.empty(ncomp)
    Syy = np.empty(ncomp)
    norm = np.empty(ncomp)
    q = np.empty(ncomp)
    buf, jlo, jhi, ex, bits = _workspace(geoms, ncomp)
    maxnx = buf.size
    maxpix = 1
    for s in range(nst):
        maxpix = max(maxpix, int(geoms[s, 0]) * int(geoms[s, 1]))
    mbuf = np.zeros(maxpix)
    cv = np.empty(maxnx)
    cw = np.empty(maxnx)
    cS = np.empty(maxnx)
    cSi = np.empty(maxnx)
    cex = np.empty(NEX_COL * ncomp)
    cbits = np.empty(NEX_COL * ncomp, np.int64)
    box = np.empty(4 * ncomp, np.int64)
    cut = np.full(ncomp, CHI2_CUT)
    tol_s = tol / nst
    isc2 = 1.0 / (prior[0] * prior[0])
    tmax = prior[1]
    fmax = prior[2]
    for iw in range(nw):
        c1 = pars[iw, 0]
        c2 = pars[iw, 1]
        e1 = pars[iw, 2]
        e2 = pars[iw, 3]
        T = pars[iw, 4]
        F = pars[iw, 5]
        if not (
            T >= 0.0 and T <= tmax and F >= 0.0 and F <= fmax
            and e1 * e1 + e2 * e2 < 1.0 and math.isfinite(c1) and math.isfinite(c2)
        ):
            out[iw] = -np.inf
            continue
        lp = -0.5 * (c1 * c1 + c2 * c2) * isc2
        chi2 = 0.0
        ok = True
        for s in range(nst):
            ny = int(geoms[s, 0])
            nx = int(geoms[s, 1])
            off = int(geoms[s, 2])
            h = geoms[s, 5]
            if not _setup(e1, e2, T, F, geoms[s, 6], h, pk, fk, A, B, C, Syy, norm, q):
                ok = False
                break
            if tol_s > 0.0:
                _cuts(tol_s, geoms[s, 8], geoms[s, 9], ncomp, norm, cut)
            cr = _stamp_cols(c1, c2, data, wts, off, ny, nx, geoms[s, 3], geoms[s, 4], h,
                             ncomp, A, B, C, Syy, norm, q, mbuf, cv, cw, cS, cSi, cex, cbits, box,
                             cut)
            if cr != cr:  # column kernel not applicable (very elongated / narrow component)
                cr = _stamp_cross(
                    c1, c2, data, wts, off, ny, nx, geoms[s, 3], geoms[s, 4], h,
                    ncomp, A, B, C, Syy, norm, q, buf, jlo, jhi, ex, bits, cut,
                )
            chi2 += geoms[s, 7] + cr
        out[iw] = lp - 0.5 * chi2 if ok else -np.inf


@njit(**_JIT)
def render_flat(par, geoms, pk, fk, out):
    """Model images of all stamps for one parameter vector into the flat ``out`` (overwritten).
    Returns False (out undefined) for parameters giving no valid Gaussian."""
    ncomp = pk.size
    A = np.empty(ncomp)
    B = np.empty(ncomp)
    C = np.empty(ncomp)
    Syy = np.empty(ncomp)
    norm = np.empty(ncomp)
    q = np.empty(ncomp)
    buf, jlo, jhi, ex, bits = _workspace(geoms, ncomp)
    cut = np.full(ncomp, CHI2_CUT)
    out[:] = 0.0
    for s in range(geoms.shape[0]):
        h = geoms[s, 5]
        if not _setup(par[2], par[3], par[4], par[5], geoms[s, 6], h, pk, fk, A, B, C, Syy, norm, q):
            return False
        _render_stamp(
            par[0], par[1], out, int(geoms[s, 2]), int(geoms[s, 0]), int(geoms[s, 1]),
            geoms[s, 3], geoms[s, 4], h, ncomp, A, B, C, Syy, norm, q, jlo, jhi, ex, bits, cut,
        )
    return True


@njit(**_JIT)
def residuals_flat(par, data, sqrtw, geoms, pk, fk, model, out):
    """out[:npix] = sqrt(w) (d - m) for all stamps; ``model`` is scratch of the same size.
    Returns False for parameters giving no valid Gaussian."""
    if not render_flat(par, geoms, pk, fk, model):
        return False
    for n in range(data.size):
        out[n] = sqrtw[n] * (data[n] - model[n])
    return True


@njit(**_JIT)
def stretch_run(p0, nburn, nsteps, a, uz, uj, ua, data, wts, geoms, pk, fk, prior, tol, chain,
                nacc):
    """Affine-invariant ensemble sampling with the stretch move of Goodman & Weare (2010,
    CAMCoS 5, 65), parallel red-blue version (their section 5; the move emcee uses by default),
    written from the paper, entirely in numba (no Python per step).

    Per step, each half of the ensemble (walkers [0, n/2), then [n/2, n)) is moved against the
    other's current positions: for walker k, partner j uniform in the other half,
    z = ((a - 1) u + 1)^2 / a (density ~ 1/sqrt(z) on [1/a, a]), proposal y = x_j + z (x_k - x_j),
    accepted when log U < (ndim - 1) log z + log p(y) - log p(x_k).
    uz, uj, ua: (nburn + nsteps, nw) uniforms in [0, 1) for z, partner and acceptance (drawn by
    the caller from the galaxy's Generator). chain: (nsteps, nw, ndim) output; nacc: (nw,)
    accepted moves during the nsteps sampling steps."""
    nw, nd = p0.shape
    half = nw // 2
    x = p0.copy()
    lp = np.empty(nw)
    logpost_batch(x, data, wts, geoms, pk, fk, prior, tol, lp)
    prop = np.empty((half, nd))
    lpp = np.empty(half)
    zs = np.empty(half)
    nacc[:] = 0
    for step in range(nburn + nsteps):
        for s in range(2):
            first = s * half
            other = (1 - s) * half
            for m in range(half):
                k = first + m
                j = other + min(int(uj[step, k] * half), half - 1)
                u = uz[step, k]
                z = ((a - 1.0) * u + 1.0) ** 2 / a
                zs[m] = z
                for d in range(nd):
                    prop[m, d] = x[j, d] + z * (x[k, d] - x[j, d])
            logpost_batch(prop, data, wts, geoms, pk, fk, prior, tol, lpp)
            for m in range(half):
                k = first + m
                dl = (nd - 1.0) * math.log(zs[m]) + lpp[m] - lp[k]
                if lpp[m] > -np.inf and math.log(max(ua[step, k], 1e-300)) < dl:
                    for d in range(nd):
                        x[k, d] = prop[m, d]
                    lp[k] = lpp[m]
                    if step >= nburn:
                        nacc[k] += 1
        if step >= nburn:
            for k in range(nw):
                for d in range(nd):
                    chain[step - nburn, k, d] = x[k, d]
