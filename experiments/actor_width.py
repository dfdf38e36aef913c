"""How wide is a trained tanh-Gaussian actor, and does sampling it score
differently from its mode?

For each seed of a run's latest checkpoint: the median std and median |mean|
of the pre-tanh Gaussian over states drawn from the run's own dataset, the
share of sampled pre-tanh coordinates in tanh's flat part (|u| > 2.65, where
d tanh/du < 0.02), and the mean return over the same MJX episodes of the mode
tanh(mean) (the protocol's evaluation) and of sampled actions:

  python experiments/actor_width.py --workdir=runs/exbc --episodes=100

Used for "Medium on the CPU" in BUILD_NOTES.md.
"""

import sys

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np

from imexbc_jax import networks
from imexbc_jax import policy
from imexbc_jax import train
from imexbc_jax.envs import evaluate
from imexbc_jax.envs import tasks

_WORKDIR = flags.DEFINE_string('workdir', None, 'Run directory.', required=True)
_STATES = flags.DEFINE_integer('states', 20000, 'Dataset states to measure.',
                               lower_bound=1)
_EPISODES = flags.DEFINE_integer('episodes', 100, 'MJX episodes per seed.',
                                 lower_bound=1)

# The algorithms whose actor is networks.TanhGaussianActor.
TANH_GAUSSIAN = ('imbc', 'exbc', 'sac_n', 'edac', 'cql', 'iql')
FLAT_U = float(np.arctanh(0.99))  # d tanh/du = 1 - 0.99^2 < 0.02 beyond


def main(argv):
  del argv
  try:
    run = policy.load_run(_WORKDIR.value)
    algo = run.config['algo']
    if algo not in TANH_GAUSSIAN:
      raise ValueError(f'--algo={algo} has no tanh-Gaussian actor; give a run '
                       f'of {", ".join(TANH_GAUSSIAN)}')
    dataset = policy.run_dataset(run)
  except (OSError, ValueError) as e:  # RunError and DatasetError included.
    sys.exit(f'actor_width.py: error: {e}')
  actor = networks.TanhGaussianActor(
      tuple(run.config['algo_config']['hidden_dims']), run.act_dim)
  rng = np.random.default_rng(0)
  observations = np.asarray(dataset.observations)
  rows = rng.choice(len(observations), min(_STATES.value, len(observations)),
                    replace=False)
  states = jnp.asarray(observations[np.sort(rows)])
  mean, log_std = jax.vmap(actor.apply, in_axes=(0, None))(run.actor_params,
                                                           states)
  mean, std = np.asarray(mean), np.exp(np.asarray(log_std))
  u = mean + std * rng.standard_normal(mean.shape)

  def sample(params, obs, key):
    # Environment observations, standardised as in training when it was on.
    m, ls = actor.apply(params, run.algorithm.network_observations(obs))
    return jnp.tanh(m + jnp.exp(ls) * jax.random.normal(key, m.shape))

  task = run.config['task']
  env = tasks.make_env(task)
  # The same guard as imexbc-eval's: the evaluators step CPU episodes in
  # batches small enough not to hang, but one episode of every seed must fit.
  problem = evaluate.cpu_seed_problem(env, mean.shape[0])
  if problem:
    sys.exit(f"actor_width.py: error: the run's {problem}")
  key = train.eval_key(run.config['run']['seed'])
  length = tasks.episode_length(task)
  mode_returns = evaluate.make_evaluator(
      env, run.algorithm.policy, _EPISODES.value, length)(run.actor_params,
                                                          key).returns
  sampled_returns = evaluate.make_sampling_evaluator(
      env, sample, _EPISODES.value, length)(run.actor_params, key).returns
  first = run.config['run'].get('first_seed', 0)
  print(f'{task}, step {run.step}, {len(rows)} dataset states, '
        f'{_EPISODES.value} episodes per seed')
  print('| seed | median std | median abs(mean) | sampled abs(u) > 2.65 | '
        'return of the mode | return of sampled actions |')
  print('|---|---|---|---|---|---|')
  for i in range(mean.shape[0]):
    print(f'| {first + i} | {np.median(std[i]):.3f} | '
          f'{np.median(np.abs(mean[i])):.3f} | '
          f'{np.mean(np.abs(u[i]) > FLAT_U):.3f} | '
          f'{float(np.mean(mode_returns[i])):.1f} | '
          f'{float(np.mean(sampled_returns[i])):.1f} |')
  print(f'dataset actions with abs(a) > 0.99: '
        f'{np.mean(np.abs(np.asarray(dataset.actions)) > 0.99):.3f}')


if __name__ == '__main__':
  app.run(main)
