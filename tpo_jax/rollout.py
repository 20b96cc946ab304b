"""Acting in a batch of envs: a `lax.scan` over time of one batched step, with auto-reset.

The actor is pluggable (`act_fn`): the policy sampler for PPO, the tree search for TPO. Both
return the action to play plus per-step extras (log-probabilities, or μ_TS / σ_TS), so the two
phases share this one rollout.

Auto-reset: at the start of each rollout a fresh batch of reset states is drawn; an env whose
episode ends mid-rollout continues from its entry of that pool. Resetting every step instead
would run MJX's `reset` (a full forward pass) B times per step for nothing.

Non-finite physics (MJX humanoid can blow up): an env whose observation stops being finite is
treated as terminated with zero reward and reset from the pool; `rollout/nonfinite_resets`
counts them. The rest of the batch goes on.

Letters: T time, B envs, O observation size, A action size.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import struct

from tpo_jax import envs as envs_lib
from tpo_jax import normalizer

RECENT_EPISODES = 100  # the paper reports the average return of the last 100 episodes


@struct.dataclass
class Transition:
  obs: jax.Array  # [T, B, O] normalised observation the actor saw
  raw_obs: jax.Array  # [T, B, O] the same, unnormalised (feeds the running statistics)
  action: jax.Array  # [T, B, A] action played (before the env's clipping)
  reward: jax.Array  # [T, B]
  terminated: jax.Array  # [T, B] 1 if the step ended the episode by failure
  done: jax.Array  # [T, B] 1 if the step ended the episode (failure or time limit)
  next_obs: jax.Array  # [T, B, O] normalised observation reached, before auto-reset
  raw_next_obs: jax.Array  # [T, B, O] the same, unnormalised
  value: jax.Array  # [T, B] v(s_t)
  next_value: jax.Array  # [T, B] v(s_{t+1}) of the state reached, before auto-reset
  extras: dict  # actor-specific, each [T, B, ...]


@struct.dataclass
class EpisodeStats:
  running_return: jax.Array  # [B] return of the episode in progress
  running_length: jax.Array  # [B] int32
  recent_returns: jax.Array  # [RECENT_EPISODES] ring buffer of finished-episode returns
  recent_lengths: jax.Array  # [RECENT_EPISODES]
  num_finished: jax.Array  # [] int32 total finished episodes


def init_episode_stats(num_envs: int) -> EpisodeStats:
  return EpisodeStats(
    running_return=jnp.zeros((num_envs,), jnp.float32),
    running_length=jnp.zeros((num_envs,), jnp.int32),
    recent_returns=jnp.zeros((RECENT_EPISODES,), jnp.float32),
    recent_lengths=jnp.zeros((RECENT_EPISODES,), jnp.float32),
    num_finished=jnp.zeros((), jnp.int32),
  )


def _record_episodes(stats: EpisodeStats, reward, done, scored=None) -> EpisodeStats:
  """Adds one step's rewards; pushes finished episodes into the ring buffer (of the envs whose
  `scored` [B] is true, when given: the others' episodes end unrecorded)."""
  ret = stats.running_return + reward
  length = stats.running_length + 1
  finished = done > 0
  recorded = finished if scored is None else finished & scored
  # Slot of each finished episode in the ring; others get an out-of-range index and are dropped.
  order = jnp.cumsum(recorded.astype(jnp.int32)) - 1
  slot = jnp.where(recorded, (stats.num_finished + order) % RECENT_EPISODES, RECENT_EPISODES)
  return EpisodeStats(
    running_return=jnp.where(finished, 0.0, ret),
    running_length=jnp.where(finished, 0, length),
    recent_returns=stats.recent_returns.at[slot].set(ret, mode="drop"),
    recent_lengths=stats.recent_lengths.at[slot].set(length.astype(jnp.float32), mode="drop"),
    num_finished=stats.num_finished + jnp.sum(recorded.astype(jnp.int32)),
  )


def episode_metrics(stats: EpisodeStats) -> dict:
  """`train/return`: mean return of the last (up to) 100 finished episodes; NaN before any."""
  count = jnp.minimum(stats.num_finished, RECENT_EPISODES)
  mask = jnp.arange(RECENT_EPISODES) < count
  denom = jnp.maximum(count, 1)
  mean_return = jnp.where(count > 0, jnp.sum(stats.recent_returns * mask) / denom, jnp.nan)
  mean_length = jnp.where(count > 0, jnp.sum(stats.recent_lengths * mask) / denom, jnp.nan)
  return {
    "train/return": mean_return,
    "train/episode_length": mean_length,
    "train/episodes": stats.num_finished,
  }


def _where_done(done: jax.Array, reset_tree: Any, tree: Any) -> Any:
  def pick(a, b):
    mask = done.reshape(done.shape + (1,) * (a.ndim - done.ndim)) > 0
    return jnp.where(mask, a, b)

  return jax.tree.map(pick, reset_tree, tree)


ActFn = Callable[[jax.Array, jax.Array, envs_lib.EnvState], tuple[jax.Array, dict]]
ValueFn = Callable[[jax.Array], jax.Array]


def rollout(
  env: envs_lib.Env,
  act_fn: ActFn,
  value_fn: ValueFn,
  obs_stats: normalizer.RunningStats,
  env_state: envs_lib.EnvState,
  episodes: EpisodeStats,
  key: jax.Array,
  unroll_length: int,
  scored: jax.Array | None = None,
) -> tuple[envs_lib.EnvState, EpisodeStats, Transition, dict]:
  """Plays `unroll_length` batched steps.

  Args:
    act_fn: (key, normalised obs [B, O], env_state [B]) -> (action [B, A], extras).
    value_fn: normalised obs [..., O] -> value [...].
    env_state: [B] states to continue from.
    scored: [B] bool, the envs whose finished episodes enter `episodes` (None: all of them).
  Returns: (env_state [B], episodes, transitions [T, B], metrics).
  """
  num_envs = env_state.obs.shape[0]
  key_reset, key_steps = jax.random.split(key)
  reset_pool = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))
  step_fn = jax.vmap(env.step)

  def one_step(carry, key_step):
    state, episodes, nonfinite = carry
    obs = normalizer.normalize(obs_stats, state.obs)
    action, extras = act_fn(key_step, obs, state)
    chex.assert_shape(action, (num_envs, env.action_size))
    stepped = step_fn(state, action)
    ok = jnp.all(jnp.isfinite(stepped.obs), axis=-1) & jnp.isfinite(stepped.reward)
    reward = jnp.where(ok, stepped.reward, 0.0)
    terminated = jnp.where(ok, stepped.terminated, 1.0)
    done = jnp.maximum(terminated, stepped.truncated)
    raw_next_obs = jnp.where(ok[:, None], stepped.obs, state.obs)
    next_obs = normalizer.normalize(obs_stats, raw_next_obs)
    transition = Transition(
      obs=obs,
      raw_obs=state.obs,
      action=action,
      reward=reward,
      terminated=terminated,
      done=done,
      next_obs=next_obs,
      raw_next_obs=raw_next_obs,
      value=value_fn(obs),
      next_value=value_fn(next_obs),
      extras=extras,
    )
    next_state = _where_done(done, reset_pool, stepped)
    episodes = _record_episodes(episodes, reward, done, scored)
    return (next_state, episodes, nonfinite + jnp.sum(~ok)), transition

  (env_state, episodes, nonfinite), transitions = jax.lax.scan(
    one_step,
    (env_state, episodes, jnp.zeros((), jnp.int32)),
    jax.random.split(key_steps, unroll_length),
  )
  chex.assert_shape([transitions.reward, transitions.done], (unroll_length, num_envs))
  return env_state, episodes, transitions, {"rollout/nonfinite_resets": nonfinite}


EpisodeActFn = Callable[[jax.Array, envs_lib.EnvState], jax.Array]  # (key, state [B]) -> [B, A]


def run_episodes(
  env: envs_lib.Env,
  act_fn: EpisodeActFn,
  key: jax.Array,
  num_envs: int,
  frame_fn: Callable[[envs_lib.EnvState], Any] | None = None,
):
  """Plays one episode in each of `num_envs` fresh envs, until all have ended or hit the limit.

  The one evaluation loop: training's evaluations (`evaluate`) and the evaluate CLI both run it.
  Pure and jittable. An env's episode ends at its first `done` (termination or time limit) or at
  its first non-finite observation or reward (MJX can blow up), whose step is counted with zero
  reward. No auto-reset; the loop stops as soon as every episode has ended.

  Args:
    act_fn: (key, env_state [B]) -> action [B, A]; step t's key is `fold_in(split(key)[1], t)`.
    key: reset keys are `split(split(key)[0], num_envs)`.
    frame_fn: also record env 0's states through it (e.g. `render.frame_of`), from its reset on.
  Returns:
    (returns [B], lengths [B], frames): frames are [episode_length + 1, ...] (only the first
    lengths[0] + 1 mean anything), or None without `frame_fn`.
  """
  key_reset, key_steps = jax.random.split(key)
  state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))
  step_fn = jax.vmap(env.step)
  horizon = env.episode_length
  frames = None
  if frame_fn is not None:
    first = frame_fn(jax.tree.map(lambda x: x[0], state))
    frames = jax.tree.map(
      lambda x: jnp.zeros((horizon + 1,) + x.shape, x.dtype).at[0].set(x), first
    )

  def running(carry):
    t, _, _, _, alive, _ = carry
    return (t < horizon) & jnp.any(alive > 0)

  def one_step(carry):
    t, state, total, length, alive, frames = carry
    action = act_fn(jax.random.fold_in(key_steps, t), state)
    chex.assert_shape(action, (num_envs, env.action_size))
    state = step_fn(state, action)
    finite = jnp.all(jnp.isfinite(state.obs), axis=-1) & jnp.isfinite(state.reward)
    total = total + alive * jnp.where(finite, state.reward, 0.0)
    length = length + alive
    alive = alive * (1.0 - state.done) * finite
    if frame_fn is not None:
      now = frame_fn(jax.tree.map(lambda x: x[0], state))
      frames = jax.tree.map(lambda buf, x: buf.at[t + 1].set(x), frames, now)
    return t + 1, state, total, length, alive, frames

  zeros = jnp.zeros((num_envs,), jnp.float32)
  carry = (jnp.zeros((), jnp.int32), state, zeros, zeros, jnp.ones_like(zeros), frames)
  _, _, total, length, _, frames = jax.lax.while_loop(running, one_step, carry)
  return total, length, frames


def evaluate(
  env: envs_lib.Env,
  act_fn: ActFn,
  obs_stats: normalizer.RunningStats,
  key: jax.Array,
  num_envs: int,
) -> dict:
  """Return of one full episode per env (`run_episodes`), as training's metrics.

  `act_fn` is the rollout's (key, normalised obs, state) -> (action, extras); with a deterministic
  one this is the usual "eval return".
  """

  def act(key_step, state):
    return act_fn(key_step, normalizer.normalize(obs_stats, state.obs), state)[0]

  total, length, _ = run_episodes(env, act, key, num_envs)
  return {
    "eval/return": jnp.mean(total),
    "eval/return_std": jnp.std(total),
    "eval/episode_length": jnp.mean(length),
  }
