# Shared by the studies' run.sh (sourced): `run NAME ARGS...` runs one variant of a study.
#
# A study's stores live outside the repository (STUDY_DIR: they are big and stay on the machine
# that made them); what must last is each variant's catalogue (`shapecube catalogue --float32`:
# everything but the pixels, ~1 KiB per galaxy), written into the study's catalogues/ folder in
# the repository when the variant's store is finished. So a study spans sessions and machines:
#   - a variant whose catalogue is in the repository is skipped (its numbers are kept);
#   - a variant whose store is unfinished resumes from its store (`shapecube run` finishes the
#     missing chunks only); on a new machine it starts again;
#   - VARIANTS (optional, the run.sh arguments after STUDY_DIR) restricts the run to those names.
# The analysis reads the catalogues (python analyse.py / bias.py CATALOGUE_DIR ...).
# Sourced with the run.sh arguments (STUDY_DIR [VARIANT...]): sets S (the study dir), C (the
# run.sh's catalogues/ folder) and VARIANTS; `run` then needs R (the arguments of every variant).
S=${1:?usage: run.sh STUDY_DIR [VARIANT...]}
shift
VARIANTS=("$@")
C=$(cd "$(dirname "${BASH_SOURCE[1]}")" && pwd)/catalogues
mkdir -p "$S" "$C"

run() {
  local name=$1; shift
  if [ ${#VARIANTS[@]} -gt 0 ] && [[ ! " ${VARIANTS[*]} " == *" $name "* ]]; then return 0; fi
  if [ -d "$C/$name.zarr" ]; then echo "== $name: catalogue $C/$name.zarr kept, skipped"; return 0; fi
  echo "== $name $(date -u +%H:%M:%S)"
  /usr/bin/time -f "$name wall %e s user %U s sys %S s" nice -n 19 shapecube run $R "$@" --store "$S/$name.zarr"
  shapecube catalogue "$S/$name.zarr" --out "$C/$name.zarr" --float32
}
