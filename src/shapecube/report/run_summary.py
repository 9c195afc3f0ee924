"""The short text summary printed at the end of ``shapecube run``."""

from __future__ import annotations

import warnings

import numpy as np
import xarray as xr

__all__ = ["quick_summary"]


def quick_summary(cube: xr.Dataset) -> str:
    """Per method: galaxies fitted, flagged fraction, median Delta_e, median S/N, the scatter of
    e - e_lensed, and m, c of a single-cell calibration over the whole cube (20 shear bins;
    too few galaxies for the paper's grids in a quick run)."""
    from shapecube.analysis.calibration import calibrate
    from shapecube.analysis.grids import min_galaxies

    v = cube[["e", "e_err", "s2n", "fit_flags", "e_lensed", "mag", "size"]].compute()
    lines = [f"{v.sizes['galaxy']} galaxies, magnitudes {float(v.mag.min()):.2f}-{float(v.mag.max()):.2f}"]
    cal = None
    need = min_galaxies(1, 20)
    if v.sizes["galaxy"] < need:
        lines.append(f"(m and c left out: a single-cell calibration needs at least {need} galaxies, "
                     f"this run has {v.sizes['galaxy']})")
    else:
        try:
            lo_m, hi_m = float(v.mag.min()), float(v.mag.max())
            lo_s, hi_s = float(v["size"].min()), float(v["size"].max())
            cal = calibrate(cube, edges=(np.array([lo_m, hi_m + 1e-9]), np.array([lo_s, hi_s * (1 + 1e-9)])))
        except Exception as err:  # a quick look must not fail on the calibration
            lines.append(f"(m and c left out: {str(err).split(';')[0]})")
    lines.append(f"{'method':9s} {'flagged':>8s} {'med Delta_e':>11s} {'med S/N':>8s} {'rms(e-e_lensed)':>15s}"
                 f" {'m':>16s} {'c':>16s}")
    for method in v.method.values:
        sub = v.sel({"method": method})
        good = (sub.fit_flags == 0).values
        d = (sub.e - v.e_lensed).values[good]
        with warnings.catch_warnings():  # every fit flagged: NaN columns, no "Mean of empty slice"
            warnings.simplefilter("ignore", RuntimeWarning)
            row = (f"{str(method):9s} {1 - good.mean():8.1%} {np.nanmedian(sub.e_err.values[good]):11.4f} "
                   f"{np.nanmedian(sub.s2n.values[good]):8.1f} {np.sqrt(np.nanmean(d**2)):15.4f}")
        if cal is not None:
            c = cal.sel({"method": method}).squeeze()
            row += f" {float(c.m):+7.3f}±{float(c.m_err):.3f}  {float(c.c):+8.4f}±{float(c.c_err):.4f}"
        lines.append(row)
    return "\n".join(lines)
