r"""Plain behaviour cloning on a locomotion dataset: the reference for BC halves.

Trains the package's tanh-Gaussian actor on the dataset's actions alone
(unweighted log-likelihood, or MSE of tanh(mean)), several seeds vmapped in one
program, and evaluates it in MJX with the learners' evaluator. If ExBC at
--lambda_=0 (weighted BC) or ImBC at --lambda_=0 (Wasserstein imitation) score
far below this on the same data, size and steps, the weighting or the
discriminator is what costs them (BUILD_NOTES, "Dataset suites", session 25).

Usage:
  PYTHONPATH=. python experiments/plain_bc_probe.py \
      --dataset=hopper-medium-mjx-v0 --hidden=64,64 --steps=30000 --seeds=2
"""

import sys
import time

from absl import app
from absl import flags
import jax
import jax.numpy as jnp
import numpy as np
import optax

from imexbc_jax import networks
from imexbc_jax.algos import common
from imexbc_jax.data import registry
from imexbc_jax.envs import evaluate
from imexbc_jax.envs import locomotion
from imexbc_jax.envs import scores

_DATASET = flags.DEFINE_string('dataset', 'hopper-medium-mjx-v0', 'Dataset.')
_HIDDEN = flags.DEFINE_list('hidden', ['64', '64'], 'Actor hidden widths.')
_STEPS = flags.DEFINE_integer('steps', 30_000, 'Gradient steps per seed.')
_SEEDS = flags.DEFINE_integer('seeds', 2, 'Seeds, trained together.')
_BATCH = flags.DEFINE_integer('batch_size', 256, 'Batch size.')
_LR = flags.DEFINE_float('lr', 3e-4, 'Adam learning rate.')
_LOSS = flags.DEFINE_enum('loss', 'nll', ['nll', 'mse'], 'nll: -log pi(a|s); '
                          'mse: |tanh(mean(s)) - a|^2.')
_EPISODES = flags.DEFINE_integer('episodes', 100, 'Evaluation episodes/seed.')
_CHUNK = 1000
flags.register_validator('steps', lambda s: s > 0 and s % _CHUNK == 0,
                         f'--steps must be a positive multiple of {_CHUNK}')


def main(argv):
  del argv
  try:
    info = registry.resolve(_DATASET.value)
    env = locomotion.make_env(info.task)  # Locomotion only: one env's scores.
    data = registry.load(info)
  except (OSError, ValueError) as e:  # DatasetError included.
    sys.exit(f'plain_bc_probe.py: error: {e}')
  # The same guard as imexbc-train's: the evaluators step CPU episodes in
  # batches small enough not to hang, but one episode of every seed must fit.
  problem = evaluate.cpu_seed_problem(env, _SEEDS.value)
  if problem:
    sys.exit(f'plain_bc_probe.py: error: --seeds: {problem}')
  obs, actions = data.observations, data.actions
  actor = networks.TanhGaussianActor(tuple(int(w) for w in _HIDDEN.value),
                                     actions.shape[1])
  optimizer = optax.adam(_LR.value)

  def loss_fn(params, o, a):
    mean, log_std = actor.apply(params, o)
    if _LOSS.value == 'mse':
      return jnp.mean(jnp.square(jnp.tanh(mean) - a))
    return -jnp.mean(networks.tanh_gaussian_log_prob(mean, log_std, a))

  def init(key):
    params = actor.init(key, obs[:1])
    return params, optimizer.init(params)

  # The data are arguments, not constants baked into the compiled program.
  def train_chunk(params, opt_state, key, obs, actions):
    def step(carry, k):
      params, opt_state = carry
      idx = jax.random.randint(k, (_BATCH.value,), 0, obs.shape[0])
      loss, grads = jax.value_and_grad(loss_fn)(params, obs[idx], actions[idx])
      updates, opt_state = optimizer.update(grads, opt_state, params)
      return (optax.apply_updates(params, updates), opt_state), loss
    (params, opt_state), losses = jax.lax.scan(
        step, (params, opt_state), jax.random.split(key, _CHUNK))
    return params, opt_state, losses.mean()

  keys = jax.random.split(jax.random.PRNGKey(0), _SEEDS.value)
  params, opt_state = jax.vmap(init)(keys)
  chunk = jax.jit(jax.vmap(train_chunk, in_axes=(0, 0, 0, None, None)))
  start = time.time()
  for c in range(_STEPS.value // _CHUNK):
    params, opt_state, loss = chunk(
        params, opt_state, jax.vmap(lambda k: jax.random.fold_in(k, c))(keys),
        obs, actions)
  train_s = time.time() - start

  evaluator = evaluate.make_evaluator(
      env, common.tanh_gaussian_mode(actor), _EPISODES.value)
  result = evaluator(params, jax.random.PRNGKey(1))
  per_seed = np.asarray(result.returns).mean(axis=1)
  norm = [scores.normalized_score(r, info.task, info.score_source)
          for r in per_seed]
  print(f'| dataset | hidden | loss | steps | seeds | final loss | return '
        f'(per seed) | normalised | train s |')
  print('|---|---|---|---|---|---|---|---|---|')
  print(f'| {_DATASET.value} | {"x".join(_HIDDEN.value)} | {_LOSS.value} | '
        f'{_STEPS.value} | {_SEEDS.value} | {float(np.mean(loss)):.3f} | '
        f'{per_seed.mean():.1f} ({" ".join(f"{r:.1f}" for r in per_seed)}) | '
        f'{np.mean(norm):.1f} | {train_s:.0f} |')


if __name__ == '__main__':
  app.run(main)
