#!/bin/bash
# The robust preset under a synthetic viewpoint change of the query (README, "Under a
# synthetic viewpoint change"): every dataset of ../shared/data, both directions, the query's
# view shifted sideways by +-0.15 of its width, at stride 1, query stride 2 and the mixed
# profile (SPEEDS="s1 q2 mixed" by default; also q3, r2 = reference stride 2, ramp, stopgo).
# SHIFTS="0.3 -0.3" (default "0.15 -0.15") and DATASETS="gardens_point corridor" (default all
# three) choose other runs (README: a larger shift); EXTRA="--match-on window-at-stop" adds
# evaluate flags to every run.
# Usage: [SPEEDS="..."] [SHIFTS="..."] [DATASETS="..."] bash scripts/viewpoint_shift.sh [OUT_DIR]  (default /tmp/mpf_viewpoint_shift;
# one evaluate JSON per run, then the README table and SUMMARY (default OUT_DIR/summary.json;
# one JSON); about 25 minutes on 2 cores, the first time extracting the
# shifted queries into .mpf_cache).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-/tmp/mpf_viewpoint_shift}
S=../shared/data
PY=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
read -r -a extra <<< "${EXTRA:-}"
for ds in ${DATASETS:-gardens_point corridor nordland_64x32}; do
  case $ds in
    gardens_point) A=$S/gardens_point/day_right; B=$S/gardens_point/night_right;;
    corridor) A=$S/corridor/ref; B=$S/corridor/query;;
    nordland_64x32) A=$S/nordland_64x32/summer; B=$S/nordland_64x32/winter;;
    *) echo "DATASETS: unknown '$ds' (expected gardens_point corridor nordland_64x32)" >&2; exit 2;;
  esac
  GT=$S/$ds/ground_truth.csv  # symmetric on all three: the reverse direction uses it as is
  for dir in fwd rev; do
    if [ $dir = fwd ]; then R=$A; Q=$B; else R=$B; Q=$A; fi
    for sh in ${SHIFTS:-0.15 -0.15}; do
      for sp in ${SPEEDS:-s1 q2 mixed}; do
        case $sp in
          s1) s=();; q2) s=(--query-stride 2);; q3) s=(--query-stride 3);;
          r2) s=(--reference-stride 2);; mixed) s=(--speed-profile mixed);;
          ramp) s=(--speed-profile ramp);; stopgo) s=(--speed-profile stop-and-go);;
          *) echo "SPEEDS: unknown '$sp' (expected s1 q2 q3 r2 mixed ramp stopgo)" >&2; exit 2;;
        esac
        out=$OUT/${ds}_${dir}_${sh}_${sp}.json
        echo -n "$ds $dir $sh $sp: "
        "$PY" -m mpf_ros evaluate --reference "$R" --query "$Q" --gt "$GT" --preset robust \
          --cache .mpf_cache --query-viewpoint-shift $sh "${s[@]}" "${extra[@]}" --json "$out" 2>/dev/null \
          | tail -1
      done
    done
  done
done
# the README table and the summary JSON from the runs above
"$PY" -m experiments.viewpoint_table "$OUT" --json "${SUMMARY:-$OUT/summary.json}"
