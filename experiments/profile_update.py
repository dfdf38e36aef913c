"""Profiles one train chunk: an XLA cost estimate and a jax.profiler trace.

  python experiments/profile_update.py --config=exbc:mis_heads=10 --seeds=10 \
    --task=maze2d --chunk_steps=50 --trace_dir=$OUT/trace

Prints XLA's FLOP and byte estimates per update (from the compiled chunk's
cost analysis) and the timed rate, then writes a trace of one chunk that
``xprof`` (or TensorBoard's profile plugin) reads: per-kernel device times.
"""

from __future__ import annotations

import os
import sys
import time

from absl import app
from absl import flags

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import bench  # pylint: disable=g-import-not-at-top,wrong-import-position
import jax  # pylint: disable=g-import-not-at-top,wrong-import-position

from imexbc_jax import algos  # pylint: disable=g-import-not-at-top,wrong-import-position
from imexbc_jax import train  # pylint: disable=g-import-not-at-top,wrong-import-position

_TRACE_DIR = flags.DEFINE_string('trace_dir', None, 'Write the trace here.')


def main(argv):
  del argv
  obs_dim, act_dim = bench.TASK_SIZES[flags.FLAGS.task]
  dataset = bench.synthetic_dataset(flags.FLAGS.dataset_size, obs_dim, act_dim)
  steps = flags.FLAGS.chunk_steps
  for spec in flags.FLAGS.config:
    module, config = bench.parse_config(spec)
    for num_seeds in (int(s) for s in flags.FLAGS.seeds):
      algorithm = module.make(algos.config_for_dataset(config, dataset),
                              obs_dim, act_dim)
      states = jax.jit(jax.vmap(algorithm.init))(train.seed_keys(0, num_seeds))
      chunk = train.make_train_chunk(algorithm.update, steps)
      compiled = chunk.lower(states, dataset).compile()
      cost = compiled.cost_analysis()
      cost = cost[0] if isinstance(cost, (list, tuple)) else cost
      # XLA's cost analysis counts a while-loop body once: one update.
      flops = cost.get('flops', float('nan'))
      nbytes = cost.get('bytes accessed', float('nan'))
      states, _ = chunk(states, dataset)
      jax.block_until_ready(states)
      t0 = time.perf_counter()
      states, _ = chunk(states, dataset)
      jax.block_until_ready(states)
      seconds = (time.perf_counter() - t0) / steps
      print(f'{spec} seeds={num_seeds}: {seconds * 1e3:.3f} ms/update, XLA '
            f'estimate {flops / 1e9:.2f} GFLOP and {nbytes / 1e9:.2f} GB per '
            f'update -> {flops / seconds / 1e12:.1f} TFLOP/s, '
            f'{nbytes / seconds / 1e12:.2f} TB/s', flush=True)
      if _TRACE_DIR.value:
        trace_dir = os.path.join(_TRACE_DIR.value,
                                 f'{spec.replace(":", "_")}_s{num_seeds}')
        os.makedirs(trace_dir, exist_ok=True)
        # The optimised HLO names every kernel of the trace, with shapes.
        with open(os.path.join(trace_dir, 'hlo.txt'), 'w') as f:
          f.write(compiled.as_text())
        with jax.profiler.trace(trace_dir):
          states, _ = chunk(states, dataset)
          jax.block_until_ready(states)


if __name__ == '__main__':
  app.run(main)
