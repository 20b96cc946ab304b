"""The inference side: a trained agent rebuilt from one checkpoint, and the actors it plays.

    agent = agent.load_agent("runs/<run>")   # config, networks, params, obs and reward stats
    policy_fn = agent.make_policy(agent)     # obs [..., O] -> the policy mean [..., A]

`mean_actor` is the one deterministic actor (the policy mean on a normalised observation): the
evaluations of training, the evaluate CLI and experiments all play it. `search_actor` plays the
tree search at the reward scale training's search used (`Agent.reward_scale`), so a test-time
search ranks children in the units its value function learned (docs/search.md). Storage is
checkpoint.py's; nothing here writes.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np

from tpo_jax import checkpoint as checkpoint_lib
from tpo_jax import config as config_lib
from tpo_jax import networks as networks_lib
from tpo_jax import normalizer
from tpo_jax import search as search_lib

CheckpointError = checkpoint_lib.CheckpointError
RolloutActFn = Callable[[Any, jax.Array, Any], tuple[jax.Array, dict]]  # rollout.ActFn
ActFn = Callable[[Any, Any], jax.Array]  # (key, env_state [B]) -> action [B, A]


@dataclasses.dataclass(frozen=True)
class Agent:
  """A trained agent rebuilt from one checkpoint."""

  config: config_lib.Config
  networks: networks_lib.Networks
  params: networks_lib.Params
  obs_stats: normalizer.RunningStats
  reward_stats: normalizer.RewardStats  # the running return statistics of training
  meta: dict  # the checkpoint's metadata
  checkpoint: str  # the step's folder
  step: int

  @property
  def reward_scale(self) -> jax.Array | float:
    """The scale training's search multiplied rewards by: 1 / std of the return ([]), or 1
    without `normalize_rewards` (train_step.tpo_iteration)."""
    if not self.config.normalize_rewards:
      return 1.0
    return normalizer.reward_scale(self.reward_stats)


def _load_fields(raw: dict, meta: dict, where: str, averaged: bool = False):
  if averaged and raw.get("average") is None:
    raise CheckpointError(
      f"checkpoint {where} keeps no parameter average (it was trained with policy_average 0)"
    )
  try:
    sizes = int(meta["observation_size"]), int(meta["action_size"])
    saved_params = raw["average" if averaged else "params"]
    params = networks_lib.Params(policy=saved_params["policy"], value=saved_params["value"])
    obs_stats = normalizer.RunningStats(**raw["obs_stats"])
    saved = raw["reward_stats"]
    reward_stats = normalizer.RewardStats(
      normalizer.RunningStats(**saved["returns"]), saved["running_return"]
    )
  except (KeyError, TypeError, ValueError):
    raise CheckpointError(
      f"checkpoint {where} holds no policy (parameters, normalisers or sizes missing)"
    ) from None
  return sizes, params, obs_stats, reward_stats


def load_agent(
  path: str, meta: dict | None = None, seed_index: int = 0, averaged: bool = False
) -> Agent:
  """Rebuilds config, networks, parameters and normalisers from a run, checkpoints or step folder.

  The one checkpoint -> agent loader (`load_policy` and the evaluate CLI). The step is verified
  once (`checkpoint.read_meta`), or not again when `meta` is what that returned for `path`.
  Raises CheckpointError (one line) for anything unusable: missing, incomplete, corrupt, or not
  holding a policy of the sizes its config names. A vmapped-seeds run gives its seed number
  `seed_index` (0: the first, config.seed). `averaged`: the parameters' moving average instead of
  the parameters (a run trained with `policy_average` > 0; CheckpointError for one without).
  """
  return load_agents(path, meta, seed_indices=(seed_index,), averaged=averaged)[0]


def load_agents(
  path: str,
  meta: dict | None = None,
  seed_indices: Sequence[int] | None = None,
  averaged: bool = False,
) -> list[Agent]:
  """`load_agent` for several seeds of a vmapped-seeds run (default: all of them, in order), the
  checkpoint read once."""
  if meta is None:
    directory, step, meta = checkpoint_lib.read_meta(path)
  else:
    directory, step = checkpoint_lib.resolve(path)
  where = os.path.join(directory, str(step))
  raw, meta = checkpoint_lib.restore_raw(where, meta)
  try:
    config = config_lib.from_dict(meta["config"])
  except (KeyError, TypeError):
    raise CheckpointError(f"checkpoint {where} holds no config") from None
  except config_lib.ConfigError as e:
    raise CheckpointError(f"checkpoint {where} has an unusable config: {e}") from None
  sizes, params, obs_stats, reward_stats = _load_fields(raw, meta, where, averaged)
  networks = networks_lib.make_networks(*sizes, config.hidden_sizes, config.init_std)
  shapes = lambda tree: sorted(
    (jax.tree_util.keystr(k), np.shape(x)) for k, x in jax.tree_util.tree_leaves_with_path(tree)
  )
  expected = shapes(jax.eval_shape(networks.init, jax.random.PRNGKey(0)))
  if seed_indices is None:
    seed_indices = range(config.num_seeds)
  agents = []
  for seed_index in seed_indices:
    if not 0 <= seed_index < config.num_seeds:
      raise CheckpointError(
        f"checkpoint {where} holds {config.num_seeds} seed(s); seed_index {seed_index} is not one"
      )
    fields = (params, obs_stats, reward_stats)
    if config.num_seeds > 1:  # a vmapped-seeds run: take one seed
      fields = jax.tree.map(lambda x, i=seed_index: x[i], fields)
    if expected != shapes(fields[0]):
      raise CheckpointError(
        f"checkpoint {where}: its network parameters do not match the sizes of its config"
      )
    agents.append(Agent(config, networks, *fields, meta, where, step))
  return agents


# ------------------------------------------------------------------------------------------------
# Actors.


def mean_actor(networks: networks_lib.Networks, params: networks_lib.Params) -> RolloutActFn:
  """The deterministic actor: act(key, obs [B, O] normalised, state) -> (mean [B, A], {}).

  rollout's actor signature, so `rollout.evaluate(env, mean_actor(...), obs_stats, ...)` is the
  usual "eval return" (training's evaluations, experiments/branch_ablation.py).
  """

  def act(key, obs, state):
    del key, state
    return networks.policy(params, obs)[0], {}

  return act


def make_policy(agent: Agent, deterministic: bool = True):
  """policy_fn(obs [..., O], key=None) -> action [..., A]: brax's make_inference_fn.

  The mean (`mean_actor`; or, not `deterministic`, a sample: it needs a key) of the Gaussian
  policy on the observation normalised with the saved statistics, in the normalised action box.
  """
  mean_fn = mean_actor(agent.networks, agent.params)

  def policy_fn(obs, key=None):
    obs = normalizer.normalize(agent.obs_stats, obs)
    if deterministic:
      return mean_fn(key, obs, None)[0]
    mean, std = agent.networks.policy(agent.params, obs)
    return networks_lib.sample_action(key, mean, std)

  return policy_fn


def fixed_sigma_actor(
  networks: networks_lib.Networks, params: networks_lib.Params, sigma: float
) -> RolloutActFn:
  """The policy's mean plus N(0, sigma^2) noise, whatever the policy's own std: every agent played
  at one common exploration level. act(key, obs [B, O] normalised, state) -> (action [B, A], {})."""

  def act(key, obs, state):
    del state
    mean = networks.policy(params, obs)[0]
    return mean + sigma * jax.random.normal(key, mean.shape), {}

  return act


def load_policy(path: str, deterministic: bool = True):
  """Rebuilds a policy from a checkpoint directory alone (its saved config names the sizes).

  Returns (policy_fn, config): `make_policy` of `load_agent(path)`.
  """
  agent = load_agent(path)
  return make_policy(agent, deterministic), agent.config


def policy_actor(agent: Agent) -> ActFn:
  """act(key, env_state [B]) -> the policy mean [B, A] (`make_policy`), for evaluate's loop."""
  policy_fn = make_policy(agent, deterministic=True)

  def act(key, env_state):
    del key
    return policy_fn(env_state.obs)

  return act


def search_actor(agent: Agent, env, search_config) -> ActFn:
  """act(key, env_state [B]) -> the tree search's played action [B, A] (search.py), with rewards
  at training's scale (`Agent.reward_scale`) so Q is in the value function's units."""
  search_fn = search_lib.make_search_fn(env, agent.networks, search_config)
  scale = agent.reward_scale

  def act(key, env_state):
    return search_fn(agent.params, agent.obs_stats, env_state, key, scale).action

  return act
