"""The tables of the blended-scenes study (docs/results/blends.md) from its stores (run.sh).

Every number comes from ``shapecube.analysis.blends.blending`` (per-bin m, c, delta_e with a
paired bootstrap against a reference cube of the same galaxies) and
``shapecube.analysis.blends.detection_fractions``; N_eff of each run against the isolated one
(paired bootstrap) from the headline's chain (``shapecube.analysis.calibration``, ``.neff``); the
N_eff gains between methods within a run come from ``shapecube compare`` (its command is printed
at the end). Stores that are missing or unfinished are skipped and named.

Usage: python analyse.py STUDY_DIR [--out tables.md] [--json tables.json] [--bootstrap 200]
    [--neff-bootstrap 100]
"""

from __future__ import annotations

import argparse
import json
import numbers
from pathlib import Path

from shapecube.analysis.blends import blending, detection_fractions
from shapecube.analysis.pending import pending_count
from shapecube.report.figures import blend_figure
from shapecube.report.markdown import blend_table, plus_minus
from shapecube.schema import METHODS
from shapecube.store.group import open_cube

BLENDED = ("pairs-multi", "pairs-none", "pairs-sep-multi", "field-multi", "field-sep-multi")
SEPARATION = [0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.5]  # LSST PSF FWHM (0.7"); the pairs' 0.2-3" is 0.29-4.3
COARSE = [0.25, 1.0, 2.0, 4.5]
FLUX = [0.0, 0.1, 0.3, 1.0, 3.0, 10.0, 1e6]
WIDE = [0.0, 1e3]
NEAR_FAR = [0.0, 4.5, 1e3]  # a neighbour within 4.5 LSST FWHM (3.15") or none: in a field, the latter are alone


def _open(study: Path, name: str):
    path = study / f"{name}.zarr"
    if not path.exists():
        return None, f"{name}: no store"
    ds = open_cube(path)
    pending, n = pending_count(ds)
    if pending:
        return None, f"{name}: {pending:,} of {n:,} galaxies pending"
    return ds.load(), None


def _table(res, value, title, extra=None):
    return [f"**{title}**", "", blend_table(res, value, extra), ""]


def _record(res):
    return {k: res[k].values.tolist() for k in res.data_vars} | {"bin_lo": res["bin_lo"].values.tolist(),
                                                                  "bin_hi": res["bin_hi"].values.tolist()}


#: the detection catalogue each single-catalogue method groups (catcomb combines two: left out)
OWN_CATALOGUE = {"lsst": "detection_lsst", "euclid": "detection_euclid", "jointpix": "detection_joint"}


def _by_outcome(detected, forced, iso, n_bootstrap, seed=0):
    """Table rows: per method, delta_e / delta_e(isolated) of the detection run and of the forced
    run over the same galaxies, split by the galaxy's outcome in its method's own catalogue
    (matched / unrecognised blend); delta_e the rms of both components of e - e_lensed over the
    galaxies flag-free in all three runs; errors the standard deviation over ``n_bootstrap``
    paired resamplings of those galaxies (the same indices in the three runs)."""
    import numpy as np

    from shapecube.report.markdown import plus_minus

    rng = np.random.default_rng(seed)
    rows = ["| method | recognised: n | detected / isolated | forced / isolated | merged: n | detected / isolated "
            "| forced / isolated |", "|---|---|---|---|---|---|---|"]
    for m, var in OWN_CATALOGUE.items():
        r = {k: ds.sel({"method": m}) for k, ds in (("det", detected), ("frc", forced), ("iso", iso))}
        ok = np.logical_and.reduce([r[k].fit_flags.values == 0 for k in r])
        sq = {k: ((r[k].e - r[k].e_lensed).values ** 2).mean(axis=-1) for k in r}  # per galaxy, both components
        cells = [m]
        for code in (0, 1):  # detect.MATCHED, detect.BLENDED
            idx = np.flatnonzero(ok & (detected[var].values == code))
            boot = rng.integers(0, idx.size, (n_bootstrap, idx.size))
            cells.append(f"{idx.size:,}")
            for k in ("det", "frc"):
                ratio = np.sqrt(sq[k][idx].mean() / sq["iso"][idx].mean())
                err = np.std(np.sqrt(sq[k][idx][boot].mean(axis=1) / sq["iso"][idx][boot].mean(axis=1)))
                cells.append(plus_minus(float(ratio), float(err)))
        rows.append("| " + " | ".join(cells) + " |")
    return rows


#: true-magnitude windows of the N_eff comparison (the headline's two and the whole sample)
NEFF_WINDOWS = ((24.25, 24.75), (24.5, 25.2), (20.0, 25.2))


def _neff_windows(cube, edges, resample, cal_bootstrap):
    """[window, method] N_eff of ``cube`` (the headline's chain: the precision calibration on
    ``edges``, each galaxy's delta_e from its cell, N_eff summed over the window), on the galaxy
    indices ``resample`` (with repeats; None: all)."""
    import numpy as np

    from shapecube.analysis.calibration import calibrate, with_delta_e
    from shapecube.analysis.neff import neff

    n = cube.sizes["galaxy"]
    counts = None if resample is None else np.bincount(resample, minlength=n)
    cal = calibrate(cube, edges=edges, n_bootstrap=cal_bootstrap, counts=counts)
    if resample is not None:
        cube = cube.isel(galaxy=resample).assign_coords(galaxy=np.arange(len(resample)))
    cube = with_delta_e(cube, cal)
    return np.array([neff(cube, mag_edges=[lo, hi])["neff"].isel(mag_bin=0).sel({"method": list(METHODS)}).values
                     for lo, hi in NEFF_WINDOWS])


def _neff_against(cubes, iso, n_bootstrap, seed=0):
    """Table rows: per blended run and method, N_eff(run) / N_eff(isolated) of the same galaxies in
    each of :data:`NEFF_WINDOWS`; errors the standard deviation over ``n_bootstrap`` paired
    resamplings (the same galaxy indices in every run, each calibrated anew with 10 internal
    resamplings, as ``shapecube compare``'s bootstrap). The precision grid (14 x 5) is the
    isolated run's, for all runs (the same truth)."""
    import numpy as np

    from shapecube.analysis.headline import precision_edges
    from shapecube.report.markdown import plus_minus

    need = ["mag", "size", "g_true", "e_true", "e", "e_err", "s2n", "fit_flags"]
    subs = {"isolated": iso[need].load(), **{k: ds[need].load() for k, ds in cubes.items()}}
    edges = precision_edges(subs["isolated"], (14, 5))
    nominal = {k: _neff_windows(c, edges, None, 50) for k, c in subs.items()}
    n = iso.sizes["galaxy"]
    rng = np.random.default_rng(seed)
    reps = {k: [] for k in cubes}
    for _ in range(n_bootstrap):
        idx = rng.integers(0, n, n)
        ref = _neff_windows(subs["isolated"], edges, idx, 10)
        for k in cubes:
            reps[k].append(_neff_windows(subs[k], edges, idx, 10) / ref)
    head = " | ".join(f"{m}, {lo:g}-{hi:g}" for lo, hi in NEFF_WINDOWS for m in METHODS)
    rows = [f"| run | {head} |", "|---|" + "---|" * (len(NEFF_WINDOWS) * len(METHODS))]
    record = {}
    for k in cubes:
        ratio, err = nominal[k] / nominal["isolated"], np.std(np.array(reps[k]), axis=0, ddof=1)
        record[k] = {"windows": NEFF_WINDOWS, "methods": list(METHODS), "ratio": ratio.tolist(), "error": err.tolist(),
                     "neff": nominal[k].tolist(), "neff_isolated": nominal["isolated"].tolist()}
        cells = [plus_minus(float(ratio[w, j]), float(err[w, j])) for w in range(len(NEFF_WINDOWS))
                 for j in range(len(METHODS))]
        rows.append(f"| {k} | " + " | ".join(cells) + " |")
    return rows, record


def _rounded(x, digits=12):
    """The record with every float at ``digits`` significant digits: the tables' numbers without
    the last-bit differences of numpy's summation between machines (which rewrote the whole file)."""
    if isinstance(x, dict):
        return {k: _rounded(v, digits) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_rounded(v, digits) for v in x]
    if isinstance(x, bool | str) or x is None:
        return x
    if isinstance(x, numbers.Integral):
        return int(x)
    return float(f"{float(x):.{digits}g}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", type=Path)
    p.add_argument("--out", type=Path, default=Path(__file__).with_name("tables.md"))
    p.add_argument("--json", type=Path, default=Path(__file__).with_name("tables.json"))
    p.add_argument("--bootstrap", type=int, default=200)
    p.add_argument("--neff-bootstrap", type=int, default=100,
                   help="paired resamplings of the N_eff ratios to the isolated run (each recalibrates every run)")
    a = p.parse_args(argv)
    iso, why = _open(a.study, "isolated")
    if iso is None:
        raise SystemExit(f"the reference store is needed first ({why})")
    lines, record, skipped = ["# Blended-scenes study: tables", "",
                              f"Made by `docs/results/blends/analyse.py` from the stores of `run.sh`; "
                              f"{a.bootstrap} bootstrap resamplings (paired with the isolated reference).", ""], {}, []
    cubes = {}
    for name in BLENDED:
        ds, why = _open(a.study, name)
        if ds is None:
            skipped.append(why)
            continue
        cubes[name] = ds
        kw = dict(reference=iso, n_bootstrap=a.bootstrap, seed=0)
        lines += [f"## {name} ({ds.sizes['galaxy']:,} galaxies)", ""]
        whole = blending(ds, by="separation", edges=WIDE, **kw)
        sep = blending(ds, by="separation", edges=SEPARATION, **kw)
        coarse = blending(ds, by="separation", edges=COARSE, **kw)
        flux = blending(ds, by="flux_ratio", edges=FLUX, **kw)
        for res, what in ((sep, "separation"), (flux, "flux_ratio")):
            blend_figure(res).savefig(a.out.with_name(f"{name}-{what}.png"), dpi=110, bbox_inches="tight")
        record[name] = {"whole": _record(whole), "separation": _record(sep), "coarse": _record(coarse),
                        "flux_ratio": _record(flux)}
        lines += _table(whole, "inflation", "error inflation delta_e / delta_e(isolated), all galaxies",
                        ("jointpix gain (isolated)", "jointpix_gain_ref"))
        lines += _table(whole, "inflation_mad", "the same with the outlier-proof MAD: delta_e_mad / delta_e_mad(isolated)",
                        ("jointpix gain (MAD, isolated)", "jointpix_gain_mad_ref"))
        lines += _table(whole, "delta_e", "delta_e, all galaxies", ("jointpix gain", "jointpix_gain"))
        lines += _table(whole, "delta_e_mad", "delta_e_mad, all galaxies",
                        ("jointpix gain (MAD)", "jointpix_gain_mad"))
        lines += _table(sep, "inflation", "error inflation against separation (LSST PSF FWHM)",
                        ("jointpix gain", "jointpix_gain"))
        lines += _table(sep, "inflation_mad", "the same with the MAD",
                        ("jointpix gain (MAD)", "jointpix_gain_mad"))
        lines += _table(flux, "inflation", "error inflation against the neighbour's flux ratio",
                        ("jointpix gain", "jointpix_gain"))
        if name.startswith("field"):
            near_far = blending(ds, by="separation", edges=NEAR_FAR, **kw)
            record[name]["near_far"] = _record(near_far)
            lines += _table(near_far, "inflation", "error inflation, nearest neighbour within 4.5 LSST FWHM (3.15\") "
                            "or beyond (alone on its stamps)", ("jointpix gain", "jointpix_gain"))
            lines += _table(near_far, "inflation_mad", "the same with the MAD", ("jointpix gain (MAD)", "jointpix_gain_mad"))
        lines += _table(coarse, "m", "m against separation (LSST PSF FWHM)")
        lines += _table(coarse, "m_ref", "m of the same galaxies isolated")
        for k, comp in enumerate(("c1", "c2")):
            lines += _table(coarse.isel(component=k), "c", f"{comp} (additive bias) against separation (LSST PSF FWHM)")
        excluded = {m: int(whole["n_excluded"].sel({"method": m}).sum()) for m in METHODS}
        lines += [f"flagged fits (excluded above): {excluded} of {ds.sizes['galaxy']:,}", ""]
        if "detection_joint" in ds:
            det = detection_fractions(ds)
            record[name]["detection"] = {k: float(det[k]) for k in det.data_vars}
            lines += ["**detection** (fractions of every galaxy of the truth)", "", "| catalogue | unrecognised blends | undetected |", "|---|---|---|"]
            for cat in ("lsst", "euclid", "joint"):
                lines.append(f"| {cat} | {plus_minus(float(det[f'fraction_blended_{cat}']), float(det[f'fraction_blended_{cat}_err']))} "
                             f"| {plus_minus(float(det[f'fraction_undetected_{cat}']), float(det[f'fraction_undetected_{cat}_err']))} |")
            lines.append("")
            rows = ["| separation | " + " | ".join(f"blended {c}" for c in ("lsst", "euclid", "joint")) + " |",
                    "|---|---|---|---|"]
            for i in range(sep.sizes["bin"]):
                b = sep.isel(bin=i)
                rows.append(f"| {float(b['bin_lo']):g}-{float(b['bin_hi']):g} | " + " | ".join(
                    plus_minus(float(b[f"fraction_blended_{c}"]), float(b[f"fraction_blended_{c}_err"])) for c in
                    ("lsst", "euclid", "joint")) + " |")
            lines += ["**unrecognised blends against separation (LSST PSF FWHM)**", ""] + rows + [""]
    for sep_name, forced_name in (("pairs-sep-multi", "pairs-multi"), ("field-sep-multi", "field-multi")):
        if sep_name in cubes and forced_name in cubes:
            res = blending(cubes[sep_name], by="separation", edges=SEPARATION, reference=cubes[forced_name],
                           n_bootstrap=a.bootstrap, seed=0)
            record[f"{sep_name}/{forced_name}"] = _record(res)
            lines += [f"## detection against forced positions: {sep_name} / {forced_name}", ""]
            lines += _table(res, "inflation", "delta_e(sep detection) / delta_e(forced), the same galaxies")
            lines += ["**delta_e / delta_e(isolated) by the galaxy's outcome in its method's catalogue**", "",
                      *_by_outcome(cubes[sep_name], cubes[forced_name], iso, a.bootstrap), ""]
    if cubes:
        rows, record["neff_against_isolated"] = _neff_against(cubes, iso, a.neff_bootstrap)
        lines += ["## N_eff against the same galaxies isolated", "",
                  f"N_eff(run) / N_eff(isolated) per method and true-magnitude window (the headline's chain: "
                  f"precision calibration on the isolated run's 14 x 5 grid, S/N > 10; {a.neff_bootstrap} paired "
                  f"bootstrap resamplings of the galaxies, each run recalibrated in each)", "", *rows, ""]
    if skipped:
        lines += ["Not in these tables (yet): " + "; ".join(skipped), ""]
    stores = " ".join(str(a.study / f"{n}.zarr") for n in ("isolated", *cubes))
    lines += ["N_eff and the headline numbers: `shapecube compare " + stores + " --out <dir> --precision-grid 14 5`", ""]
    a.out.write_text("\n".join(lines))
    a.json.write_text(json.dumps(_rounded(record), indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
