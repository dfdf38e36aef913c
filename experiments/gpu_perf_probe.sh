#!/usr/bin/env bash
# Performance probe (one device call): the previous commit (bench_baseline/, from
# `git archive`) against the working tree, two XLA flag variants, and traces.
nvidia-smi --query-gpu=name --format=csv,noheader
B="python3 experiments/bench.py --task=maze2d --chunk_steps=500 --chunks=3"
F() { grep -v -E "Warning|tpu|^I1213"; }
(cd bench_baseline && PYTHONPATH=$PWD $B --seeds=10 --config=exbc:mis_heads=10 --config=exbc:mis_heads=20 --out=$OUT/bench_base.json 2>&1 | F | tail -5)
export PYTHONPATH=$PWD
$B --seeds=10 --config=exbc:mis_heads=1 --config=exbc:mis_heads=10 --config=exbc:mis_heads=20 --config=imbc --out=$OUT/bench_new.json 2>&1 | F | tail -7
XLA_FLAGS=--xla_gpu_enable_cublaslt=true $B --seeds=10 --config=exbc:mis_heads=10 --out=$OUT/bench_lt.json 2>&1 | F | tail -2
$B --seeds=10 --unroll=2,4 --config=exbc:mis_heads=10 --config=imbc --out=$OUT/bench_unroll.json 2>&1 | F | tail -5
XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL $B --seeds=10 --config=exbc:mis_heads=10 --out=$OUT/bench_cb.json 2>&1 | F | tail -2
python3 experiments/profile_update.py --task=maze2d --chunk_steps=20 --seeds=10 --config=imbc --config=exbc:mis_heads=10 --trace_dir=/tmp/tr 2>&1 | F
python3 experiments/profile_update.py --task=maze2d --chunk_steps=20 --seeds=1 --config=imbc 2>&1 | F
cd /tmp/tr && for d in *; do tar czf $OUT/trace_$(echo $d | tr -c 'a-zA-Z0-9_\n' _ ).tgz $(find $d -name "*.trace.json.gz"); done; ls -la $OUT
