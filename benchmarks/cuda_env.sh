# Sourced by the device scripts (cuda_check.sh, cuda_ab.sh) on a staged machine (../shared/gpu/README.md): the
# bundle and this tree on PYTHONPATH, $OUT (default: the argument) made, the card's name in $OUT/card.txt.
# /tmp/proj goes first: `pip install --target` leaves a package that is already there ("Target directory ...
# already exists"), so on a machine still warm from an earlier call the old tree would run.
set -u
export PYTHONUNBUFFERED=1
export PYTHONPATH=/tmp/site:${PYTHONPATH:-}
test -f /tmp/site/.installed || { echo "bundle missing: stage .gpu/a and .gpu/b again"; exit 3; }
rm -rf /tmp/proj
python3 -m pip install -q --no-deps --no-build-isolation --no-index --target /tmp/proj . || exit 4
export PYTHONPATH=/tmp/proj:$PYTHONPATH
OUT=${OUT:-$1}
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/card.txt"
