"""The registration-error scan of the realistic-PSF study (docs/results/realistic-psf.md): what an
error in the frames' assumed offsets costs each method, paired against the scan's error-free run.

Every run of the scan holds the same galaxies, noise and frames (``sim.registration = random``);
only ``sim.registration_error`` differs, the fitter's assumed offsets off by a Gaussian of that
rms per survey and axis. Per magnitude bin and method: delta_e (rms of e - e_true about the
line (1 + m) g + c; and 1.4826 x MAD), m, and the paired inflation delta_e / delta_e(0), from
``shapecube.analysis.blends.blending`` (its paired multinomial bootstrap applies to any two
cubes of the same galaxies), plus the joint-pixel gain over catalogue combination.

Usage: python registration.py CATALOGUE_DIR [--bootstrap 200] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from shapecube.analysis.blends import blending
from shapecube.report.markdown import plus_minus
from shapecube.store.group import open_cube

ERRORS = ("0", "0.01", "0.03", "0.05")
MAG = [20.0, 23.0, 24.0, 24.5, 25.2]
ALL = [20.0, 25.2]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("catalogues", type=Path)
    p.add_argument("--bootstrap", type=int, default=200)
    p.add_argument("--json", type=Path)
    a = p.parse_args(argv)
    ref = open_cube(a.catalogues / "reg-0.zarr").load()
    lines, record = [], {}
    cols = [("delta_e", "catcomb"), ("delta_e", "jointpix"), ("inflation", "lsst"), ("inflation", "euclid"),
            ("inflation", "catcomb"), ("inflation", "jointpix"), ("m", "jointpix")]
    for edges, title in ((ALL, "all magnitudes"), (MAG, "per magnitude bin")):
        lines += [f"**{title}** (delta_e: rms about the bias line; inflation: paired ratio to registration error 0; "
                  "gain: (delta_e^catcomb - delta_e^jointpix) / delta_e^jointpix)", ""]
        lines += ["| error (\") | mag | n | " + " | ".join(f"{q} {m}" for q, m in cols) + " | jointpix gain |"]
        lines += ["| --- " * (3 + len(cols) + 1) + "|"]
        for err in ERRORS:
            ds = open_cube(a.catalogues / f"reg-{err}.zarr").load()
            res = blending(ds, by="mag", edges=edges, reference=ref, n_bootstrap=a.bootstrap, seed=0)
            record.setdefault(err, {})[title] = {k: res[k].values.tolist() for k in res.data_vars}
            for i in range(len(edges) - 1):
                r = res.isel(bin=i)
                cells = [plus_minus(float(r[q].sel({"method": m})), float(r[f"{q}_err"].sel({"method": m})))
                         for q, m in cols]
                cells.append(plus_minus(float(r["jointpix_gain"]), float(r["jointpix_gain_err"])))
                n = int(np.min(r["n_galaxies"].values))
                lines.append(f"| {err} | {edges[i]:g}-{edges[i + 1]:g} | {n:,} | " + " | ".join(cells) + " |")
        lines.append("")
    print("\n".join(lines))
    if a.json:
        a.json.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
