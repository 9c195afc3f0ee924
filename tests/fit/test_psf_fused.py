"""The column kernel's fused path for mixture-PSF stamps (``gmix.likelihood._cols_fused``: boxes
shared by several components swept together, the split form u_j P_i) against the per-component
column kernel it replaces (``_stamp_cols(..., fuse=False)``, the path of one-Gaussian PSFs) and
against brute-force numpy: the log-posterior must agree to 1e-12 relative (exact and truncated
cuts), through PSFs with a wide wing (its components then share the whole stamp as their box),
also on a registered (rotated) stamp and with per-pixel weights."""

import math

import numpy as np
import pytest
from gmix_reference import model_image_reference, psf_rows  # tests/fit/

from shapecube.fit.config import wcs_jacobian
from shapecube.fit.gmix import PsfMixture, StampSet
from shapecube.fit.gmix.likelihood import (
    NARROW_MAX,
    RHO_MAX,
    _col_workspace,
    _cuts,
    _mix_workspace,
    _stamp_cols,
    _stamp_cross,
    _stamp_mixed,
)
from shapecube.fit.gmix.mixture import (
    CHI2_CUT,
    G_JAC,
    G_NPSF,
    G_SUM_W,
    G_SUM_WABSD,
    G_SUM_WD2,
    G_WCONST,
    _comps,
    _grid,
    _setup,
    _to_pixel_frame,
    _workspace,
)
from shapecube.sim.survey import EUCLID, LSST

#: round 3-Gaussian PSFs with the widths of the realistic PSFs' EM fits (LSST Kolmogorov,
#: Euclid Airy; arcsec^2): the wing is wider than the stamp
PSF_K = PsfMixture([0.675, 0.27, 0.055], np.zeros((3, 2)),
                   [(0.0851, 0.0, 0.0851), (0.2457, 0.0, 0.2457), (1.423, 0.0, 1.423)])
PSF_A = PsfMixture([0.444, 0.471, 0.085], [(0.001, -0.002), (0.0, 0.0), (-0.003, 0.002)],
                   [(0.00372, 0.0002, 0.00380), (0.01815, -0.001, 0.0175), (0.7266, 0.01, 0.70)])
#: a narrow core (A h^2 > 39 for a point source on Euclid's 0.1" pixels: the first row's
#: two-chain form) with a wide wing
PSF_N = PsfMixture([0.7, 0.3], np.zeros((2, 2)), [(0.00024, 0.0, 0.00024), (0.5, 0.02, 0.45)])


def _stamps(rng, cases, truth):
    out = []
    for survey, psf, one_weight in cases:
        n = survey.stamp_size
        m = model_image_reference(truth, (n, n), survey.pixel_scale, psf=psf_rows(psf))
        sig = m.max() / 20
        d = m + rng.normal(0, sig, m.shape)
        w = np.full(m.shape, sig**-2.0) if one_weight else rng.uniform(0.5, 1.5, m.shape) / sig**2
        out.append((d, w, survey.pixel_scale, psf))
    return out


def _pars(rng, nw):
    pars = np.column_stack([
        rng.normal(0, 0.2, nw), rng.normal(0, 0.2, nw), rng.uniform(-0.6, 0.6, nw),
        rng.uniform(-0.6, 0.6, nw), np.exp(rng.uniform(np.log(1e-4), np.log(3.0), nw)),
        np.exp(rng.uniform(np.log(0.1), np.log(50.0), nw)),
    ])
    pars[:4, 4] = 1e-6  # point sources: the narrowest components
    pars[4:8, 2:4] = (0.0, 0.95)  # elongated: some components beyond RHO_MAX (row kernel)
    return pars


def _chi2_both(ss, par, tol):
    """Per stamp: chi^2 (sum w d^2 + the kernel's sum w m (m - 2d)) from the fused and the
    per-component column kernel (NaN: not applicable) at the cuts of ``tol``, from the
    per-component kernel at CHI2_CUT (the exact model; the row kernel's where that is not
    applicable), from the row kernel at the cuts of ``tol``, and the stamp's boxes' sharing: the
    largest number of components with one box (the fused path's groups; boxes as the
    per-component kernel has them, before ``_share_boxes``)."""
    geoms = ss.geoms
    nc_max = ss.pk.size * int(geoms[:, 6].max())
    cm = _comps(nc_max)
    cw = _col_workspace(geoms, nc_max)
    rw = _workspace(geoms, nc_max)
    mw = _mix_workspace(geoms, nc_max)
    out = []
    for s in range(geoms.shape[0]):
        cut = np.full(nc_max, CHI2_CUT)
        nc = _setup(*par, geoms, s, ss.pk, ss.fk, cm)
        assert nc > 0
        if geoms[s, G_JAC] != 0.0:
            _to_pixel_frame(geoms, s, cm, nc)
        if tol > 0:
            _cuts(tol, geoms[s, G_SUM_WABSD], geoms[s, G_SUM_W], nc, cm.norm, cut)
        g = _grid(geoms, s)
        a = _stamp_cols(ss.data, ss.wts, g, cm, nc, cw, cut, geoms[s, G_WCONST], int(geoms[s, G_NPSF]))
        if np.isnan(a):  # refused components: the mixture path (logpost_batch) takes _stamp_mixed
            a = _stamp_mixed(ss.data, ss.wts, g, cm, nc, cw, rw, mw, cut, geoms[s, G_WCONST], int(geoms[s, G_NPSF]))
        b = _stamp_cols(ss.data, ss.wts, g, cm, nc, cw, cut, geoms[s, G_WCONST], 1)
        exact = _stamp_cols(ss.data, ss.wts, g, cm, nc, cw, np.full(nc_max, CHI2_CUT), geoms[s, G_WCONST], 1)
        if np.isnan(exact):
            exact = _stamp_cross(ss.data, ss.wts, g, cm, nc, rw, np.full(nc_max, CHI2_CUT))
        cross = _stamp_cross(ss.data, ss.wts, g, cm, nc, rw, cut)
        assert not cw.mbuf.any()  # both leave the model buffer zeroed
        boxes = []
        for k in range(nc):  # the column kernel's boxes (clipped to the stamp), by their definition
            if not cut[k] > 0:
                continue
            hx = math.sqrt(cut[k] * cm.C[k] / (cm.A[k] * cm.C[k] - cm.B[k] ** 2))
            hy = math.sqrt(cut[k] * cm.Syy[k])
            box = (max(math.ceil((cm.cx[k] - hx - g.x0) / g.h), 0), min(math.floor((cm.cx[k] + hx - g.x0) / g.h), g.nx - 1),
                   max(math.ceil((cm.cy[k] - hy - g.y0) / g.h), 0), min(math.floor((cm.cy[k] + hy - g.y0) / g.h), g.ny - 1))
            if box[0] <= box[1] and box[2] <= box[3]:
                boxes.append(box)
        share = max((boxes.count(x) for x in boxes), default=0)
        narrow = bool(np.any(cm.A[:nc] * g.h**2 > 39.0))
        refused = ((cm.B[:nc] ** 2 > RHO_MAX**2 * cm.A[:nc] * cm.C[:nc]) | (cm.A[:nc] * g.h**2 > NARROW_MAX)
                   | (cm.C[:nc] * g.h**2 > NARROW_MAX))
        out.append((geoms[s, G_SUM_WD2] + a, geoms[s, G_SUM_WD2] + b, geoms[s, G_SUM_WD2] + exact,
                    geoms[s, G_SUM_WD2] + cross, share, narrow, bool(refused.any() and not refused.all())))
    return out


CASES = {
    "lsst": [(LSST, PSF_K, True)],
    "euclid": [(EUCLID, PSF_A, False)],
    "joint": [(LSST, PSF_K, False), (EUCLID, PSF_A, True)],
    "narrow-core": [(EUCLID, PSF_N, True)],
}


@pytest.mark.parametrize("tol", [0.0, 1e-3], ids=["exact", "truncated"])
@pytest.mark.parametrize("case", list(CASES))
def test_fused_column_kernel_agrees_with_per_component(case, tol):
    """Exact cuts: the fused path's chi^2 equals the per-component kernel's to 1e-12 relative
    (the same pixels, other roundings), or both are not applicable. Truncated: the fused path
    evaluates a superset of the per-component kernel's pixels (``_share_boxes`` gives some
    components their PSF neighbour's box), so both are within the truncation bound of the
    exact chi^2 (|d chi^2| <= 2 tol per stamp; the fused one not necessarily the closer: the
    dropped terms w m (m - 2d) have either sign), and the sharing happens. The cases cover
    shared boxes (the wing's components on the whole stamp), narrow components (the two-chain
    first row) and components the column kernel refuses: the per-component path (one-Gaussian
    stamps) then returns NaN, the mixture path (``_stamp_mixed``) evaluates those components with
    the row kernel's loops and the others in columns; its chi^2 must then equal the row kernel's (``_stamp_cross``,
    every component by rows) to 1e-12 relative (exact; the column components' boxes add only
    pixels below 1e-16 of their peaks) and be within the truncation bound (truncated)."""
    rng = np.random.default_rng(21)
    truth = np.array([0.02, -0.01, 0.2, -0.1, 0.2, 5.0])
    stamps = _stamps(rng, CASES[case], truth)
    ss = StampSet([s[0] for s in stamps], [s[1] for s in stamps], [s[2] for s in stamps],
                  psfs=[s[3] for s in stamps])
    nshared = nnarrow = nhybrid = nmixed = nwider = 0
    for par in _pars(rng, 40):
        if not np.isfinite(ss.log_prior(par[None])[0]):
            continue
        for a, b, exact, cross, share, narrow, mixed in _chi2_both(ss, par, tol / len(stamps)):
            if np.isnan(b):
                assert np.isfinite(a)
                if tol == 0:
                    assert abs(a - cross) <= 1e-12 * abs(cross), (par, a, cross)
                else:
                    bound = 2 * tol / len(stamps)
                    assert abs(a - exact) <= bound and abs(cross - exact) <= bound, (par, a, cross, exact)
                nhybrid += 1
                nmixed += mixed
                continue
            if tol == 0:
                assert abs(a - b) <= 1e-12 * abs(b), (par, a, b)
            else:
                bound = 2 * tol / len(stamps)
                assert abs(a - exact) <= bound and abs(b - exact) <= bound, (par, a, b, exact)
                nwider += abs(a - b) > 1e-12 * abs(b)
            nshared += share >= 2
            nnarrow += narrow
    assert nshared >= 20 and nhybrid >= 1 and nmixed >= 1  # some stamps with both kinds of component
    if tol > 0 and case != "narrow-core":
        assert nwider >= 1  # the box sharing happens
    if case == "narrow-core":
        assert nnarrow >= 3


@pytest.mark.parametrize("case", ["euclid", "joint"])
def test_fused_logpost_equals_brute_force(case):
    """log_posterior (exact) through the wide-wing mixtures, on a rotated and offset stamp as
    well (the fused path in the pixel frame), equals brute-force numpy."""
    rng = np.random.default_rng(22)
    truth = np.array([0.02, -0.01, 0.2, -0.1, 0.2, 5.0])
    stamps = _stamps(rng, CASES[case], truth)
    jac = [None] * len(stamps)
    jac[-1] = wcs_jacobian(stamps[-1][2], 0.3, (0.01, -0.02))
    ss = StampSet([s[0] for s in stamps], [s[1] for s in stamps], [s[2] for s in stamps],
                  psfs=[s[3] for s in stamps], jacobians=jac)
    pars = _pars(rng, 30)
    got = ss.log_posterior(pars)
    ref = np.empty(len(pars))
    for i, p in enumerate(pars):
        ref[i] = -0.5 * (p[0] ** 2 + p[1] ** 2) / ss.prior.sigma_c**2
        for (d, w, h, psf), J in zip(stamps, jac):
            m = model_image_reference(p, d.shape, h, psf=psf_rows(psf), jacobian=J)
            ref[i] -= 0.5 * np.sum(w * (d - m) ** 2)
    fin = np.isfinite(ss.log_prior(pars))
    assert fin.sum() >= 25 and np.array_equal(np.isfinite(got), fin)
    assert np.allclose(got[fin], ref[fin], rtol=1e-11, atol=1e-8)
