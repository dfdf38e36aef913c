"""Small pure losses of ImBC and ExBC (paper: "Implicit and Explicit Policy
Constraints for Offline Reinforcement Learning").

Shapes: N ensemble members, B batch, A action dimensions. Every function is
pure and jit/vmap friendly; reductions over the batch are means.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def topk_mean(q: jax.Array, k: int) -> jax.Array:
  """Mean of the K smallest of N ensemble values, per sample (eq. 6's topK/K).

  K=1 is the ensemble minimum, K=N the ensemble mean. Gradients reach only
  the K selected members.

  Args:
    q: (N, B) ensemble values.
    k: static int, 1 <= k <= N.
  Returns:
    (B,).
  """
  chex.assert_rank(q, 2)
  n = q.shape[0]
  if not 1 <= k <= n:
    raise ValueError(f'topk must satisfy 1 <= k <= N={n}, got k={k}')
  smallest_negated, _ = jax.lax.top_k(-q.T, k)  # (B, k): K largest of -q.
  return -smallest_negated.mean(axis=-1)


def soft_bellman_target(r_t: jax.Array, done_t: jax.Array, q_tp1: jax.Array,
                        log_pi_tp1: jax.Array, alpha: jax.Array,
                        gamma: float) -> jax.Array:
  """Ensemble soft Bellman target (eq. 3) with the SAC temperature.

  y = r + gamma (1 - d) (min_j Q'_j(s', a') - alpha log pi(a'|s')), a' ~ pi(s').

  Args:
    r_t: (B,) rewards.
    done_t: (B,) 1.0 where s' is terminal.
    q_tp1: (N, B) target critics at (s', a').
    log_pi_tp1: (B,) log pi(a'|s').
    alpha: scalar temperature.
    gamma: discount.
  Returns:
    (B,) targets (callers stop their gradient).
  """
  chex.assert_rank(q_tp1, 2)
  chex.assert_equal_shape([r_t, done_t, log_pi_tp1, q_tp1[0]])
  soft_v_tp1 = q_tp1.min(axis=0) - alpha * log_pi_tp1
  return r_t + gamma * (1.0 - done_t) * soft_v_tp1


def ensemble_td_loss(q_t: jax.Array, target: jax.Array) -> jax.Array:
  """Sum over members of the mean squared TD error (eq. 8's first term).

  Args:
    q_t: (N, B) critics at dataset (s, a).
    target: (B,) Bellman targets (treated as constants).
  Returns:
    scalar: sum_i E_B[(y - Q_i(s, a))^2].
  """
  chex.assert_rank(q_t, 2)
  td = jax.lax.stop_gradient(target)[None, :] - q_t
  return jnp.mean(td * td, axis=1).sum()


def action_gradient_penalty(dq_da: jax.Array) -> jax.Array:
  """Sum over members of E_B |dQ_i/da|^2 at policy actions (eq. 8's 2nd term).

  Args:
    dq_da: (N, B, A) gradient of each member's Q with respect to the action.
  Returns:
    scalar.
  """
  chex.assert_rank(dq_da, 3)
  return jnp.sum(dq_da * dq_da, axis=-1).mean(axis=1).sum()


def wgan_discriminator_loss(d_data: jax.Array, d_policy: jax.Array) -> jax.Array:
  """Eq. 5: L_D = E_D[D(s, a)] - E_pi[D(s, a^)].

  D is pushed down on dataset actions and up on policy actions, so the policy
  term of eq. 6, +E[D(s, a^)], pulls policy actions towards the data.
  """
  chex.assert_equal_shape([d_data, d_policy])
  return d_data.mean() - d_policy.mean()


def lipschitz_gradient_penalty(dd_da: jax.Array) -> jax.Array:
  """WGAN-GP penalty E[(|dD/da| - 1)^2] at interpolated actions (Gulrajani
  et al. 2017), keeping D close to 1-Lipschitz in the action.

  Args:
    dd_da: (B, A) gradient of D at (s, eps a + (1 - eps) a^).
  Returns:
    scalar.
  """
  chex.assert_rank(dd_da, 2)
  # The epsilon keeps the norm's gradient finite where dD/da is exactly 0.
  norm = jnp.sqrt(jnp.sum(dd_da * dd_da, axis=-1) + 1e-12)
  return jnp.mean((norm - 1.0) ** 2)


def imbc_policy_loss(log_pi: jax.Array, q_policy: jax.Array,
                     d_policy: jax.Array, alpha: jax.Array, lambda_: float,
                     k: int) -> jax.Array:
  """Eq. 6: lambda E[alpha log pi(a^|s) - topK(Q(s, a^))/K]
  + (1 - lambda) E[D(s, a^)], with a^ ~ pi(s) reparameterised.

  Args:
    log_pi: (B,) log pi(a^|s).
    q_policy: (N, B) critics at (s, a^).
    d_policy: (B,) discriminator at (s, a^).
    alpha: scalar temperature (a constant here).
    lambda_: weight of the maxQ term, in [0, 1].
    k: topK.
  Returns:
    scalar.
  """
  chex.assert_equal_shape([log_pi, d_policy, q_policy[0]])
  alpha = jax.lax.stop_gradient(alpha)
  max_q_term = jnp.mean(alpha * log_pi - topk_mean(q_policy, k))
  return lambda_ * max_q_term + (1.0 - lambda_) * jnp.mean(d_policy)


def temperature_loss(alpha: jax.Array, log_pi: jax.Array,
                     target_entropy: float) -> jax.Array:
  """Eq. 7: E[-alpha log pi(a^|s) - alpha H_bar], H_bar the target entropy.

  alpha grows while the policy's entropy -log pi is below H_bar.
  """
  log_pi = jax.lax.stop_gradient(log_pi)
  return jnp.mean(-alpha * log_pi - alpha * target_entropy)


# ExBC (section 4.2). The KL f(x) = x log x has (f')^{-1}(y) = f'_*(y) =
# exp(y - 1) (eq. 14). exp overflows float32 near 88 and a few huge weights
# would swamp the batch, so above ``max_exponent`` the conjugate continues
# along its tangent: f_* stays convex and C^1, its derivative (the weight) is
# capped at exp(max_exponent), and the loss grows linearly instead of
# exponentially.
DEFAULT_MAX_EXPONENT = 5.0


def kl_conjugate(y: jax.Array, max_exponent: float = DEFAULT_MAX_EXPONENT):
  """f_*(y) = exp(y - 1), continued linearly beyond y - 1 = max_exponent."""
  z = y - 1.0
  capped = jnp.minimum(z, max_exponent)
  return jnp.exp(capped) * (1.0 + (z - capped))


def mis_weights(advantages: jax.Array, alpha: float,
                max_exponent: float = DEFAULT_MAX_EXPONENT) -> jax.Array:
  """Multiple importance sampling weight w = mean_k w_k, w_k = f'_*(A_k/alpha).

  Eq. 14 and the mean of eq. 16. M=1 is single importance sampling
  (OptiDICE-like).

  Args:
    advantages: (M, B) A_k = r + gamma (1 - d) V_k(s') - V_k(s).
    alpha: the f-divergence weight of eq. 9 (> 0).
    max_exponent: w_k = exp(min(A_k/alpha - 1, max_exponent)).
  Returns:
    (B,) weights, without gradient (they weight a log-likelihood).
  """
  chex.assert_rank(advantages, 2)
  z = jnp.minimum(advantages / alpha - 1.0, max_exponent)
  return jax.lax.stop_gradient(jnp.exp(z).mean(axis=0))


def mis_advantages(r_t: jax.Array, done_t: jax.Array, v_t: jax.Array,
                   v_tp1: jax.Array, gamma: float) -> jax.Array:
  """A_k(s, a) = r + gamma (1 - d) V_k(s') - V_k(s) for M heads: (M, B)."""
  chex.assert_rank([v_t, v_tp1], 2)
  return r_t[None] + gamma * (1.0 - done_t[None]) * v_tp1 - v_t


# How eq. 15's conjugate term is weighted (BUILD_NOTES, "ExBC").
VALUE_LOSS_FORMS = ('derived', 'printed')


def exbc_value_loss(advantages: jax.Array, v_init: jax.Array, alpha: float,
                    gamma: float,
                    max_exponent: float = DEFAULT_MAX_EXPONENT,
                    form: str = 'derived') -> jax.Array:
  """Eq. 15 with beta_k = 1/M, minimised over the value heads V_k:

  derived: E_D[sum_k beta_k alpha f_*(A_k/alpha)]
           + (1 - gamma) sum_k beta_k E_mu0[V_k(s0)]
  printed: the same without the alpha in front of f_*.

  Eq. 12 at omega = (f')^{-1}(A/alpha) (eq. 14) gives alpha f_*(A/alpha), and
  with it the minimiser has E_D[w] = 1, as a density ratio must. Eq. 15 as
  printed drops that alpha; without terminals and below the cap, its
  minimiser is the same heads shifted by a constant, whose weights are alpha
  times the derived ones (E_D[w] = alpha).

  Args:
    advantages: (M, B) advantages of a dataset batch (gradient flows into V).
    v_init: (M, B0) the heads at initial states s0 ~ mu_0.
    alpha: the f-divergence weight.
    gamma: discount.
    max_exponent: cap of A/alpha - 1 (see ``kl_conjugate``).
    form: 'derived' or 'printed'.
  Returns:
    scalar.
  """
  chex.assert_rank([advantages, v_init], 2)
  if form not in VALUE_LOSS_FORMS:
    raise ValueError(f'form must be one of {VALUE_LOSS_FORMS}, got {form!r}')
  conjugate = kl_conjugate(advantages / alpha, max_exponent).mean(axis=0)
  scale = alpha if form == 'derived' else 1.0
  return scale * conjugate.mean() + (1.0 - gamma) * v_init.mean(axis=1).mean()


def exbc_policy_loss(log_pi: jax.Array, q_policy: jax.Array,
                     log_pi_data: jax.Array, weights: jax.Array,
                     alpha: jax.Array, lambda_: float, k: int) -> jax.Array:
  """Eq. 17: lambda E[alpha log pi(a^|s) - topK(Q(s, a^))/K]
  - (1 - lambda) E[w(s, a) log pi(a|s)].

  Args:
    log_pi: (B,) log pi(a^|s), a^ ~ pi(s) reparameterised.
    q_policy: (N, B) critics at (s, a^).
    log_pi_data: (B,) log pi(a|s) of the dataset actions.
    weights: (B,) MIS weights (constants).
    alpha: SAC temperature (a constant here).
    lambda_: weight of the maxQ term.
    k: topK.
  Returns:
    scalar.
  """
  chex.assert_equal_shape([log_pi, log_pi_data, weights, q_policy[0]])
  alpha = jax.lax.stop_gradient(alpha)
  max_q_term = jnp.mean(alpha * log_pi - topk_mean(q_policy, k))
  bc_term = jnp.mean(jax.lax.stop_gradient(weights) * log_pi_data)
  return lambda_ * max_q_term - (1.0 - lambda_) * bc_term
