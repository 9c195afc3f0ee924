"""The headline table of sensitivity.md from compare.csv files: one row per run, the shrinkages
and N_eff gains as value ± error.

Usage: python headline_table.py [LABEL=]compare.csv ...
A LABEL replaces the run names of that file (for the compare.csv of a single store).
"""

import sys

import pandas as pd

COLS = {
    "mean shrinkage delta_e^lsst / delta_e^jointpix": "lsst/jp",
    "mean shrinkage delta_e^euclid / delta_e^jointpix": "euclid/jp",
    "mean shrinkage delta_e^catcomb / delta_e^jointpix": "cc/jp",
    "N_eff gain catcomb vs lsst at m ~ 24.5": "N_eff cc/lsst 24.5",
    "N_eff gain catcomb vs euclid at m ~ 24.5": "N_eff cc/euclid 24.5",
    "N_eff gain jointpix vs lsst at m ~ 24.5": "N_eff jp/lsst 24.5",
    "N_eff gain catcomb vs lsst, 24.5-25.2": "N_eff cc/lsst 24.5-25.2",
    "N_eff gain jointpix vs catcomb, 24.5-25.2": "N_eff jp/cc 24.5-25.2",
    "jointpix gain over catcomb, m > 24, 0.2\"-0.7\"": "jp/cc faint 0.2-0.7\"",
}


def fmt(q, v, e):
    if "N_eff" in COLS[q] or "faint" in COLS[q]:
        return f"{100 * v:+.1f} ± {100 * e:.1f}%"
    return f"{v:.2f} ± {e:.2f}"


print("| run | " + " | ".join(COLS.values()) + " |")
print("| --- |" + " --- |" * len(COLS))
for arg in sys.argv[1:]:
    label, _, path = arg.rpartition("=") if "=" in arg and not arg.endswith(".csv=") else ("", "", arg)
    d = pd.read_csv(path)
    for run, g in d.groupby("run", sort=False):
        g = g.set_index("quantity")
        name = label or f"`{run}`"
        print(f"| {name} | " + " | ".join(fmt(q, g.loc[q, "value"], g.loc[q, "error"]) for q in COLS) + " |")
print("| paper | 2.32 | 1.55 | 1.14 | ~+45-50% | ~+45-50% | ~+45-50% | ~+45-55% | ~+5% | ~+20% |")
