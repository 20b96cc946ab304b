"""Losses of both phases (paper §4) and GAE. Pure functions returning `(loss, metrics)`.

Phase 1 (PPO):   L = L^CLIP(θ) + c1 · L^VF(φ)           Eq. (4)-(7), no entropy bonus.
Phase 2 (TPO):   L = L^PF(θ)   + c3 · L^VF(φ)           Eq. (5), (6), (8), (9);
                 optionally + tpo_ppo_coef · L^CLIP on the search's played actions (off).

Letters: T time, B envs, A action dims, M minibatch.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
from flax import struct

from tpo_jax import networks as networks_lib


def gae(
  rewards: jax.Array,
  values: jax.Array,
  next_values: jax.Array,
  terminated: jax.Array,
  done: jax.Array,
  discount: float,
  gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
  """Generalised advantage estimation over a rollout, as a reverse `lax.scan`.

  δ_t = r_t + γ (1 - term_t) v(s_{t+1}) - v(s_t);   A_t = δ_t + γ λ (1 - done_t) A_{t+1}.
  `next_values` is v of the observation *reached* by step t, before any auto-reset, so a time
  limit bootstraps (truncation is not termination) while the advantage recursion still stops at
  every episode boundary.

  Args: all [T, B]. `terminated`/`done` are 0/1 floats; done = terminated or truncated.
  Returns: (advantages [T, B], value targets [T, B] = advantages + values).
  """
  chex.assert_rank(rewards, 2)
  chex.assert_equal_shape([rewards, values, next_values, terminated, done])
  deltas = rewards + discount * (1.0 - terminated) * next_values - values

  def backward(carry, x):
    delta, d = x
    advantage = delta + discount * gae_lambda * (1.0 - d) * carry
    return advantage, advantage

  _, advantages = jax.lax.scan(backward, jnp.zeros_like(deltas[0]), (deltas, done), reverse=True)
  return advantages, advantages + values


def explained_variance(
  values: jax.Array, targets: jax.Array, weight: jax.Array | None = None
) -> jax.Array:
  """1 - Var[target - v] / Var[target] over the samples ([...] each; `weight` 0/1 masks some).

  1 is a perfect critic, 0 one no better than a constant, below 0 worse. The TPO phase's search
  ranks children by r + gamma v(s'), so this says whether v can guide it (paper, Figure 3).
  """
  w = jnp.ones_like(targets) if weight is None else weight
  n = jnp.maximum(jnp.sum(w), 1.0)
  var = lambda x: jnp.sum(w * jnp.square(x - jnp.sum(w * x) / n)) / n
  var_target = var(targets)
  return jnp.where(
    var_target > 0, 1.0 - var(targets - values) / jnp.maximum(var_target, 1e-12), 0.0
  )


def clipped_value_error(
  values: jax.Array, old_values: jax.Array, targets: jax.Array, clip_eps: float
) -> jax.Array:
  """L^VF per sample, Eq. (5)-(6): max((V^CLIP - V^targ)^2, (V - V^targ)^2). [M] -> [M].

  V^CLIP = V_old + clip(V - V_old, -ε, ε).
  """
  chex.assert_equal_shape([values, old_values, targets])
  clipped = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
  return jnp.maximum(jnp.square(clipped - targets), jnp.square(values - targets))


def clipped_surrogate(
  ratio: jax.Array,
  advantage: jax.Array,
  clip_eps: float,
  normalize: bool,
  weight: jax.Array | None = None,
) -> jax.Array:
  """L^CLIP of Eq. (7): E[max(-τ A, -clip(τ, 1-ε, 1+ε) A)] over [M] samples, the advantages
  standardised over them if `normalize`; with `weight` (0/1, [M]) over the weighted ones only."""
  adv = advantage
  n = None if weight is None else jnp.maximum(jnp.sum(weight), 1.0)
  if normalize:
    if weight is None:
      adv_mean, adv_std = jnp.mean(adv), jnp.std(adv)
    else:
      adv_mean = jnp.sum(weight * adv) / n
      adv_std = jnp.sqrt(jnp.sum(weight * jnp.square(adv - adv_mean)) / n)
    adv = (adv - adv_mean) / (adv_std + 1e-8)
  clipped_ratio = jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps)
  per_sample = jnp.maximum(-ratio * adv, -clipped_ratio * adv)  # [M]
  return jnp.mean(per_sample) if weight is None else jnp.sum(weight * per_sample) / n


@struct.dataclass
class PPOBatch:
  obs: jax.Array  # [M, O] normalised observations, as the policy saw them
  action: jax.Array  # [M, A] sampled (unclipped) actions
  log_prob: jax.Array  # [M] log π_old(a|s)
  value: jax.Array  # [M] v_old(s)
  advantage: jax.Array  # [M]
  target: jax.Array  # [M] value targets


def ppo_loss(
  params: networks_lib.Params,
  networks: networks_lib.Networks,
  batch: PPOBatch,
  clip_eps: float,
  value_coef: float,
  normalize_advantages: bool = True,
) -> tuple[jax.Array, dict]:
  """Eq. (7): L^CLIP + c1 L^VF. L^CLIP = E[max(-τ A, -clip(τ, 1-ε, 1+ε) A)], τ = π/π_old."""
  m = batch.obs.shape[0]
  chex.assert_shape(batch.action, (m, None))
  chex.assert_shape([batch.log_prob, batch.value, batch.advantage, batch.target], (m,))
  mean, std = networks.policy(params, batch.obs)
  log_prob = networks_lib.gaussian_log_prob(mean, std, batch.action)
  ratio = jnp.exp(log_prob - batch.log_prob)
  surrogate = clipped_surrogate(ratio, batch.advantage, clip_eps, normalize_advantages)
  values = networks.value(params, batch.obs)
  value_loss = jnp.mean(clipped_value_error(values, batch.value, batch.target, clip_eps))
  loss = surrogate + value_coef * value_loss
  metrics = {
    "ppo/policy_loss": surrogate,
    "ppo/value_loss": value_loss,
    "ppo/approx_kl": jnp.mean((ratio - 1.0) - jnp.log(ratio)),
    "ppo/clip_fraction": jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32)),
    "ppo/policy_std": jnp.mean(std),
  }
  return loss, metrics


@struct.dataclass
class TPOBatch:
  obs: jax.Array  # [M, O] normalised observations
  mu: jax.Array  # [M, A] μ_TS, the visit-weighted mean of the root's children (Eq. 3)
  sigma: jax.Array  # [M, A] σ_TS, their visit-weighted standard deviation
  value: jax.Array  # [M] v_old(s)
  target: jax.Array  # [M] value targets (GAE on the search's trajectories)
  weight: jax.Array  # [M] 1 for real samples, 0 for empty replay slots
  action: jax.Array  # [M, A] the played child (unclipped), for the optional PPO term
  log_prob: jax.Array  # [M] log π_old(played child | s) under the policy that searched
  advantage: jax.Array  # [M] GAE (at tpo_ppo_gae_lambda) on the search's trajectories
  ppo_weight: jax.Array  # [M] 1 for samples of the current rollout (the PPO term's), else 0


def tpo_policy_loss(
  mean: jax.Array,
  std: jax.Array,
  mu_ts: jax.Array,
  sigma_ts: jax.Array,
  sigma_coef: float,
  log_sigma: bool,
) -> jax.Array:
  """L^PF per sample, Eq. (8): Σ_a (μ_TS - μ_θ)^2 + c2 (σ_TS - σ_θ)^2.  [M, A] -> [M].

  With `log_sigma` the second term compares log σ instead (scale-free, and it cannot push σ_θ
  through zero); see docs/fidelity.md for the default.
  """
  chex.assert_equal_shape([mean, std, mu_ts, sigma_ts])
  mean_term = jnp.sum(jnp.square(mu_ts - mean), axis=-1)
  if log_sigma:
    sigma_term = jnp.sum(jnp.square(jnp.log(sigma_ts) - jnp.log(std)), axis=-1)
  else:
    sigma_term = jnp.sum(jnp.square(sigma_ts - std), axis=-1)
  return mean_term + sigma_coef * sigma_term


def tpo_loss(
  params: networks_lib.Params,
  networks: networks_lib.Networks,
  batch: TPOBatch,
  clip_eps: float,
  value_coef: float,
  sigma_coef: float,
  log_sigma: bool,
  min_sigma: float = 1e-3,
  ppo_coef: float = 0.0,
  normalize_advantages: bool = True,
) -> tuple[jax.Array, dict]:
  """Eq. (9): L^PF + c3 L^VF, weighted over the valid samples of the replay buffer.

  With `ppo_coef` > 0 (off in the paper) PPO's clipped surrogate on the played children is added,
  L^PF + ppo_coef L^CLIP + c3 L^VF: the policy's mean keeps learning from the real returns (GAE)
  of the search's play, not only from the critic's ranking inside the tree. The played child was
  drawn from π_old and then picked by the search, so τ = π/π_old treats the pick as a sample; the
  clip bounds the step as in phase 1 (docs/fidelity.md).
  """
  m = batch.obs.shape[0]
  chex.assert_shape([batch.mu, batch.sigma], (m, None))
  chex.assert_shape([batch.value, batch.target, batch.weight], (m,))
  mean, std = networks.policy(params, batch.obs)
  sigma_ts = jnp.maximum(batch.sigma, min_sigma)
  per_sample = tpo_policy_loss(mean, std, batch.mu, sigma_ts, sigma_coef, log_sigma)
  weight = batch.weight
  denom = jnp.maximum(jnp.sum(weight), 1.0)
  policy_loss = jnp.sum(weight * per_sample) / denom
  values = networks.value(params, batch.obs)
  per_value = clipped_value_error(values, batch.value, batch.target, clip_eps)
  value_loss = jnp.sum(weight * per_value) / denom
  loss = policy_loss + value_coef * value_loss
  metrics = {}
  if ppo_coef > 0:
    # σ is left to Eq. (8)'s σ target: trained through σ too, this term shrank it and
    # collapsed pendulum's policy (docs/fidelity.md, "child by child", item 5).
    log_prob = networks_lib.gaussian_log_prob(mean, jax.lax.stop_gradient(std), batch.action)
    ratio = jnp.exp(log_prob - batch.log_prob)
    surrogate = clipped_surrogate(
      ratio, batch.advantage, clip_eps, normalize_advantages, batch.ppo_weight
    )
    loss = loss + ppo_coef * surrogate
    metrics["tpo/ppo_surrogate"] = surrogate
  metrics = {
    **metrics,
    "tpo/policy_loss": policy_loss,
    "tpo/value_loss": value_loss,
    "tpo/mean_error": jnp.sum(weight * jnp.mean(jnp.abs(batch.mu - mean), -1)) / denom,
    "tpo/policy_std": jnp.sum(weight * jnp.mean(std, -1)) / denom,
    "tpo/sigma_ts": jnp.sum(weight * jnp.mean(sigma_ts, -1)) / denom,
  }
  return loss, metrics
