#!/usr/bin/env bash
# The paper's Figure-2 protocol on the GPU, one device call per few runs
# (each call must end within 10 min): ExBC with M = 1, 10, 20 value heads and
# ImBC, 10 seeds each in one compiled program, on maze2d-umaze/medium.
# Usage (device tool):
#   bash experiments/gpu_figure2.sh STEPS RUN [RUN ...]
# where RUN is MAZE:ALGO[:M], e.g. umaze:exbc:10 or medium:imbc. Every run's
# summary.json and eval.csv, and the log, come back in $OUT/figure2.tar.gz.
# Extra flags for every run can be given in FIGURE2_FLAGS.
set -uo pipefail
source experiments/device_setup.sh || exit 1
steps=$1; shift
mkdir -p /tmp/figure2
pack() { (cd /tmp/figure2 && tar czf "$OUT/.figure2.tar.gz" log.txt */eval.csv \
  */config.json $(ls */summary.json 2>/dev/null) 2>/dev/null \
  && mv "$OUT/.figure2.tar.gz" "$OUT/figure2.tar.gz"); }
# Packs every 30 s too, so a run cut by the call's time limit still returns
# the evaluations it finished.
(while sleep 30; do pack; done) &
for spec in "$@"; do
  IFS=: read -r maze algo heads <<<"$spec"
  name="${maze}_${algo}${heads:+_m$heads}"
  flags=(--algo="$algo" --preset=paper --dataset="maze2d-$maze-mjx-v1"
         --seeds=10 --steps="$steps" --eval_every=10000 --eval_episodes=1000
         --workdir="/tmp/figure2/$name" --overwrite)
  [[ -n "$heads" ]] && flags+=(--mis_heads="$heads")
  echo "== $name: ${flags[*]} ${FIGURE2_FLAGS:-}" | tee -a /tmp/figure2/log.txt
  # shellcheck disable=SC2086
  python3 -m imexbc_jax.cli "${flags[@]}" ${FIGURE2_FLAGS:-} 2>&1 \
    | grep -E "eval @|step [0-9]+0000/|final|rror" | tee -a /tmp/figure2/log.txt
  pack
done
kill %1 2>/dev/null
