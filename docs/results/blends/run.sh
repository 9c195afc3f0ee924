#!/usr/bin/env bash
# The blended-scenes study (docs/results/blends.md): every variant, in the order they are run.
# Usage: docs/results/blends/run.sh STUDY_DIR   (stores go there, outside the repository)
# Resumable: run it again after an interruption; a finished store is skipped by `shapecube run`
# (it resumes the pending chunks, of which there are none).
set -euo pipefail
S=${1:?usage: run.sh STUDY_DIR}
mkdir -p "$S"
# the validated proxy chain of docs/results/sensitivity.md (stretch, 20 walkers x (100 + 100));
# shear rms 0.05 (the paper's 0.02 x 2.5: m's error per separation bin 2.5x smaller)
R="--seed 7 --sampler stretch --walkers 20 --burn 100 --steps 100 --chunk 256 --workers 2 --no-progress"
N="--galaxies 16384 --set sim.shear_sigma=0.05"     # 8,192 pairs; the same 16,384 galaxies in every variant
P="--set sim.scene=pairs"                            # separations uniform in 0.2-3" (the default), random angle
F="--set sim.scene=field"                            # 9.836 arcmin^-2 (the catalogue's own), tiles of 8: 2,048 tiles
run() { local name=$1; shift; echo "== $name $(date -u +%H:%M:%S)"; /usr/bin/time -f "$name wall %e s user %U s sys %S s" \
        nice -n 19 shapecube run $R "$@" --store "$S/$name.zarr"; }
run isolated          $N                                             # the reference: the same galaxies alone
run pairs-multi       $N $P --set fit.deblend=multi                  # forced positions, group fits
run pairs-none        $N $P                                          # forced, the paper's single fit, neighbours ignored
run pairs-sep-multi   $N $P --set fit.deblend=multi --set fit.detection=sep
run field-multi       $N $F --set fit.deblend=multi
run field-sep-multi   $N $F --set fit.deblend=multi --set fit.detection=sep
