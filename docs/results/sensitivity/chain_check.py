"""Does the proxy chain give the paper chain's headline numbers? A paired comparison.

Two stores of the SAME galaxies (same seed: a run of N galaxies holds exactly the first N
galaxies of a longer run with that seed, truth, shears and noise included), fitted with two
chain settings. Both are analysed on the same precision grid (edges from the common truth);
the bootstrap draws the same galaxy indices for both in every replicate, so the error of the
difference carries none of the noise the two share (same images).

    python chain_check.py PROXY.zarr PAPER.zarr --galaxies 2048 --grid 5 2 --out chain_check.json

Prints and writes, per headline quantity: proxy value +/- error, paper-chain value +/- error,
the difference +/- its paired error and its z-score; and per-galaxy summaries (median ratio of
the fitters' e_err, z-scores of the e differences) per method.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import shapecube as sc
from shapecube.analysis.grids import grid_edges
from shapecube.analysis.headline import _in_memory, headline_values


def _load(path: str, n: int):
    ds = sc.open_cube(path)
    if ds.sizes["galaxy"] < n:
        raise SystemExit(f"{path} holds {ds.sizes['galaxy']} galaxies, fewer than {n}")
    return _in_memory(ds.isel(galaxy=slice(0, n)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("proxy")
    p.add_argument("paper")
    p.add_argument("--galaxies", type=int, default=2048)
    p.add_argument("--grid", type=int, nargs=2, default=(5, 2), metavar=("NMAG", "NSIZE"))
    p.add_argument("--bootstrap", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out")
    args = p.parse_args(argv)

    a, b = _load(args.proxy, args.galaxies), _load(args.paper, args.galaxies)
    for v in ("mag", "size", "g_true", "e_true"):
        if not np.array_equal(a[v].values, b[v].values):
            raise SystemExit(f"the two stores do not hold the same galaxies ({v} differs)")
    edges = grid_edges("precision", a["mag"].values, a["size"].values, *args.grid)
    nom = {k: headline_values(ds, edges) for k, ds in (("proxy", a), ("paper", b))}
    rng = np.random.default_rng(args.seed)
    reps = {k: {q: [] for q in nom["proxy"]} for k in nom}
    n = args.galaxies
    for _ in range(args.bootstrap):
        idx = rng.integers(0, n, n)
        for k, ds in (("proxy", a), ("paper", b)):
            vals = headline_values(ds, edges, n_bootstrap=10, resample=idx)
            for q in reps[k]:
                reps[k][q].append(vals.get(q, (None, np.nan))[1])

    rows = []
    for q in nom["proxy"]:
        ra, rb = np.asarray(reps["proxy"][q], float), np.asarray(reps["paper"][q], float)
        ok = np.isfinite(ra) & np.isfinite(rb)
        va, vb = nom["proxy"][q][1], nom["paper"][q][1]
        ea, eb = np.std(ra[ok], ddof=1), np.std(rb[ok], ddof=1)
        ed = np.std((rb - ra)[ok], ddof=1)
        rows.append({"quantity": q, "proxy": va, "proxy_err": ea, "paper": vb, "paper_err": eb,
                     "diff": vb - va, "diff_err": ed, "z": (vb - va) / ed if ed > 0 else np.nan,
                     "n_finite": int(ok.sum())})

    per_galaxy = {}
    good = (a["fit_flags"] == 0) & (b["fit_flags"] == 0)
    for m in sc.METHODS:
        ga, gb = a.sel({"method": m}), b.sel({"method": m})
        g = good.sel({"method": m}).values
        ratio = (ga["e_err"] / gb["e_err"]).values[g]
        z = ((ga["e"] - gb["e"]) / np.hypot(ga["e_err"], gb["e_err"])).values[g]
        per_galaxy[m] = {"n": int(g.sum()), "median_e_err_ratio_proxy_over_paper": float(np.nanmedian(ratio)),
                         "rms_z_e_difference": float(np.sqrt(np.nanmean(z**2))),
                         "mean_z_e_difference": float(np.nanmean(z))}

    print(f"{n} galaxies, precision grid {args.grid[0]} x {args.grid[1]}, {args.bootstrap} paired resamplings")
    print(f"{'quantity':60s} {'proxy':>16s} {'paper chain':>16s} {'paper - proxy':>18s} {'z':>6s}")
    for r in rows:
        print(f"{r['quantity'][:60]:60s} {r['proxy']:8.3f} ± {r['proxy_err']:5.3f} {r['paper']:8.3f} ± "
              f"{r['paper_err']:5.3f} {r['diff']:+9.3f} ± {r['diff_err']:5.3f} {r['z']:+6.2f}")
    for m, d in per_galaxy.items():
        print(f"{m:9s} n={d['n']:5d}  median e_err proxy/paper {d['median_e_err_ratio_proxy_over_paper']:.3f}  "
              f"e difference z: mean {d['mean_z_e_difference']:+.3f}, rms {d['rms_z_e_difference']:.3f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"galaxies": n, "grid": list(args.grid), "bootstrap": args.bootstrap, "seed": args.seed,
                       "proxy": args.proxy, "paper": args.paper, "rows": rows, "per_galaxy": per_galaxy},
                      f, indent=1, default=float)


if __name__ == "__main__":
    main()
