#!/usr/bin/env bash
# SfM map (ground truth hidden: images + intrinsics only) vs the posed map, same training budget.
#   benchmarks/own_place.sh DATASET OUT_ROOT [MAX_MINUTES]
# Writes OUT_ROOT/<name>_sfm/metrics_aligned.json and OUT_ROOT/<name>_posed/metrics.json.
set -euo pipefail
ds=$1; out=$2; minutes=${3:-5}; name=$(basename "$ds")
sfm=$out/${name}_sfm; posed=$out/${name}_posed
/usr/bin/time -f "%e s map (sfm)" python -m pram map "$ds" --sfm --out "$sfm"
python -m pram train "$sfm" --max-minutes "$minutes"
python -m pram localize "$sfm" --queries "$ds/queries_with_intrinsics.txt" --images "$ds/images" --out "$sfm/poses.txt"
python -m pram evaluate "$sfm/poses.txt" --gt "$ds/gt" --queries "$ds/queries.txt" --align "$sfm" \
  --json "$sfm/metrics_aligned.json"
if [ "${SKIP_POSED:-0}" != 1 ]; then
  /usr/bin/time -f "%e s run (posed)" python -m pram run "$ds" --out "$posed" --max-minutes "$minutes" \
    --json "$posed/metrics.json"
fi
