#!/usr/bin/env bash
# Do several small programs side by side get more out of one GPU than one
# program with all the seeds? The 10-seed ExBC step uses an H200 at ~8.5% of
# TF32 peak in batched small GEMMs (BUILD_NOTES.md, Speed probes), and a
# Figure-2 run in parts (--first_seed) could run its parts at once in one
# call. Times, at maze sizes (default ExBC M=10, PROBE_CONFIG to change):
#   1. one process of 10 seeds;
#   2. two processes of 5 seeds at once, time-sliced (no MPS);
#   3. the same under CUDA MPS, which lets kernels of both run concurrently;
#   4. one process of 10 seeds under MPS.
# The sum of the two processes' seed-updates/s is the number to compare with
# 1. Device tool, nothing to carry (bench.py needs no simulator). Everything
# goes to $OUT/concurrency.txt. The MPS daemon is stopped before the end.
set -uo pipefail
export PYTHONPATH=$PWD PYTHONUNBUFFERED=1
# Each process takes what it allocates, not 75% of the card up front.
export XLA_PYTHON_CLIENT_PREALLOCATE=false
config=${PROBE_CONFIG:-exbc:mis_heads=10}
log=$OUT/concurrency.txt
bench() {
  python3 experiments/bench.py --task=maze2d --config="$config" \
    --chunk_steps=1000 --chunks=10 --seeds="$1" 2>&1 \
    | grep -E 'seeds=[0-9]+ .*upd/s/seed|rror'
}
pair() {
  echo "== $1: two processes of 5 seeds at once" | tee -a "$log"
  bench 5 > /tmp/pair_a.txt &
  bench 5 > /tmp/pair_b.txt
  wait
  sed 's/^/  a: /' /tmp/pair_a.txt | tee -a "$log"
  sed 's/^/  b: /' /tmp/pair_b.txt | tee -a "$log"
}
nvidia-smi --query-gpu=name --format=csv,noheader | tee "$log"
echo "== one process of 10 seeds" | tee -a "$log"
bench 10 | tee -a "$log"
pair time-sliced
export CUDA_MPS_PIPE_DIRECTORY=/tmp/mps_pipe CUDA_MPS_LOG_DIRECTORY=/tmp/mps_log
mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
if nvidia-cuda-mps-control -d; then
  pair MPS
  echo "== MPS: one process of 10 seeds" | tee -a "$log"
  bench 10 | tee -a "$log"
  echo quit | nvidia-cuda-mps-control
else
  echo "== MPS: the control daemon did not start" | tee -a "$log"
fi
