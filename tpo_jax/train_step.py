"""The pure core of training: one iteration of Algorithm 1 as one jitted function.

    init_fn, train_step = make_train_step(config, env)
    state = init_fn(key)
    state, metrics = train_step(state, use_search)   # use_search: unbatched bool scalar

An iteration is a rollout of T = num_envs x unroll_length transitions (`rollout.py`), advantage
and value targets (GAE), and num_epochs x (T / minibatch) Adam steps, all inside the jit:

- PPO iteration (phase 1): the policy samples the actions; loss Eq. (7).
- TPO iteration (phase 2): the tree search (`search.py`) plays every step; its μ_TS and σ_TS are
  pushed into a replay buffer of the current plus the last M iterations; loss Eq. (9).

Both branches live in one `lax.cond` on `use_search`. The host passes `use_search` unbatched, so
when seeds are vmapped (`jax.vmap(train_step, in_axes=(0, None))`) the cond stays a real branch
and a PPO iteration never pays for the search. `phases` restricts the program to one branch (a
pure-PPO run then never compiles the search).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from tpo_jax import config as config_lib
from tpo_jax import envs as envs_lib
from tpo_jax import losses, normalizer
from tpo_jax import networks as networks_lib
from tpo_jax import rollout as rollout_lib
from tpo_jax import search as search_lib


@struct.dataclass
class Replay:
  """The TPO replay buffer: the last R = M+1 search rollouts, oldest overwritten first.

  Observations and rewards are stored raw and normalised with the statistics of the iteration
  that trains on them, so a stored rollout is seen in the same units as the current one.
  """

  obs: jax.Array  # [R, T, B, O] raw observation the search started from
  mu: jax.Array  # [R, T, B, A]
  sigma: jax.Array  # [R, T, B, A]
  reward: jax.Array  # [R, T, B] raw reward
  terminated: jax.Array  # [R, T, B]
  done: jax.Array  # [R, T, B]
  next_obs: jax.Array  # [R, T, B, O] raw observation reached by each step (for bootstrap)
  valid: jax.Array  # [R] 1 once the slot holds a rollout
  cursor: jax.Array  # [] int32 slot the next rollout goes to

  @classmethod
  def init(cls, size: int, unroll: int, num_envs: int, obs_size: int, action_size: int):
    zeros = lambda *shape: jnp.zeros((size, unroll, num_envs) + shape, jnp.float32)
    return cls(
      obs=zeros(obs_size),
      mu=zeros(action_size),
      sigma=zeros(action_size),
      reward=zeros(),
      terminated=zeros(),
      done=zeros(),
      next_obs=zeros(obs_size),
      valid=jnp.zeros((size,), jnp.float32),
      cursor=jnp.zeros((), jnp.int32),
    )

  def resized(self, size: int) -> Replay:
    """The same buffer with room for `size` rollouts: the newest min(R, size) slots kept, oldest
    first, so a checkpoint saved with another M (a PPO one holds no rollout) can go on."""
    old = self.valid.shape[0]
    n = min(old, size)
    order = (self.cursor - n + jnp.arange(n)) % old  # chronological, newest last
    take = lambda x: jnp.zeros((size,) + x.shape[1:], x.dtype).at[:n].set(x[order])
    slots = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "cursor"}
    return Replay(**jax.tree.map(take, slots), cursor=jnp.asarray(n % size, jnp.int32))

  def push(self, tr: rollout_lib.Transition) -> Replay:
    """Writes a search rollout ([T, B] leaves) over the oldest slot."""
    slot = self.cursor
    put = lambda buf, x: buf.at[slot].set(x)
    return self.replace(
      obs=put(self.obs, tr.raw_obs),
      mu=put(self.mu, tr.extras["mu"]),
      sigma=put(self.sigma, tr.extras["sigma"]),
      reward=put(self.reward, tr.reward),
      terminated=put(self.terminated, tr.terminated),
      done=put(self.done, tr.done),
      next_obs=put(self.next_obs, tr.raw_next_obs),
      valid=self.valid.at[slot].set(1.0),
      cursor=(slot + 1) % self.valid.shape[0],
    )


@struct.dataclass
class TrainState:
  params: networks_lib.Params
  opt_state: Any
  obs_stats: normalizer.RunningStats
  reward_stats: normalizer.RewardStats
  env_state: envs_lib.EnvState  # [B]
  episodes: rollout_lib.EpisodeStats
  replay: Replay
  key: jax.Array
  iteration: jax.Array  # [] int32 iterations done
  env_steps: jax.Array  # [] int32 env steps taken (real steps; the search's are not counted)
  # The parameters' moving average (`policy_average` > 0; None otherwise, so a checkpoint saved
  # without it keeps its structure): evaluated beside `params`, never trained or read by training.
  average: networks_lib.Params | None = None


def update_average(decay: float, average: networks_lib.Params, params: networks_lib.Params):
  """One iteration's step of the moving average: decay * average + (1 - decay) * params."""
  return jax.tree.map(lambda a, p: decay * a + (1.0 - decay) * p, average, params)


def make_optimizer(
  config: config_lib.Config, learning_rate: float | None = None
) -> optax.GradientTransformation:
  """Global-norm clipping then Adam. Both phases share one optimizer state (its structure does
  not depend on the learning rate), so the TPO phase may use its own `tpo_learning_rate`."""
  return optax.chain(
    optax.clip_by_global_norm(config.max_grad_norm),
    optax.adam(config.learning_rate if learning_rate is None else learning_rate),
  )


def make_networks(config: config_lib.Config, env: envs_lib.Env) -> networks_lib.Networks:
  return networks_lib.make_networks(
    env.observation_size, env.action_size, config.hidden_sizes, config.init_std
  )


def _global_norm(tree) -> jax.Array:
  return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _sgd(
  loss_fn, optimizer, params, opt_state, data, key, num_epochs, minibatch_size, step_scale=None
):
  """num_epochs passes over `data` in shuffled minibatches of minibatch_size samples; each of
  the optimizer's updates times `step_scale` ([]) where given (a learning-rate schedule that
  leaves the optimizer's state as it is).

  `data` keeps the env axis: leaves [N, B, ...], N samples of each of B envs. Minibatches are
  dealt per env, so that with the env batch split over devices (parallel.py) no sample ever
  leaves its device: each epoch shuffles every env's N samples on its own, the B envs fall into
  B / C fixed groups of C = gcd(B, minibatch_size) envs (env e in group e mod (B / C)), and a
  minibatch is the next K = minibatch_size / C samples of every env of one group (K divides N
  because minibatch_size divides N·B); the minibatches of an epoch run in random order. With
  minibatch_size a multiple of B (every preset), a minibatch holds K samples of every env.
  Each device then computes the gradient of its envs' share of a minibatch and XLA all-reduces
  the gradients, one all-reduce per Adam step, instead of gathering the batch; D devices split a
  minibatch evenly when D divides C. The result does not depend on the device count (the same
  samples in the same minibatches), up to float summation order.
  """
  num_samples, num_envs = jax.tree.leaves(data)[0].shape[:2]
  envs_per_minibatch = math.gcd(num_envs, minibatch_size)  # C
  per_env = minibatch_size // envs_per_minibatch  # K
  groups = num_envs // envs_per_minibatch
  if num_samples % per_env:
    raise ValueError(
      f"_sgd: minibatch_size {minibatch_size} must divide the {num_samples} x {num_envs} samples"
    )
  num_minibatches = groups * (num_samples // per_env)

  def one_minibatch(carry, minibatch):
    params, opt_state = carry
    grads, metrics = jax.grad(loss_fn, has_aux=True)(params, minibatch)
    metrics["sgd/grad_norm"] = _global_norm(grads)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    if step_scale is not None:
      updates = jax.tree.map(lambda u: step_scale * u, updates)
    return (optax.apply_updates(params, updates), opt_state), metrics

  def deal(x, order):
    """[N, B, ...] -> [num_minibatches, minibatch_size, ...], every env's samples in `order`."""
    x = jax.vmap(lambda column, o: column[o], in_axes=1, out_axes=1)(x, order)
    # [N/K, K, C, groups, ...] -> [groups, N/K, C, K, ...]: the env axis stays the major part
    # of a minibatch's rows, so each device's rows stay one contiguous block on that device.
    x = x.reshape((num_samples // per_env, per_env, envs_per_minibatch, groups) + x.shape[2:])
    x = jnp.moveaxis(x, (3, 0, 2, 1), (0, 1, 2, 3))
    return x.reshape((num_minibatches, minibatch_size) + x.shape[4:])

  def one_epoch(carry, key_epoch):
    key_samples, key_order = jax.random.split(key_epoch)
    order = jax.random.permutation(  # [N, B]: each env's samples in its own random order
      key_samples,
      jnp.broadcast_to(jnp.arange(num_samples)[:, None], (num_samples, num_envs)),
      axis=0,
      independent=True,
    )
    minibatches = jax.tree.map(lambda x: deal(x, order), data)
    if groups > 1:  # interleave the groups (with one group the order is random already)
      sequence = jax.random.permutation(key_order, num_minibatches)
      minibatches = jax.tree.map(lambda x: x[sequence], minibatches)
    return jax.lax.scan(one_minibatch, carry, minibatches)

  (params, opt_state), metrics = jax.lax.scan(
    one_epoch, (params, opt_state), jax.random.split(key, num_epochs)
  )
  return params, opt_state, jax.tree.map(jnp.mean, metrics)


def _scaled_rewards(config, reward_stats: normalizer.RewardStats, rewards: jax.Array):
  if not config.normalize_rewards:
    return rewards
  return normalizer.scale_rewards(reward_stats, rewards, config.reward_clip)


def _update_reward_stats(config, state: TrainState, tr: rollout_lib.Transition):
  if not config.normalize_rewards:
    return state.reward_stats
  return normalizer.update_rewards(state.reward_stats, tr.reward, tr.done, config.discount)


def _finish(
  state: TrainState,
  key,
  params,
  opt_state,
  env_state,
  episodes,
  tr: rollout_lib.Transition,
  reward_stats,
  replay,
  metrics,
):
  """The next TrainState after an iteration of either phase, and its metrics."""
  # The normaliser learns from this rollout's raw observations after the update, so every
  # sample of an iteration is seen through the same statistics.
  obs_stats = normalizer.update(state.obs_stats, tr.raw_obs)
  metrics = {
    **metrics,
    **rollout_lib.episode_metrics(episodes),
    "sgd/params_norm": _global_norm(params),
    "train/reward_scale": normalizer.reward_scale(reward_stats),
  }
  new = state.replace(
    params=params,
    opt_state=opt_state,
    obs_stats=obs_stats,
    reward_stats=reward_stats,
    env_state=env_state,
    episodes=episodes,
    replay=replay,
    key=key,
    iteration=state.iteration + 1,
    env_steps=state.env_steps + tr.reward.size,
  )
  return new, metrics


def _merge_replay_and_time(data):
  """[R, T, B, ...] -> [R*T, B, ...]: `_sgd` keeps the env axis (it is the sharded one)."""
  return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), data)


def ppo_loss_fn(config, networks):
  """loss(params, batch: PPOBatch) -> (loss, metrics): Eq. (7) with the config's coefficients."""
  loss = functools.partial(
    losses.ppo_loss,
    networks=networks,
    clip_eps=config.clip_eps,
    value_coef=config.value_coef,
    normalize_advantages=config.normalize_advantages,
  )
  return lambda params, batch: loss(params, batch=batch)


def tpo_loss_fn(config, networks):
  """loss(params, batch: TPOBatch) -> (loss, metrics): Eq. (9) with the config's coefficients."""
  loss = functools.partial(
    losses.tpo_loss,
    networks=networks,
    clip_eps=config.clip_eps,
    value_coef=config.value_coef,
    sigma_coef=config.sigma_coef,
    log_sigma=config.log_sigma_loss,
    ppo_coef=config.tpo_ppo_coef,
    normalize_advantages=config.normalize_advantages,
  )
  return lambda params, batch: loss(params, batch=batch)


def step_scale(config, iteration: jax.Array) -> jax.Array | None:
  """The learning rate's factor at 0-based `iteration` ([] int): 1 - iteration / N with
  `anneal_learning_rate` (1 at the first iteration, 1/N at the last), else None (constant)."""
  if not config.anneal_learning_rate:
    return None
  return 1.0 - iteration.astype(jnp.float32) / config.num_iterations


def sgd(config, loss_fn, optimizer, params, opt_state, data, key, iteration, num_epochs=None):
  """`_sgd` with the config's epochs (or `num_epochs`), minibatch size and learning-rate
  schedule at `iteration` (0-based, []): (params, opt_state, metrics)."""
  return _sgd(
    loss_fn,
    optimizer,
    params,
    opt_state,
    data,
    key,
    num_epochs or config.num_epochs,
    config.minibatch_size,
    step_scale(config, iteration),
  )


def sampling_actor(networks, params) -> rollout_lib.ActFn:
  """Phase 1's actor: a ~ N(mu_theta(s), sigma_theta(s)), with its log-probability."""

  def act(key_act, obs, env_state):
    mean, std = networks.policy(params, obs)
    action = networks_lib.sample_action(key_act, mean, std)
    return action, {"log_prob": networks_lib.gaussian_log_prob(mean, std, action)}

  return act


def mean_played(config, num_envs: int) -> jax.Array:
  """[B] bool: the envs that play the policy's mean in the TPO phase (`mean_play_fraction`), the
  first floor(fraction * B) of the batch the rollout sees (per seed and device)."""
  return jnp.arange(num_envs) < int(config.mean_play_fraction * num_envs)


def search_actor(config, networks, search_fn, state: TrainState) -> rollout_lib.ActFn:
  """Phase 2's actor: the tree search from each env's state, at the running reward scale; the
  extras carry Eq. (8)'s targets mu_TS and sigma_TS. The envs of `mean_played` play the policy's
  mean action instead of the search's pick; their targets are the search's as everywhere."""
  params, obs_stats = state.params, state.obs_stats
  scale = normalizer.reward_scale(state.reward_stats) if config.normalize_rewards else 1.0

  def act(key_act, obs, env_state):
    out = search_fn(params, obs_stats, env_state, key_act, scale)
    if config.mean_play_fraction > 0 or config.tpo_ppo_coef > 0:
      mean, std = networks.policy(params, obs)
    if config.mean_play_fraction > 0:
      by_mean = mean_played(config, obs.shape[0])[:, None]
      out = out.replace(action=jnp.where(by_mean, mean, out.action))
    chosen = jnp.take_along_axis(out.visits, out.action_index[:, None], axis=1)[:, 0]
    extras = {
      "mu": out.mean,
      "sigma": out.std,
      "root_value": out.root_value,
      "chosen_visits": chosen.astype(jnp.float32),
    }
    if config.tpo_ppo_coef > 0:  # the PPO term's behaviour log-probability
      extras["log_prob"] = networks_lib.gaussian_log_prob(mean, std, out.action)
    return out.action, extras

  return act


def ppo_iteration(config, env, networks, optimizer, state: TrainState):
  """Phase 1: the policy samples a rollout; Eq. (7) on it. Returns (state, metrics)."""
  key, key_rollout, key_sgd = jax.random.split(state.key, 3)
  params = state.params
  env_state, episodes, tr, metrics = rollout_lib.rollout(
    env,
    sampling_actor(networks, params),
    functools.partial(networks.value, params),
    state.obs_stats,
    state.env_state,
    state.episodes,
    key_rollout,
    config.unroll_length,
  )
  reward_stats = _update_reward_stats(config, state, tr)
  rewards = _scaled_rewards(config, reward_stats, tr.reward)
  advantages, targets = losses.gae(
    rewards, tr.value, tr.next_value, tr.terminated, tr.done, config.discount, config.gae_lambda
  )
  data = losses.PPOBatch(
    obs=tr.obs,
    action=tr.action,
    log_prob=tr.extras["log_prob"],
    value=tr.value,
    advantage=advantages,
    target=targets,
  )
  params, opt_state, sgd_metrics = sgd(
    config,
    ppo_loss_fn(config, networks),
    optimizer,
    params,
    state.opt_state,
    data,
    key_sgd,
    state.iteration,
  )
  critic = {"value/explained_variance": losses.explained_variance(tr.value, targets)}
  return _finish(
    state,
    key,
    params,
    opt_state,
    env_state,
    episodes,
    tr,
    reward_stats,
    state.replay,
    {**metrics, **sgd_metrics, **critic},
  )


def tpo_data(
  config,
  networks,
  params,
  obs_stats,
  reward_stats,
  replay: Replay,
  tr: rollout_lib.Transition | None = None,
) -> losses.TPOBatch:
  """The TPO phase's training set ([R, T, B] leaves): every stored rollout, normalised with the
  current statistics, value targets from GAE with the current value network (Eq. 5-6).

  `tr` is the rollout just pushed (slot cursor - 1): the optional PPO term (`tpo_ppo_coef`)
  sees only it, the one whose played children the current policy drew, so a past slot's
  action and log-probability are zeros with `ppo_weight` 0 (and the replay, hence every saved
  checkpoint, keeps its layout). Without `tr` the PPO term has no samples."""
  obs = normalizer.normalize(obs_stats, replay.obs)
  values = networks.value(params, obs)
  next_values = networks.value(params, normalizer.normalize(obs_stats, replay.next_obs))
  rewards = _scaled_rewards(config, reward_stats, replay.reward)
  advantages, targets = jax.vmap(
    lambda r, v, nv, t, d: losses.gae(r, v, nv, t, d, config.discount, config.gae_lambda)
  )(rewards, values, next_values, replay.terminated, replay.done)
  if config.tpo_ppo_coef > 0 and config.tpo_ppo_gae_lambda != config.gae_lambda:
    # The search picked the played child for the critic's r + γ v(s'); GAE's first term is that
    # same estimate, so at λ < 1 its errors would be selected for (docs/fidelity.md).
    advantages, _ = jax.vmap(
      lambda r, v, nv, t, d: losses.gae(r, v, nv, t, d, config.discount, config.tpo_ppo_gae_lambda)
    )(rewards, values, next_values, replay.terminated, replay.done)
  weight = jnp.broadcast_to(replay.valid[:, None, None], replay.reward.shape)
  slot = (replay.cursor - 1) % replay.valid.shape[0]
  current = lambda x: jnp.zeros(replay.reward.shape + x.shape[2:], x.dtype).at[slot].set(x)
  return losses.TPOBatch(
    obs=obs,
    mu=replay.mu,
    sigma=replay.sigma,
    value=values,
    target=targets,
    weight=weight,
    action=jnp.zeros_like(replay.mu) if tr is None else current(tr.action),
    log_prob=jnp.zeros_like(replay.reward) if tr is None else current(tr.extras["log_prob"]),
    advantage=advantages,
    ppo_weight=jnp.zeros_like(replay.reward) if tr is None else current(jnp.ones_like(tr.reward)),
  )


def tpo_iteration(config, env, networks, optimizer, search_fn, state: TrainState):
  """Phase 2: the tree search plays a rollout; Eq. (9) on the replay. Returns (state, metrics)."""
  key, key_rollout, key_sgd = jax.random.split(state.key, 3)
  params, obs_stats = state.params, state.obs_stats
  env_state, episodes, tr, metrics = rollout_lib.rollout(
    env,
    search_actor(config, networks, search_fn, state),
    functools.partial(networks.value, params),
    obs_stats,
    state.env_state,
    state.episodes,
    key_rollout,
    config.unroll_length,
    ~mean_played(config, state.env_state.obs.shape[0]),  # train/return: the search's play only
  )
  replay = state.replay.push(tr)
  reward_stats = _update_reward_stats(config, state, tr)
  current = tr if config.tpo_ppo_coef > 0 else None  # only the PPO term reads it
  data = tpo_data(config, networks, params, obs_stats, reward_stats, replay, current)
  params, opt_state, sgd_metrics = sgd(
    config,
    tpo_loss_fn(config, networks),
    optimizer,
    params,
    state.opt_state,
    _merge_replay_and_time(data),
    key_sgd,
    state.iteration,
    config.tpo_num_epochs,
  )
  search_metrics = {
    "search/root_value": jnp.mean(tr.extras["root_value"]),
    "search/chosen_visits": jnp.mean(tr.extras["chosen_visits"]),
    "search/sigma_ts": jnp.mean(tr.extras["sigma"]),
    "value/explained_variance": losses.explained_variance(data.value, data.target, data.weight),
  }
  return _finish(
    state,
    key,
    params,
    opt_state,
    env_state,
    episodes,
    tr,
    reward_stats,
    replay,
    {**metrics, **sgd_metrics, **search_metrics},
  )


def make_train_step(
  config: config_lib.Config, env: envs_lib.Env, phases: Sequence[str] = ("ppo", "tpo")
):
  """Returns (init_fn(key) -> TrainState, train_step(state, use_search) -> (state, metrics))."""
  networks = make_networks(config, env)
  optimizer = make_optimizer(config)
  num_envs = config.num_envs

  def init_fn(key: jax.Array) -> TrainState:
    key_params, key_env, key_state = jax.random.split(key, 3)
    params = networks.init(key_params)
    env_state = jax.vmap(env.reset)(jax.random.split(key_env, num_envs))
    obs_stats = normalizer.update(normalizer.init(env.observation_size), env_state.obs)
    replay = Replay.init(
      config.replay_iterations + 1,
      config.unroll_length,
      num_envs,
      env.observation_size,
      env.action_size,
    )
    return TrainState(
      params=params,
      opt_state=optimizer.init(params),
      obs_stats=obs_stats,
      reward_stats=normalizer.init_rewards(num_envs),
      env_state=env_state,
      episodes=rollout_lib.init_episode_stats(num_envs),
      replay=replay,
      key=key_state,
      iteration=jnp.zeros((), jnp.int32),
      env_steps=jnp.zeros((), jnp.int32),
      average=params if config.policy_average > 0 else None,
    )

  if set(phases) - {"ppo", "tpo"} or not phases:
    raise ValueError(f"phases must be a non-empty subset of ['ppo', 'tpo'], got {phases}")
  branches = {"ppo": functools.partial(ppo_iteration, config, env, networks, optimizer)}
  if "tpo" in phases:
    search_fn = search_lib.make_search_fn(env, networks, config.search)
    tpo_optimizer = make_optimizer(config, config.tpo_learning_rate)
    branches["tpo"] = functools.partial(
      tpo_iteration, config, env, networks, tpo_optimizer, search_fn
    )

  def _with_all_keys(fn, keys):
    def wrapped(state):
      new, metrics = fn(state)
      full = {k: metrics.get(k, jnp.zeros((), jnp.float32)).astype(jnp.float32) for k in keys}
      return new, full

    return wrapped

  def train_step(state: TrainState, use_search: jax.Array):
    """One iteration; `use_search` (unbatched) picks the TPO branch."""
    if len(phases) == 1:
      new, metrics = branches[phases[0]](state)
      metrics = {k: jnp.asarray(v, jnp.float32) for k, v in metrics.items()}
    else:
      # Both branches must return the same metric keys: the union, zero where absent.
      shapes = [jax.eval_shape(branches[p], state)[1] for p in phases]
      keys = sorted(set().union(*shapes))
      new, metrics = jax.lax.cond(
        use_search,
        _with_all_keys(branches["tpo"], keys),
        _with_all_keys(branches["ppo"], keys),
        state,
      )
    metrics["train/phase_tpo"] = jnp.asarray(use_search, jnp.float32)
    if config.policy_average > 0:  # after the update, outside both branches: training's inputs
      new = new.replace(average=update_average(config.policy_average, new.average, new.params))
    return new, metrics

  return init_fn, train_step
