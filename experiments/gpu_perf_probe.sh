#!/usr/bin/env bash
# Performance probe (one device call): the previous commit (bench_baseline/,
# from `git archive`) against the working tree, scan unroll, two XLA flag
# variants, and kernel traces of one chunk.
nvidia-smi --query-gpu=name --format=csv,noheader
B="python3 experiments/bench.py --task=maze2d --chunk_steps=500 --chunks=3 --seeds=10"
F() { grep -v -E "Warning|tpu|^I1213"; }
(cd bench_baseline && PYTHONPATH=$PWD $B --config=exbc:mis_heads=10 --out=$OUT/bench_base.json 2>&1 | F | tail -1)
export PYTHONPATH=$PWD
$B --unroll=1,4 --config=exbc:mis_heads=10 --config=imbc --out=$OUT/bench_new.json 2>&1 | F | tail -6
$B --precisions=BF16_BF16_F32 --config=exbc:mis_heads=10 --config=imbc --out=$OUT/bench_bf16.json 2>&1 | F | tail -2
XLA_FLAGS=--xla_gpu_enable_cublaslt=true $B --config=exbc:mis_heads=10 --out=$OUT/bench_lt.json 2>&1 | F | tail -1
XLA_FLAGS=--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,WHILE,CONDITIONAL $B --config=exbc:mis_heads=10 --out=$OUT/bench_cb.json 2>&1 | F | tail -1
python3 experiments/profile_update.py --task=maze2d --chunk_steps=20 --seeds=10 --config=imbc --config=exbc:mis_heads=10 --trace_dir=/tmp/tr 2>&1 | F
cd /tmp/tr && for d in *; do tar czf $OUT/trace_${d//[^a-zA-Z0-9_]/_}.tgz $(find $d -name "*.trace.json.gz"); done; ls -la $OUT
