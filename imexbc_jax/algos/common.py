"""Pieces every ensemble actor-critic here shares: batch sampling, the eq. 8
critic step, the eq. 7 temperature step and optimiser application."""

from __future__ import annotations

from typing import Any, NamedTuple, Callable, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from imexbc_jax import losses
from imexbc_jax import networks
from imexbc_jax.types import Dataset
from imexbc_jax.types import Transition


class Algorithm(NamedTuple):
  """The pure functions of one algorithm, built for fixed sizes."""
  name: str
  config: Any
  init: Callable[[jax.Array], Any]
  update: Callable[[Any, Dataset], Tuple[Any, dict]]
  # (actor_params, observations (B, obs)) -> deterministic actions (B, act).
  policy: Callable[[Any, jax.Array], jax.Array]
  actor_params: Callable[[Any], Any]


def sample_batch(dataset: Dataset, key: jax.Array, batch_size: int) -> Transition:
  """Uniform sample of transitions with replacement, on device."""
  idx = jax.random.randint(key, (batch_size,), 0, dataset.rewards.shape[0])
  return Transition(observations=dataset.observations[idx],
                    actions=dataset.actions[idx],
                    rewards=dataset.rewards[idx],
                    next_observations=dataset.next_observations[idx],
                    dones=dataset.dones[idx])


def optimizer_step(optimizer: optax.GradientTransformation, grads, opt_state,
                   params):
  """One optax step: returns (new params, new optimiser state)."""
  updates, opt_state = optimizer.update(grads, opt_state, params)
  return optax.apply_updates(params, updates), opt_state


def critic_loss(critic: nn.Module, critic_params, observations, actions,
                target, policy_actions, penalty_weight: float):
  """Eq. 8 summed over members: TD loss + c |dQ_i/da^|^2 at (s, a^).

  Args:
    critic: the single-member module; ``critic_params`` carry axis N.
    observations, actions: (B, obs), (B, act) dataset batch.
    target: (B,) Bellman targets (constants).
    policy_actions: (B, act) detached a^ ~ pi(s) where the penalty applies.
    penalty_weight: c.
  Returns:
    (loss, metrics).
  """
  q_t = networks.ensemble_apply(critic, critic_params, observations, actions)
  td_loss = losses.ensemble_td_loss(q_t, target)
  if penalty_weight:
    # Each sample's Q depends only on its own action, so the gradient of the
    # batch sum gives every per-sample dQ_i/da at once.
    dq_da = jax.vmap(
        jax.grad(lambda p, a: critic.apply(p, observations, a).sum(),
                 argnums=1), in_axes=(0, None))(critic_params, policy_actions)
    penalty = losses.action_gradient_penalty(dq_da)
  else:  # c = 0 skips the double backward pass, the dearest part of eq. 8.
    penalty = jnp.zeros((), q_t.dtype)
  loss = td_loss + penalty_weight * penalty
  return loss, dict(critic_loss=loss, td_loss=td_loss, q_grad_penalty=penalty,
                    q_data_mean=q_t.mean(),
                    q_ensemble_std=q_t.std(axis=0).mean())


def soft_critic_step(critic: nn.Module, optimizer, critic_params,
                     target_params, opt_state, batch: Transition, next_actions,
                     next_log_pi, penalty_actions, alpha, gamma: float,
                     penalty_weight: float):
  """Eq. 3 target from the target critics, then one eq. 8 step.

  Returns:
    (critic_params, opt_state, metrics).
  """
  q_tp1 = networks.ensemble_apply(critic, target_params,
                                  batch.next_observations, next_actions)
  target = losses.soft_bellman_target(batch.rewards, batch.dones, q_tp1,
                                      next_log_pi, alpha, gamma)
  grads, metrics = jax.grad(critic_loss, argnums=1, has_aux=True)(
      critic, critic_params, batch.observations, batch.actions,
      jax.lax.stop_gradient(target), jax.lax.stop_gradient(penalty_actions),
      penalty_weight)
  critic_params, opt_state = optimizer_step(optimizer, grads, opt_state,
                                            critic_params)
  metrics['target_mean'] = target.mean()
  return critic_params, opt_state, metrics


def temperature_step(optimizer, log_alpha, opt_state, log_pi,
                     target_entropy: float):
  """Eq. 7 through log alpha, which keeps alpha > 0."""
  grad = jax.grad(lambda la: losses.temperature_loss(jnp.exp(la), log_pi,
                                                     target_entropy))(log_alpha)
  return optimizer_step(optimizer, grad, opt_state, log_alpha)
