"""Every registered algorithm against the shared training loop: the state's
structure and shapes through a chunk, per-seed metrics, finite initial
states, and the deterministic bounded policy. Training itself (finite,
deterministic, a few hundred updates) is tested in each algorithm's file."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imexbc_jax import algos
from imexbc_jax import train
from imexbc_jax.types import dataset_from_numpy

OBS, ACT, SEEDS, STEPS = 5, 3, 2, 3
NAMES = ('cql', 'edac', 'exbc', 'imbc', 'iql', 'sac_n', 'td3_bc')


def _dataset(n=500, seed=0):
  rng = np.random.default_rng(seed)
  starts = np.zeros(n, bool)
  starts[::100] = True
  return dataset_from_numpy(
      rng.normal(size=(n, OBS)), rng.uniform(-1, 1, (n, ACT)),
      rng.normal(size=n), rng.normal(size=(n, OBS)),
      rng.uniform(size=n) < 0.05, starts)


def _small(module):
  config = module.default_config()
  changes = dict(hidden_dims=(16, 16), batch_size=32)
  if config.ensemble_size > 2:
    changes['ensemble_size'] = 3
  if hasattr(config, 'topk'):
    changes['topk'] = 2
  return dataclasses.replace(config, **changes).validate()


def test_the_registry_holds_every_method():
  assert algos.ALGORITHMS == NAMES
  with pytest.raises(ValueError, match='unknown algorithm'):
    algos.get('sac')


@pytest.mark.parametrize('name', NAMES)
def test_algorithm_fits_the_shared_loop(name):
  """jit(vmap(init)) runs; the production train chunk keeps
  the state's structure and shapes and gives per-seed metrics (traced with
  eval_shape: each algorithm's own tests execute and check its updates)."""
  module = algos.get(name)
  assert module.NAME == name
  data = _dataset()
  config = algos.config_for_dataset(_small(module), data)
  # Only TD3+BC takes settings from the data (its observation statistics).
  assert (config != _small(module)) == (name == 'td3_bc')
  algorithm = module.make(config, OBS, ACT)
  assert algorithm.name == name
  keys = train.seed_keys(0, SEEDS)
  # XLA's backend at -O0 compiles the same program (HLO) ~4x faster here.
  states = jax.jit(jax.vmap(algorithm.init)).lower(keys).compile(
      {'xla_backend_optimization_level': 0})(keys)
  for leaf in jax.tree_util.tree_leaves(states):
    assert leaf.shape[0] == SEEDS
    assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
  assert np.all(np.asarray(states.step) == 0)
  shapes = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), states)
  chunk = train.make_train_chunk(algorithm.update, STEPS)
  new_states, metrics = jax.eval_shape(chunk, states, data)
  assert jax.tree_util.tree_map(lambda x: (x.shape, x.dtype),
                                new_states) == shapes
  assert {'critic_loss', 'actor_loss'} <= set(metrics)
  for key, value in metrics.items():
    assert value.shape == (SEEDS,), key
  # The evaluation policy: deterministic, in the action box, per seed.
  obs = jnp.asarray(np.random.default_rng(1).normal(size=(7, OBS)) * 5,
                    jnp.float32)
  act = jax.jit(jax.vmap(algorithm.policy, in_axes=(0, None)))
  actions = act(algorithm.actor_params(states), obs)
  assert actions.shape == (SEEDS, 7, ACT)
  assert np.all(np.abs(np.asarray(actions)) <= 1.0)
  np.testing.assert_array_equal(
      np.asarray(actions), np.asarray(act(algorithm.actor_params(states), obs)))
  # By default only IQL (its reward scaling) and TD3+BC (its state
  # normalisation) change the data before training.
  prepared = algorithm.prepare_dataset(data)
  same = jax.tree_util.tree_map(
      lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))),
      prepared, data)
  assert all(jax.tree_util.tree_leaves(same)) == (
      name not in ('iql', 'td3_bc')), same


@pytest.mark.parametrize('name', NAMES)
def test_every_algorithm_can_standardise_observations(name):
  """normalize_observations: the dataset standardised once (s, s' and the
  initial states, other fields as the method prepares them) and the policy
  given raw observations equal to the plain policy on standardised ones."""
  module = algos.get(name)
  data = _dataset()
  raw = np.asarray(data.observations, np.float64) * [1, 3, 0.1, 10, 2] + [
      5, -1, 0, 2, 40]
  data = data.replace(observations=jnp.asarray(raw, jnp.float32),
                      next_observations=data.next_observations * 4 - 3,
                      initial_observations=data.initial_observations + 7)
  plain_config = dataclasses.replace(_small(module),
                                     normalize_observations=False)
  on = algos.config_for_dataset(
      dataclasses.replace(plain_config, normalize_observations=True), data)
  x = np.asarray(data.observations, np.float64)
  mean, std = x.mean(0), x.std(0) + 1e-3
  np.testing.assert_allclose(on.observation_mean, mean, rtol=1e-10)
  np.testing.assert_allclose(on.observation_std, std, rtol=1e-10)
  normalized, plain = module.make(on, OBS, ACT), module.make(plain_config,
                                                             OBS, ACT)
  prepared, unnormalized = (normalized.prepare_dataset(data),
                            plain.prepare_dataset(data))
  standardize = lambda o: (np.asarray(o, np.float64) - mean) / std
  for field in ('observations', 'next_observations', 'initial_observations'):
    np.testing.assert_allclose(getattr(prepared, field),
                               standardize(getattr(data, field)), rtol=1e-5,
                               atol=1e-5)
  for field in ('actions', 'rewards', 'dones', 'episode_starts'):
    np.testing.assert_array_equal(getattr(prepared, field),
                                  getattr(unnormalized, field))
  params = normalized.actor_params(normalized.init(jax.random.key(2)))
  obs = jnp.asarray(raw[:6], jnp.float32)
  np.testing.assert_allclose(
      normalized.policy(params, obs),
      plain.policy(params, jnp.asarray(standardize(obs), jnp.float32)),
      rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(normalized.network_observations(obs),
                             standardize(obs), rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(plain.network_observations(obs), obs)


def test_every_algorithm_uses_per_array_adam():
  # Per-array Adam states (STATE_FORMAT 3): mu mirrors the parameter tree,
  # where raveled Adam has one vector.
  from imexbc_jax.algos import common  # pylint: disable=g-import-not-at-top
  for name in NAMES:
    module = algos.get(name)
    algorithm = module.make(
        algos.config_for_dataset(_small(module), _dataset()), OBS, ACT)
    state = jax.eval_shape(algorithm.init, jax.random.key(0))
    opt_states = [getattr(state, f) for f in state.__dataclass_fields__
                  if f.endswith('opt_state')]
    assert opt_states, name
    for opt_state in opt_states:
      leaves = jax.tree.leaves(opt_state[0].mu)
      assert not (len(leaves) == 1 and leaves[0].ndim == 1), name
  assert common.STATE_FORMAT == 3


def test_raveled_adam_matches_per_array_adam():
  import optax  # pylint: disable=g-import-not-at-top
  from imexbc_jax.algos import common  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(3)
  params = {'w': jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
            'b': jnp.asarray(rng.normal(size=3), jnp.float32),
            'log_alpha': jnp.asarray(0.2, jnp.float32)}
  reference, raveled = common.adam(1e-2, b1=0.5), common.raveled_adam(
      1e-2, b1=0.5)
  ref_params, ref_state = params, reference.init(params)
  new_params, new_state = params, raveled.init(params)
  for _ in range(5):
    grads = jax.tree.map(
        lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32), params)
    updates, ref_state = reference.update(grads, ref_state, ref_params)
    ref_params = optax.apply_updates(ref_params, updates)
    updates, new_state = raveled.update(grads, new_state, new_params)
    new_params = optax.apply_updates(new_params, updates)
    # Elementwise maths; only the vectorisation, hence the rounding, differs.
    for key in params:
      np.testing.assert_allclose(new_params[key], ref_params[key], rtol=1e-6,
                                 atol=1e-7)
    assert not np.allclose(new_params['w'], params['w'])
  np.testing.assert_allclose(
      new_state[0].nu, jnp.concatenate([ref_state[0].nu[k].ravel()
                                        for k in sorted(params)]), rtol=1e-6)
