"""Running observation normalisation (mean/variance over every observation seen so far).

Chan et al.'s parallel update merges a whole batch at once, so it can run inside the jitted train
step. Observations are normalised as clip((o - mean) / std, -10, 10).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

CLIP = 10.0
EPS = 1e-8


@struct.dataclass
class RunningStats:
  count: jax.Array  # [] float32 number of observations merged
  mean: jax.Array  # [O]
  m2: jax.Array  # [O] sum of squared deviations from the mean

  @property
  def std(self) -> jax.Array:
    # Before any data, normalise with unit std rather than dividing by sqrt(EPS).
    var = jnp.where(self.count > 0, self.m2 / jnp.maximum(self.count, 1.0), 1.0)
    return jnp.sqrt(var + EPS)


def init(observation_size: int) -> RunningStats:
  zeros = jnp.zeros((observation_size,), jnp.float32)
  return RunningStats(jnp.zeros((), jnp.float32), zeros, zeros)


def update(stats: RunningStats, obs: jax.Array) -> RunningStats:
  """Merges a batch `obs` [..., O] into `stats`."""
  # Reduced over the leading axes in place, not reshaped to [N, O] first: with the env axis split
  # over devices (parallel.py) that reshape would all-gather the batch; this is an all-reduce.
  axes = tuple(range(obs.ndim - 1))
  n = jnp.asarray(obs.size // obs.shape[-1], jnp.float32)
  batch_mean = jnp.mean(obs, axis=axes)
  batch_m2 = jnp.sum(jnp.square(obs - batch_mean), axis=axes)
  total = stats.count + n
  delta = batch_mean - stats.mean
  mean = stats.mean + delta * n / total
  m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / total
  return RunningStats(total, mean, m2)


def normalize(stats: RunningStats, obs: jax.Array) -> jax.Array:
  return jnp.clip((obs - stats.mean) / stats.std, -CLIP, CLIP)


# ------------------------------------------------------------------------------------------------
# Reward scaling by the running std of the discounted return (baselines' VecNormalize, SB3's
# `norm_reward`, brax's `reward_scaling` made adaptive): rewards are divided by that std and
# clipped, so value targets, advantages and the search's Q are in the same units on every task.


@struct.dataclass
class RewardStats:
  returns: RunningStats  # statistics of the discounted return of every step, as a [1] vector
  running_return: jax.Array  # [B] discounted return of each env's episode so far


def init_rewards(num_envs: int) -> RewardStats:
  return RewardStats(init(1), jnp.zeros((num_envs,), jnp.float32))


def update_rewards(
  stats: RewardStats, rewards: jax.Array, done: jax.Array, discount: float
) -> RewardStats:
  """Merges a rollout's rewards [T, B] (raw; `done` [T, B] 0/1 ends an episode after the step).

  The discounted return R_t = γ R_{t-1} + r_t runs per env across rollouts and restarts at every
  episode boundary; each R_t is one sample of the statistics.
  """

  def one_step(ret, x):
    r, d = x
    ret = discount * ret + r
    return jnp.where(d > 0, 0.0, ret), ret

  running, returns = jax.lax.scan(one_step, stats.running_return, (rewards, done))
  return RewardStats(update(stats.returns, returns[..., None]), running)


def reward_scale(stats: RewardStats) -> jax.Array:
  """1 / std of the discounted return ([]); 1 before any data."""
  return 1.0 / stats.returns.std[0]


def scale_rewards(stats: RewardStats, rewards: jax.Array, clip: float) -> jax.Array:
  return jnp.clip(rewards * reward_scale(stats), -clip, clip)
