"""Command line: ``imexbc-eval``. Evaluates a trained run from its checkpoint.

  imexbc-eval --workdir=runs/paper [--episodes=1000] [--step=N]

Loads only config.json and a checkpoint (no dataset), rolls out every seed's
deterministic policy in MJX, prints the returns and normalised score, and
writes ``WORKDIR/evaluations/step_{N}_episodes_{E}.json``. With the run's own
--seed and --eval_episodes it reproduces the run's evaluation at that step.
"""

from __future__ import annotations

import os
import sys

from absl import app
from absl import flags
from absl import logging

_WORKDIR = flags.DEFINE_string('workdir', None, 'The --workdir of a run of '
                               'imexbc-train.')
_EPISODES = flags.DEFINE_integer('episodes', None, 'MJX episodes per seed '
                                 '(default: the run\'s --eval_episodes).')
_STEP = flags.DEFINE_integer('step', None, 'Checkpoint step (default: the '
                             'latest).')
_SEED = flags.DEFINE_integer('seed', None, 'Seed of the evaluation\'s initial '
                             'states (default: the run\'s --seed).')


class UserError(Exception):
  """Bad input: one line, exit status 2."""


def run_evaluation() -> dict:
  """Loads, evaluates and writes the result; returns it."""
  import jax  # pylint: disable=g-import-not-at-top
  import numpy as np  # pylint: disable=g-import-not-at-top

  from imexbc_jax import policy  # pylint: disable=g-import-not-at-top
  from imexbc_jax import train  # pylint: disable=g-import-not-at-top
  from imexbc_jax.envs import evaluate as evaluate_lib  # pylint: disable=g-import-not-at-top
  from imexbc_jax.envs import scores  # pylint: disable=g-import-not-at-top
  from imexbc_jax.envs import tasks  # pylint: disable=g-import-not-at-top

  if _WORKDIR.value is None:
    raise UserError('--workdir is required: the directory of a training run')
  try:
    run = policy.load_run(_WORKDIR.value, _STEP.value)
  except policy.RunError as e:
    raise UserError(str(e)) from None
  config = run.config
  episodes = _EPISODES.value or config['run']['eval_episodes']
  if episodes < 2:
    raise UserError(f'--episodes must be >= 2 for a standard error, got '
                    f'{episodes}')
  seed = config['run']['seed'] if _SEED.value is None else _SEED.value
  task = config['task']
  env = tasks.make_env(task)
  num_seeds = int(jax.tree_util.tree_leaves(run.actor_params)[0].shape[0])
  problem = evaluate_lib.cpu_seed_problem(env, num_seeds)
  if problem:
    raise UserError(f'the run\'s {problem}')
  evaluate = evaluate_lib.make_evaluator(env, run.algorithm.policy, episodes,
                                         tasks.episode_length(task))
  result = evaluate(run.actor_params, train.eval_key(seed))
  returns = np.asarray(jax.device_get(result.returns), np.float64)
  per_seed = returns.mean(axis=1)
  per_seed_se = returns.std(axis=1, ddof=1) / np.sqrt(episodes)
  source = config['score_source']
  score = scores.normalized_score(float(per_seed.mean()), task, source)
  payload = dict(
      workdir=os.path.abspath(_WORKDIR.value), step=run.step, task=task,
      episodes=episodes, seed=seed,
      first_seed=config['run'].get('first_seed', 0),
      per_seed_returns=per_seed.tolist(),
      per_seed_return_se=per_seed_se.tolist(),
      return_mean=float(per_seed.mean()),
      return_se=train.across_seed_se(per_seed, per_seed_se),
      normalized_score=score, device=jax.devices()[0].device_kind)
  out_dir = os.path.join(_WORKDIR.value, 'evaluations')
  os.makedirs(out_dir, exist_ok=True)
  path = os.path.join(out_dir, f'step_{run.step}_episodes_{episodes}.json')
  train.write_json_atomic(path, payload)
  payload['path'] = path
  return payload


def _main(argv):
  if len(argv) > 1:
    raise app.UsageError(f'unexpected arguments: {" ".join(argv[1:])}; all '
                         f'options are --flags')
  logging.set_verbosity(logging.WARNING)
  try:
    result = run_evaluation()
  except UserError as e:
    print(f'imexbc-eval: error: {e}', file=sys.stderr)
    sys.exit(2)
  score = result['normalized_score']
  print(f"step {result['step']}: return {result['return_mean']:.1f} +- "
        f"{result['return_se']:.1f} (SE over "
        f"{len(result['per_seed_returns'])} seeds, {result['episodes']} "
        f"episodes each); normalized score "
        + ('n/a' if score is None else f'{score:.1f}'))
  first = result['first_seed']
  print(f"per-seed returns (seeds {first}.."
        f"{first + len(result['per_seed_returns']) - 1}): "
        + ' '.join(f'{r:.1f}' for r in result['per_seed_returns']))
  print(f"wrote {result['path']}")


def main():
  """Console entry point of ``imexbc-eval``."""
  app.run(_main)


if __name__ == '__main__':
  main()
