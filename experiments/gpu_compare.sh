#!/usr/bin/env bash
# Issue 7's GPU table, one device call at a time:
#   bash experiments/gpu_compare.sh DATASET METHOD[,METHOD...] [compare.py flags]
# (device tool, carry .whl). Runs compare.py over the methods on DATASET, 10
# seeds x 300k steps, one 10-seed program per pair (so each row's updates/s
# is one program alone on the card), evaluations of 1000 episodes per seed
# every 50k, in runs/compare/ (git-ignored, so kept on a warm machine between
# calls). The call stops within COMPARE_SECONDS (default 560) of wall time:
# compare.py's --deadline_seconds checkpoints the run in progress in time,
# and the same command in the next call resumes it and skips finished pairs
# (log.txt's last line then reads "compare.py exit 3").
# COMPARE_FINGERPRINTS=1 first prints the fingerprints of the four datasets
# of the table (the check that the device makes this CPU's data).
# Back in $OUT: log.txt, compare.tar.gz (every run's summary.json, eval.csv,
# config.json and gzipped metrics.csv) and the report of what has finished
# (compare.md/.csv/.png).
set -uo pipefail
start=$SECONDS
if (( $# < 2 )); then
  echo "gpu_compare.sh: error: usage: gpu_compare.sh DATASET METHODS" \
    "[compare.py flags], e.g. hopper-random-mjx-v0 td3_bc,iql" >&2
  exit 2
fi
dataset=$1 methods=$2; shift 2
source experiments/device_setup.sh || exit 1
root=runs/compare log=$OUT/log.txt
mkdir -p "$root"
if [[ "${COMPARE_FINGERPRINTS:-0}" == 1 ]]; then
  python3 experiments/dataset_fingerprints.py \
    --datasets=hopper-random-mjx-v0,hopper-medium-mjx-v0,halfcheetah-medium-mjx-v0,walker2d-medium-mjx-v0 \
    2>&1 | tee "$OUT/fingerprints.txt"
fi
budget=${COMPARE_SECONDS:-560}
# What the packing and the report after compare.py take.
left=$(( budget - (SECONDS - start) - 25 ))
common=(--methods="$methods" --datasets="$dataset" --seeds=10 --steps=300000
        --eval_every=50000 --eval_episodes=1000 --root="$root")
# Keep the progress, evaluation and error lines of the runs' logs.
python3 experiments/compare.py "${common[@]}" --out="$root/compare_call" \
  --deadline_seconds="$left" "$@" 2>&1 \
  | grep --line-buffered -E "^==|^!!|eval @|step [0-9]+0000/|final|rror|resum|stopped|Trace" \
  | tee -a "$log"
status=${PIPESTATUS[0]}
(cd "$root" && for d in */; do
   [[ -f "$d/metrics.csv" ]] && gzip -kf "$d/metrics.csv"; done
 tar czf "$OUT/compare.tar.gz" */eval.csv */config.json */metrics.csv.gz \
   $(ls */summary.json 2>/dev/null) 2>/dev/null)
python3 experiments/compare.py "${common[@]}" --report_only \
  --out="$OUT/compare" "$@" > /dev/null 2>&1 || echo "(no finished pair yet)"
echo "== gpu_compare.sh: compare.py exit $status, $(( SECONDS - start )) s" \
  | tee -a "$log"
