#!/usr/bin/env bash
# The realistic-PSF study (docs/results/realistic-psf.md): every variant, in the order they were run.
# Usage: docs/results/realistic-psf/run.sh STUDY_DIR [VARIANT...]   (stores go to STUDY_DIR, outside the
# repository; each finished variant's catalogue to docs/results/realistic-psf/catalogues/, see ../study.sh)
# Resumable across sessions: a variant with a catalogue is skipped, an unfinished store resumes.
set -euo pipefail
source "$(dirname "$0")/../study.sh" "$@"   # S (the study dir), C (catalogues), VARIANTS, run
# the validated proxy chain of docs/results/sensitivity.md (stretch, 20 walkers x (100 + 100))
R="--seed 7 --sampler stretch --walkers 20 --burn 100 --steps 100 --chunk 256 --workers 2 --no-progress"
N="--galaxies 8192"
E="--set lsst.psf_e1=0.05 --set euclid.psf_e1=0.05"          # PSF ellipticity 0.05 (for c)
K="--set lsst.psf_profile=kolmogorov"                          # realistic LSST
A="--set euclid.psf_profile=airy"                              # realistic Euclid
run both-3g      $N $E $K $A --set fit.psf_ngauss=3
run both-1g      $N $E $K $A --set fit.psf_ngauss=1
run gauss-exact  $N $E
run lsst-3g      $N $E $K    --set fit.psf_ngauss=3
run euclid-3g    $N $E    $A --set fit.psf_ngauss=3
run lsst-1g      $N $E $K    --set fit.psf_ngauss=1
run euclid-1g    $N $E    $A --set fit.psf_ngauss=1
run gauss-1g     $N $E       --set fit.psf_ngauss=1
run gauss-3g     $N $E       --set fit.psf_ngauss=3
# the start point (issue 21 item 2): adaptive moments of the stamps instead of the true lensed e
run gauss-moments $N $E      --set fit.start=moments
# registration scan: random frames, the paper's round Gaussian PSFs, 4,096 galaxies (paired: the
# same galaxies, noise and frames; the error's deviates scale with registration_error)
for err in 0 0.01 0.03 0.05; do
  run reg-$err --galaxies 4096 --set sim.registration=random --set sim.registration_error=$err
done
