"""ImBC's update: determinism, one compile per chunk shape, seeds on a vmap
axis equal to single-seed runs, and a tiny learning problem."""

import dataclasses

import jax
import numpy as np
import pytest

from imexbc_jax.algos import imbc
from imexbc_jax import train
from imexbc_jax.types import dataset_from_numpy

OBS, ACT = 4, 2
SMALL = imbc.ImBCConfig(ensemble_size=3, topk=2, hidden_dims=(32, 32),
                        batch_size=64)


def _random_dataset(n=2000, seed=0):
  rng = np.random.default_rng(seed)
  return dataset_from_numpy(
      rng.normal(size=(n, OBS)), rng.uniform(-1, 1, (n, ACT)),
      rng.normal(size=n), rng.normal(size=(n, OBS)),
      (rng.uniform(size=n) < 0.05), np.zeros(n, bool))


@pytest.fixture(scope='module')
def setup():
  algo = imbc.make(SMALL, OBS, ACT)
  chunk = train.make_train_chunk(algo.update, 20)
  return algo, chunk, _random_dataset(), jax.jit(jax.vmap(algo.init))


def _leaves(tree):
  return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_training_is_deterministic_for_a_fixed_key(setup):
  algo, chunk, data, init = setup
  outs = []
  for _ in range(2):
    states = init(train.seed_keys(7, 2))
    states, metrics = chunk(states, data)
    outs.append((_leaves(states), _leaves(metrics)))
  for a, b in zip(outs[0][0] + outs[0][1], outs[1][0] + outs[1][1]):
    np.testing.assert_array_equal(a, b)
  # A different root seed gives different parameters.
  other = chunk(init(train.seed_keys(8, 2)), data)[0]
  assert not np.allclose(_leaves(other.actor_params)[0],
                         _leaves(outs[0][0])[0])


def test_second_chunk_does_not_recompile(setup):
  algo, _, data, init = setup
  chunk = train.make_train_chunk(algo.update, 10)
  states = init(train.seed_keys(0, 2))
  states, _ = chunk(states, data)
  states, _ = chunk(states, data)
  states, _ = chunk(states, data)
  assert chunk._cache_size() == 1  # pylint: disable=protected-access
  assert int(states.step[0]) == 30


def test_seed_i_of_many_equals_a_single_seed_run(setup):
  algo, chunk, data, init = setup
  keys = train.seed_keys(3, 2)
  many = init(keys)
  one = init(keys[1:2])
  # Same initial parameters, exactly.
  for a, b in zip(_leaves(many), _leaves(one)):
    np.testing.assert_array_equal(a[1], b[0])
  # Same batches: the batch key of seed 1 is the single run's batch key.
  k_many = jax.random.split(many.key[1], 6)[1]
  k_one = jax.random.split(one.key[0], 6)[1]
  b_many = imbc.sample_batch(data, k_many, 64)
  b_one = imbc.sample_batch(data, k_one, 64)
  np.testing.assert_array_equal(b_many.observations, b_one.observations)
  # After training, equal up to floating-point reassociation in batched matmuls.
  many, _ = chunk(many, data)
  one, _ = chunk(one, data)
  for a, b in zip(_leaves(many.actor_params), _leaves(one.actor_params)):
    np.testing.assert_allclose(a[1], b[0], rtol=2e-4, atol=2e-5)
  # Keys of a run do not depend on how many seeds it has.
  np.testing.assert_array_equal(train.seed_keys(3, 10)[:2], keys)
  # A part of a run (--first_seed) gets the keys of those seeds.
  np.testing.assert_array_equal(train.seed_keys(3, 10)[4:7],
                                train.seed_keys(3, 3, first_seed=4))


def test_update_outputs_and_parameter_movement(setup):
  algo, chunk, data, init = setup
  states = init(train.seed_keys(1, 1))
  before = {f: _leaves(getattr(states, f)) for f in (
      'actor_params', 'critic_params', 'disc_params', 'target_critic_params')}
  new, metrics = chunk(states, data)  # donates ``states``
  for name in ('critic_loss', 'td_loss', 'q_grad_penalty', 'disc_loss',
               'disc_gp', 'actor_loss', 'alpha', 'entropy'):
    assert metrics[name].shape == (1,)
    assert np.isfinite(metrics[name]).all(), name
  for field in ('actor_params', 'critic_params', 'disc_params'):
    after = _leaves(getattr(new, field))
    assert any(not np.allclose(a, b)
               for a, b in zip(before[field], after)), field
  # Targets move by Polyak averaging: strictly between old and new critics.
  t_before = before['target_critic_params'][1]
  t_after = _leaves(new.target_critic_params)[1]
  assert 0 < np.abs(t_after - t_before).max() < np.abs(
      _leaves(new.critic_params)[1] - t_before).max()


def test_weight_clip_keeps_discriminator_weights_bounded():
  config = dataclasses.replace(SMALL, lipschitz='weight_clip',
                               disc_weight_clip=0.05)
  algo = imbc.make(config, OBS, ACT)
  states = jax.jit(jax.vmap(algo.init))(train.seed_keys(0, 1))
  states, metrics = train.make_train_chunk(algo.update, 5)(states,
                                                            _random_dataset())
  assert 'disc_gp' not in metrics
  assert max(np.abs(x).max() for x in _leaves(states.disc_params)) <= 0.05


@pytest.mark.parametrize('changes,match', [
    (dict(topk=4), 'topk'), (dict(topk=0), 'topk'),
    (dict(lambda_=1.5), 'lambda_'), (dict(gamma=1.0), 'gamma'),
    (dict(lipschitz='spectral'), 'lipschitz'), (dict(ensemble_size=0),
                                                'ensemble_size')])
def test_invalid_configs_fail_clearly(changes, match):
  with pytest.raises(ValueError, match=match):
    imbc.make(dataclasses.replace(SMALL, **changes), OBS, ACT)


def test_learns_a_one_step_problem():
  """gamma=0, reward -(a - a*(s))^2: pure maxQ (lambda=1) must find a*(s)."""
  rng = np.random.default_rng(0)
  n = 4000
  obs = rng.normal(size=(n, OBS)).astype(np.float32)
  best = 0.6 * np.tanh(obs[:, :ACT])
  act = rng.uniform(-1, 1, (n, ACT)).astype(np.float32)
  rew = -np.sum((act - best) ** 2, axis=-1)
  data = dataset_from_numpy(obs, act, rew, obs, np.ones(n), np.ones(n, bool))
  config = dataclasses.replace(SMALL, lambda_=1.0, gamma=0.0, batch_size=128,
                               actor_lr=1e-3, critic_lr=1e-3, q_grad_penalty=0.0,
                               init_alpha=0.01)
  algo = imbc.make(config, OBS, ACT)
  states = jax.jit(jax.vmap(algo.init))(train.seed_keys(0, 1))
  chunk = train.make_train_chunk(algo.update, 500)
  actor = lambda s: algo.policy(jax.tree_util.tree_map(lambda x: x[0],
                                                       s.actor_params), obs)
  error_before = np.abs(np.asarray(actor(states)) - best).mean()
  for _ in range(4):
    states, _ = chunk(states, data)
  error_after = np.abs(np.asarray(actor(states)) - best).mean()
  assert error_before > 0.25
  assert error_after < 0.12, (error_before, error_after)
