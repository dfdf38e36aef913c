"""The update tail that ImBC, ExBC, SAC-N, EDAC and CQL share
(``common.actor_temperature_targets_step``) against hand-written formulas: a
gradient step on the actor and on log alpha (eq. 7), and the Polyak step of
the target critics. Plain SGD stands in for Adam, whose first step has the
size of the learning rate whatever the gradient, so that the step shows the
gradient itself."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from imexbc_jax import algos
from imexbc_jax import train
from imexbc_jax.algos import common
from imexbc_jax.types import dataset_from_numpy

ACTOR_LR, ALPHA_LR, TAU, TARGET_ENTROPY = 0.01, 0.1, 0.005, -2.0


def test_actor_temperature_and_targets_match_hand_formulas():
  rng = np.random.default_rng(0)
  actor_params = {'w': jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
                  'b': jnp.asarray(rng.normal(size=4), jnp.float32)}
  old_targets = {'q': jnp.asarray(rng.normal(size=(5, 2)), jnp.float32)}
  new_critics = {'q': jnp.asarray(rng.normal(size=(5, 2)), jnp.float32)}
  noise = rng.normal(size=16)
  log_pi = jnp.asarray(noise - noise.mean() + 2.5, jnp.float32)  # mean 2.5
  actor_opt, alpha_opt = optax.sgd(ACTOR_LR), optax.sgd(ALPHA_LR)
  log_alpha = jnp.asarray(np.log(0.3), jnp.float32)
  state = common.SoftActorCriticState(
      actor_params=actor_params, critic_params=new_critics,
      target_critic_params=old_targets, log_alpha=log_alpha,
      actor_opt_state=actor_opt.init(actor_params), critic_opt_state=(),
      alpha_opt_state=alpha_opt.init(log_alpha), key=jax.random.PRNGKey(0),
      step=jnp.asarray(0))

  def actor_loss(params):  # gradients 2 (w - 1) and 2 b
    loss = jnp.sum((params['w'] - 1.0) ** 2) + jnp.sum(params['b'] ** 2)
    return loss, (log_pi, {'actor_loss': loss})

  fields, metrics = jax.jit(
      lambda s: common.actor_temperature_targets_step(
          actor_loss, actor_opt, alpha_opt, s, new_critics, TARGET_ENTROPY,
          TAU))(state)

  assert set(fields) == {'actor_params', 'actor_opt_state', 'log_alpha',
                         'alpha_opt_state', 'target_critic_params'}
  np.testing.assert_allclose(metrics['actor_loss'],
                             actor_loss(actor_params)[0], rtol=1e-6)
  w, b = (np.asarray(actor_params[k], np.float64) for k in ('w', 'b'))
  np.testing.assert_allclose(
      fields['actor_params']['w'], w - ACTOR_LR * 2 * (w - 1),
      rtol=0, atol=1e-6)
  np.testing.assert_allclose(
      fields['actor_params']['b'], b - ACTOR_LR * 2 * b,
      rtol=0, atol=1e-6)
  # Eq. 7: d/d log alpha of E[-alpha (log pi + H_bar)] = -alpha E[log pi + H_bar].
  grad = -0.3 * np.mean(np.asarray(log_pi, np.float64) + TARGET_ENTROPY)
  np.testing.assert_allclose(
      fields['log_alpha'], np.log(0.3) - ALPHA_LR * grad,
      rtol=0, atol=1e-6)
  # Entropy -E[log pi] = -2.5 is below H_bar = -2, so alpha must grow.
  assert fields['log_alpha'] > log_alpha
  np.testing.assert_allclose(
      fields['target_critic_params']['q'],
      (1 - TAU) * np.asarray(old_targets['q']) + TAU * np.asarray(
          new_critics['q']), rtol=1e-6, atol=1e-7)


def test_holding_the_temperature_keeps_alpha_and_its_optimiser_state():
  state = common.SoftActorCriticState(
      actor_params={'w': jnp.ones(3)}, critic_params={'q': jnp.ones(2)},
      target_critic_params={'q': jnp.zeros(2)},
      log_alpha=jnp.asarray(0.5), actor_opt_state=optax.sgd(0.1).init(
          {'w': jnp.ones(3)}),
      critic_opt_state=(), alpha_opt_state=common.adam(0.1).init(
          jnp.asarray(0.5)),
      key=jax.random.PRNGKey(0), step=jnp.asarray(0))
  actor_loss = lambda p: (jnp.sum(p['w'] ** 2),
                          (jnp.full(8, 3.0), {}))  # entropy -3 < H_bar
  for tune in (True, False):
    fields, _ = common.actor_temperature_targets_step(
        actor_loss, optax.sgd(0.1), common.adam(0.1), state,
        state.critic_params, TARGET_ENTROPY, TAU, tune_temperature=tune)
    moved = float(fields['log_alpha']) != 0.5
    assert moved == tune
    if not tune:
      assert fields['alpha_opt_state'] is state.alpha_opt_state
    np.testing.assert_allclose(fields['actor_params']['w'], 0.8)


def _random_dataset(seed, n=300, obs=4, act=2):
  rng = np.random.default_rng(seed)
  data = dataset_from_numpy(
      rng.normal(size=(n, obs)), rng.uniform(-0.9, 0.9, (n, act)),
      rng.normal(size=n), rng.normal(size=(n, obs)),
      rng.uniform(size=n) < 0.05, np.arange(n) % 100 == 0)
  return obs, act, data


@pytest.mark.parametrize('name', ['imbc', 'exbc'])
def test_lambda_zero_holds_alpha_through_training(name, fast_compile):
  """At lambda = 0 the actor loss has no alpha log pi term; eq. 7 alone would
  raise log alpha by its learning rate every step (BUILD_NOTES)."""
  module = algos.get(name)
  obs, act, data = _random_dataset(seed=1)
  for lambda_ in (0.0, 0.5):
    config = dataclasses.replace(
        module.default_config(), hidden_dims=(16,), batch_size=16,
        ensemble_size=2, topk=1, lambda_=lambda_, init_alpha=0.3).validate()
    algorithm = module.make(config, obs, act)
    states = jax.vmap(algorithm.init)(train.seed_keys(0, 1))
    chunk = fast_compile(train.make_train_chunk(algorithm.update, 20),
                         states, data)
    states, _ = chunk(states, data)
    held = np.all(np.asarray(states.log_alpha) == np.float32(np.log(0.3)))
    assert held == (lambda_ == 0.0), lambda_


@pytest.mark.parametrize('name', ['imbc', 'exbc'])
def test_lambda_zero_skips_the_critics_and_leaves_the_actor_as_it_was(
    name, fast_compile):
  """At lambda = 0 eq. 6 / eq. 17 read no Q, so the critics are not trained.
  The actor must still follow the same path as with the critics trained:
  lambda = 1e-30 trains them (and alpha) but weights them out of the actor's
  loss below float32 resolution."""
  module = algos.get(name)
  obs, act, data = _random_dataset(seed=2)
  out = {}
  for lambda_ in (0.0, 1e-30):
    config = dataclasses.replace(
        module.default_config(), hidden_dims=(16,), batch_size=16,
        ensemble_size=2, topk=1, lambda_=lambda_).validate()
    algorithm = module.make(config, obs, act)
    states = jax.vmap(algorithm.init)(train.seed_keys(0, 1))
    init = jax.tree_util.tree_map(np.array, states)  # the chunk donates states
    chunk = fast_compile(train.make_train_chunk(algorithm.update, 20),
                         states, data)
    states, metrics = chunk(states, data)
    out[lambda_] = (init, states, metrics)
  init, skipped, metrics = out[0.0]
  _, trained, trained_metrics = out[1e-30]
  for field in ('critic_params', 'target_critic_params', 'critic_opt_state'):
    for a, b in zip(jax.tree_util.tree_leaves(getattr(skipped, field)),
                    jax.tree_util.tree_leaves(getattr(init, field))):
      np.testing.assert_array_equal(a, b)
  # The comparison run did train its critics, so the check above means
  # something.
  assert not np.allclose(
      jax.tree_util.tree_leaves(trained.critic_params)[0],
      jax.tree_util.tree_leaves(init.critic_params)[0])
  assert 'critic_loss' not in metrics and 'q_policy_topk' not in metrics
  assert 'critic_loss' in trained_metrics
  for a, b in zip(jax.tree_util.tree_leaves(skipped.actor_params),
                  jax.tree_util.tree_leaves(trained.actor_params)):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(metrics['actor_loss'],
                             trained_metrics['actor_loss'], rtol=1e-5,
                             atol=1e-6)
