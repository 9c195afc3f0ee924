#!/usr/bin/env bash
# The blended-scenes study (docs/results/blends.md): every variant, in the order they are run.
# Usage: docs/results/blends/run.sh STUDY_DIR [VARIANT...]   (stores go to STUDY_DIR, outside the
# repository; each finished variant's catalogue to docs/results/blends/catalogues/, see ../study.sh)
# Resumable across sessions: a variant with a catalogue is skipped, an unfinished store resumes.
set -euo pipefail
source "$(dirname "$0")/../study.sh" "$@"   # S (the study dir), C (catalogues), VARIANTS, run
# the validated proxy chain of docs/results/sensitivity.md (stretch, 20 walkers x (100 + 100));
# shear rms 0.05 (the paper's 0.02 x 2.5: m's error per separation bin 2.5x smaller)
R="--seed 7 --sampler stretch --walkers 20 --burn 100 --steps 100 --chunk 256 --workers 2 --no-progress"
N="--galaxies 16384 --set sim.shear_sigma=0.05"     # 8,192 pairs; the same 16,384 galaxies in every variant
P="--set sim.scene=pairs"                            # separations uniform in 0.2-3" (the default), random angle
F="--set sim.scene=field"                            # 9.836 arcmin^-2 (the catalogue's own), tiles of 8: 2,048 tiles
run isolated          $N                                             # the reference: the same galaxies alone
run pairs-multi       $N $P --set fit.deblend=multi                  # forced positions, group fits
run pairs-none        $N $P                                          # forced, the paper's single fit, neighbours ignored
run pairs-sep-multi   $N $P --set fit.deblend=multi --set fit.detection=sep
run field-multi       $N $F --set fit.deblend=multi
run field-sep-multi   $N $F --set fit.deblend=multi --set fit.detection=sep
