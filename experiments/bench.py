"""Throughput benchmark: training updates/s, compile time and peak memory,
and MJX evaluation env-steps/s with the policy in the loop.

For every ``--config`` (an algorithm plus config overrides), every seed count
in ``--seeds`` and every matmul precision in ``--precisions``, it compiles one
jit(vmap(scan)) train chunk on a synthetic device-resident dataset of the
task's sizes, times ``--chunks`` chunks after compilation (each ended with
``block_until_ready``) and reports the median. Speed does not depend on the
values in the data, so no dataset needs generating. Prints one table and
writes JSON.

  python experiments/bench.py --config=imbc --config=exbc:mis_heads=10 \
    --seeds=1,10 --precisions=default,bfloat16 --out=/tmp/bench.json

A config is ``algo[:field=value[,field=value...]]`` with fields of the
algorithm's config (hidden_dims as 256x256x256).

With ``--eval_tasks`` it also times evaluation: for each task and each
``--eval_episodes`` count, one jitted rollout of E episodes (one seed, the
first config's policy, untrained: speed does not depend on the weights)
up to ``--eval_max_steps`` steps. It reports compile time, the median wall
time of ``--eval_repeats`` rollouts after compilation, and env-steps/s
(steps of live episodes; halfcheetah never terminates, so E x max_steps).

  python experiments/bench.py --seeds=10 --eval_tasks=halfcheetah,hopper \
    --eval_episodes=1000,4000
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import statistics
import sys
import time

from absl import app
from absl import flags

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # pylint: disable=g-import-not-at-top,wrong-import-position
import numpy as np  # pylint: disable=g-import-not-at-top,wrong-import-position

from imexbc_jax import algos  # pylint: disable=g-import-not-at-top,wrong-import-position
from imexbc_jax import train  # pylint: disable=g-import-not-at-top,wrong-import-position
from imexbc_jax.types import dataset_from_numpy  # pylint: disable=g-import-not-at-top,wrong-import-position

# (obs_dim, act_dim) of the tasks, so the benchmark needs no simulator.
TASK_SIZES = {'hopper': (11, 3), 'halfcheetah': (17, 6), 'walker2d': (17, 6),
              'maze2d': (4, 2)}
# 'bfloat16' is JAX's alias of DEFAULT (TF32 on recent NVIDIA GPUs); true
# bfloat16 products with float32 accumulation are the BF16_BF16_F32 algorithm.
PRECISIONS = ('default', 'float32', 'tensorfloat32', 'bfloat16',
              'BF16_BF16_F32', 'TF32_TF32_F32', 'F32_F32_F32')

_CONFIG = flags.DEFINE_multi_string(
    'config', ['imbc'], 'algo[:field=value,...]; repeat for several.')
_SEEDS = flags.DEFINE_list('seeds', ['1', '10'], 'Seed counts to time.')
_PRECISIONS = flags.DEFINE_list(
    'precisions', ['default'], f'jax_default_matmul_precision values: '
    f'{", ".join(PRECISIONS)}.')
_TASK = flags.DEFINE_enum('task', 'hopper', sorted(TASK_SIZES),
                          'Observation/action sizes to use.')
_DATASET_SIZE = flags.DEFINE_integer('dataset_size', 1_000_000,
                                     'Synthetic transitions on device.')
_CHUNK_STEPS = flags.DEFINE_integer('chunk_steps', 1000, 'Updates per chunk.')
_CHUNKS = flags.DEFINE_integer('chunks', 5, 'Timed chunks after compilation.')
_UNROLL = flags.DEFINE_list('unroll', ['1'], 'lax.scan unroll values to time.')
_OUT = flags.DEFINE_string('out', None, 'Write the rows as JSON here.')
_EVAL_TASKS = flags.DEFINE_list('eval_tasks', [],
                                'Tasks whose evaluation to time (MJX).')
_EVAL_EPISODES = flags.DEFINE_list('eval_episodes', ['1000', '4000'],
                                   'Parallel episodes to time.')
_EVAL_MAX_STEPS = flags.DEFINE_integer('eval_max_steps', None,
                                       'Episode length (default: the task\'s).')
_EVAL_REPEATS = flags.DEFINE_integer('eval_repeats', 3,
                                     'Timed rollouts after compilation.')
_DEVICES = flags.DEFINE_list('devices', ['1'], 'Local device counts to split '
                             'the seeds over (each must divide every seed '
                             'count), e.g. 1,2,4,8 for the scaling table.')
_TRAIN = flags.DEFINE_bool('train', True, 'Time training (the --config rows).')
_RAVELED_ADAM = flags.DEFINE_bool(
    'raveled_adam', False, 'A/B switch: build the algorithms with Adam over '
    'raveled parameters (common.raveled_adam), the default of STATE_FORMAT 2.')


def parse_config(spec: str):
  """'exbc:mis_heads=10,topk=2' -> (module, validated config)."""
  name, _, overrides_text = spec.partition(':')
  module = algos.get(name)
  config = module.default_config()
  overrides = {}
  for item in filter(None, overrides_text.split(',')):
    field, sep, text = item.partition('=')
    if not sep or not hasattr(config, field):
      raise app.UsageError(f'--config={spec}: {item!r} is not field=value for '
                           f'a field of {name}')
    current = getattr(config, field)
    if isinstance(current, tuple):
      value = tuple(int(v) for v in text.split('x'))
    elif isinstance(current, bool):
      value = text.lower() in ('1', 'true')
    elif current is None:
      value = float(text)
    else:
      value = type(current)(text)
    overrides[field] = value
  try:
    return module, dataclasses.replace(config, **overrides).validate()
  except ValueError as e:
    raise app.UsageError(f'--config={spec}: {e}') from None


def synthetic_dataset(size: int, obs_dim: int, act_dim: int, seed: int = 0):
  rng = np.random.default_rng(seed)
  obs = rng.standard_normal((size, obs_dim), np.float32)
  starts = rng.random(size) < 1e-3
  return dataset_from_numpy(
      observations=obs,
      actions=rng.uniform(-1, 1, (size, act_dim)).astype(np.float32),
      rewards=rng.standard_normal(size, np.float32),
      next_observations=obs + 0.01 * rng.standard_normal((size, obs_dim),
                                                         np.float32),
      dones=(rng.random(size) < 1e-3).astype(np.float32),
      episode_starts=starts)


def peak_memory_bytes():
  stats = jax.devices()[0].memory_stats() or {}
  return stats.get('peak_bytes_in_use')


def time_one(module, config, num_seeds: int, dataset, obs_dim: int,
             act_dim: int, chunk_steps: int, chunks: int,
             unroll: int = 1, num_devices: int = 1) -> dict:
  """Compile + ``chunks`` timed chunks of one (config, seed count), the
  seeds split over ``num_devices`` local devices."""
  config = algos.config_for_dataset(config, dataset)
  algorithm = module.make(config, obs_dim, act_dim)
  states = train.init_states(algorithm, train.seed_keys(0, num_seeds),
                             num_devices)
  chunk = train.make_train_chunk(algorithm.update, chunk_steps, unroll,
                                 num_devices)
  _, replicated = train.seed_shardings(num_devices)
  if replicated is not None:
    dataset = jax.device_put(dataset, replicated)
  t0 = time.perf_counter()
  states, metrics = chunk(states, dataset)
  jax.block_until_ready((states, metrics))
  compile_and_first = time.perf_counter() - t0
  rates = []
  for _ in range(chunks):
    t0 = time.perf_counter()
    states, metrics = chunk(states, dataset)
    jax.block_until_ready((states, metrics))
    rates.append(chunk_steps / (time.perf_counter() - t0))
  finite = all(bool(np.isfinite(np.asarray(v)).all())
               for v in jax.device_get(metrics).values())
  rate = statistics.median(rates)
  return dict(updates_per_second_per_seed=rate,
              seed_updates_per_second=rate * num_seeds,
              compile_and_first_chunk_seconds=compile_and_first,
              timed_rates=rates, metrics_finite=finite)


def time_eval(module, config, task: str, episodes: int,
              max_steps: int | None, repeats: int) -> dict:
  """Compile + ``repeats`` timed MJX rollouts of ``episodes`` episodes."""
  from imexbc_jax.envs import evaluate  # pylint: disable=g-import-not-at-top
  from imexbc_jax.envs import tasks  # pylint: disable=g-import-not-at-top
  env = tasks.make_env(task)
  problem = evaluate.cpu_batch_problem(env, episodes)
  if problem:
    raise app.UsageError(f'--eval_episodes={episodes} for {task}: {problem}')
  max_steps = max_steps or tasks.episode_length(task)
  obs_dim, act_dim = TASK_SIZES['maze2d' if task.startswith('maze2d')
                                else task]
  # Statistics of stand-in data: their values do not change the rollout's cost.
  config = algos.config_for_dataset(config,
                                    synthetic_dataset(1000, obs_dim, act_dim))
  algorithm = module.make(config, obs_dim, act_dim)
  states = jax.jit(jax.vmap(algorithm.init))(train.seed_keys(0, 1))
  params = algorithm.actor_params(states)
  run = evaluate.make_evaluator(env, algorithm.policy, episodes, max_steps)
  key = jax.random.key(0)
  t0 = time.perf_counter()
  result = jax.block_until_ready(run(params, key))
  compile_and_first = time.perf_counter() - t0
  walls = []
  for i in range(repeats):
    t0 = time.perf_counter()
    result = jax.block_until_ready(run(params, jax.random.key(i + 1)))
    walls.append(time.perf_counter() - t0)
  wall = statistics.median(walls)
  env_steps = int(np.asarray(result.lengths).sum())
  return dict(task=task, episodes=episodes, max_steps=max_steps,
              compile_and_first_seconds=compile_and_first,
              rollout_seconds=wall, timed_seconds=walls,
              loop_steps=int(result.steps), env_steps=env_steps,
              env_steps_per_second=env_steps / wall,
              mean_episode_length=env_steps / episodes)


def format_eval_table(rows) -> str:
  header = ('task', 'episodes', 'max steps', 'loop steps', 'env-steps',
            'rollout s', 'env-steps/s', 'compile s')
  lines = [' | '.join(header), ' | '.join('---' for _ in header)]
  for r in rows:
    lines.append(' | '.join([
        r['task'], f"{r['episodes']:,}", str(r['max_steps']),
        str(r['loop_steps']), f"{r['env_steps']:,}",
        f"{r['rollout_seconds']:.2f}", f"{r['env_steps_per_second']:,.0f}",
        f"{r['compile_and_first_seconds']:.1f}"]))
  return '\n'.join(lines)


def format_table(rows) -> str:
  header = ('config', 'seeds', 'devices', 'precision', 'unroll',
            'upd/s/seed', 'seed-upd/s', 'compile s', 'peak GiB')
  lines = [' | '.join(header), ' | '.join('---' for _ in header)]
  for r in rows:
    peak = r['peak_memory_bytes']
    lines.append(' | '.join([
        r['config'], str(r['seeds']), str(r['devices']), r['precision'],
        str(r['unroll']),
        f"{r['updates_per_second_per_seed']:,.0f}",
        f"{r['seed_updates_per_second']:,.0f}",
        f"{r['compile_and_first_chunk_seconds']:.1f}",
        '-' if peak is None else f'{peak / 2**30:.2f}']))
  return '\n'.join(lines)


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {argv[1:]}')
  for precision in _PRECISIONS.value:
    if precision not in PRECISIONS:
      raise app.UsageError(f'--precisions: {precision!r} is not one of '
                           f'{", ".join(PRECISIONS)}')
  if _RAVELED_ADAM.value:
    # Every algorithm's make() builds its optimisers through common.adam.
    from imexbc_jax.algos import common  # pylint: disable=g-import-not-at-top
    common.adam = common.raveled_adam
  obs_dim, act_dim = TASK_SIZES[_TASK.value]
  dataset = synthetic_dataset(_DATASET_SIZE.value, obs_dim, act_dim)
  device = jax.devices()[0].device_kind
  rows = []
  for spec in (_CONFIG.value if _TRAIN.value else []):
    module, config = parse_config(spec)
    for num_seeds in (int(s) for s in _SEEDS.value):
      for precision in _PRECISIONS.value:
        for unroll, devices in itertools.product(
            (int(u) for u in _UNROLL.value), (int(d) for d in _DEVICES.value)):
          if num_seeds % devices or devices > len(jax.local_devices()):
            print(f'{spec} seeds={num_seeds} devices={devices}: skipped (the '
                  f'seeds do not split over {devices} of '
                  f'{len(jax.local_devices())} devices)', flush=True)
            continue
          with jax.default_matmul_precision(
              None if precision == 'default' else precision):
            result = time_one(module, config, num_seeds, dataset, obs_dim,
                              act_dim, _CHUNK_STEPS.value, _CHUNKS.value,
                              unroll, devices)
          row = dict(config=spec, seeds=num_seeds, precision=precision,
                     raveled_adam=_RAVELED_ADAM.value,
                     unroll=unroll, devices=devices, task=_TASK.value,
                     batch_size=config.batch_size,
                     ensemble_size=config.ensemble_size,
                     hidden_dims=list(config.hidden_dims),
                     chunk_steps=_CHUNK_STEPS.value, device=device,
                     # Peak since the process started: an upper bound for
                     # this row when an earlier row used more.
                     peak_memory_bytes=peak_memory_bytes(), **result)
          rows.append(row)
          print(f"{spec} seeds={num_seeds} {precision} unroll={unroll}: "
                f"{row['updates_per_second_per_seed']:,.0f} upd/s/seed, "
                f"compile {row['compile_and_first_chunk_seconds']:.1f} s",
                flush=True)
  eval_rows = []
  if _EVAL_TASKS.value:
    module, config = parse_config(_CONFIG.value[0])
    for task in _EVAL_TASKS.value:
      for episodes in (int(e) for e in _EVAL_EPISODES.value):
        row = dict(config=_CONFIG.value[0], device=device,
                   **time_eval(module, config, task, episodes,
                               _EVAL_MAX_STEPS.value, _EVAL_REPEATS.value))
        eval_rows.append(row)
        print(f"eval {task} x{episodes}: {row['rollout_seconds']:.2f} s, "
              f"{row['env_steps_per_second']:,.0f} env-steps/s, compile "
              f"{row['compile_and_first_seconds']:.1f} s", flush=True)
  if rows:
    print(f'\ndevice: {device}, task sizes {_TASK.value} (obs {obs_dim}, '
          f'act {act_dim}), chunk {_CHUNK_STEPS.value}, median of '
          f'{_CHUNKS.value} chunks\n')
    print(format_table(rows))
  if eval_rows:
    print(f'\nevaluation, device: {device}, one seed, median of '
          f'{_EVAL_REPEATS.value} rollouts\n')
    print(format_eval_table(eval_rows))
  if _OUT.value:
    train.write_json_atomic(_OUT.value, dict(device=device, rows=rows,
                                             eval_rows=eval_rows))


if __name__ == '__main__':
  app.run(main)
