#!/usr/bin/env bash
# Reproduce docs/results/: the paper's pipeline at its chain settings (50 walkers x (300 + 200)
# steps) on N galaxies of the embedded COSMOS sample, then the figures, the summary table beside
# the paper's numbers, a Gelman-Rubin check and the cost.
#
#   scripts/reproduce.sh [N_GALAXIES] [STORE] [OUT]
#
# Resumable: run it again with the same arguments after an interruption.
set -euo pipefail
N=${1:-32768}
STORE=${2:-store/paper-$N.zarr}
OUT=${3:-docs/results}
GR=${GR:-"32 8"}   # Gelman-Rubin: galaxies, repeats (paper: 1024 32)
# docs/results was made with the stretch sampler (docs/results/report.md's fit_config: "sampler": "stretch"),
# not the package's default emcee (the paper's sampler, which now costs the same: benchmarks/RESULTS.md)
SAMPLER=${SAMPLER:-stretch}
shapecube run --preset paper --galaxies "$N" --chunk 64 --seed 1 --sampler "$SAMPLER" --store "$STORE"
# shellcheck disable=SC2086
shapecube report "$STORE" --out "$OUT" --gelman-rubin $GR
