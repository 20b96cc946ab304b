"""Tests of the tree search on the tiny point env (CPU, no MJX)."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests import reference_mcts
from tpo_jax import envs, networks, normalizer
from tpo_jax import search as search_lib
from tpo_jax.search import SearchConfig
from tpo_jax.tree import Tree

ENV = envs.PointEnv(action_size=2, episode_length=10)


# A fixed, hand-made policy and value (JAX and NumPy twins). The policy is deliberately poor: its
# mean pushes half as hard as the optimum a* = clip(-4 p, -1, 1), so the search has work to do.
def policy_fn(obs):
  return -0.5 * obs, 0.6 + 0.1 * jnp.tanh(obs)


def value_fn(obs):
  return -3.0 * jnp.mean(jnp.square(obs), axis=-1)


def np_policy(obs):
  return -0.5 * obs, 0.6 + 0.1 * np.tanh(obs)


def np_value(obs):
  return -3.0 * float(np.mean(np.square(obs)))


def make_roots(key, batch_size, env=ENV, time=0, scale=1.0):
  roots = jax.vmap(env.reset)(jax.random.split(key, batch_size))
  return roots.replace(obs=roots.obs * scale, core=roots.core * scale, time=roots.time + time)


def edge_roots():
  """Roots that exercise termination (near |p| = 2) and truncation (one step from the limit)."""
  obs = jnp.array([[1.9, -0.3], [0.2, 0.4], [-1.95, 1.8], [0.5, -0.5]], jnp.float32)
  time = jnp.array([0, ENV.episode_length - 1, ENV.episode_length - 2, 3], jnp.int32)
  zeros = jnp.zeros(4, jnp.float32)
  return envs.EnvState(obs, obs, zeros, zeros, zeros, time)


def run(config, roots, key=jax.random.PRNGKey(0), env=ENV, policy=policy_fn, value=value_fn):
  fn = jax.jit(lambda r, k: search_lib.search(policy, value, env.step, r, k, config))
  return jax.device_get(fn(roots, key))


def check_invariants(tree: Tree, num_simulations: int) -> None:
  """The conventions stated in tree.py, node by node, in plain Python."""
  for b in range(tree.node_visits.shape[0]):
    visits, children = tree.node_visits[b], tree.children_visits[b]
    created = np.flatnonzero(visits > 0)
    assert created[0] == Tree.ROOT_INDEX
    # Every simulation but a dropped collision adds one visit to the root.
    assert 1 <= children[Tree.ROOT_INDEX].sum() <= num_simulations
    for j in created:
      assert visits[j] == 1 + children[j].sum(), (b, j)
      for k in np.flatnonzero(tree.children_index[b, j] != Tree.UNVISITED):
        child = tree.children_index[b, j, k]
        assert tree.parents[b, child] == j and tree.action_from_parent[b, child] == k
        assert not tree.children_done[b, j, k]
        assert children[j, k] == visits[child]
        np.testing.assert_allclose(
            tree.children_value_sums[b, j, k], tree.node_value_sums[b, child], rtol=1e-5, atol=1e-5
        )
      if j != Tree.ROOT_INDEX:
        assert tree.children_index[b, tree.parents[b, j], tree.action_from_parent[b, j]] == j
    empty = np.flatnonzero(visits == 0)
    assert np.all(tree.parents[b, empty] == Tree.NO_PARENT)
    assert np.all(tree.children_visits[b, empty] == 0)


# ------------------------------------------------------------------------------------------------
# 1. Agreement with the NumPy reference.

REFERENCE_CONFIGS = [
    SearchConfig(num_simulations=16, num_actions=8),
    SearchConfig(num_simulations=16, num_actions=8, state_storage="nodes", prior="uniform"),
    SearchConfig(num_simulations=24, num_actions=4, expand="lazy", temperature_mode="greedy"),
    SearchConfig(num_simulations=12, num_actions=1),
    SearchConfig(num_simulations=32, num_actions=32, c_puct=0.5, discount=0.9),
]


@pytest.mark.parametrize("config", REFERENCE_CONFIGS, ids=lambda c: f"{c.expand}-{c.prior}")
@pytest.mark.parametrize("where", ["random", "edges"])
def test_matches_numpy_reference(config, where):
  config = dataclasses.replace(config, temperature_mode="greedy")
  roots = make_roots(jax.random.PRNGKey(3), 4) if where == "random" else edge_roots()
  out = run(config, roots, key=jax.random.PRNGKey(7))
  np_env = reference_mcts.PointEnv(ENV.action_size, ENV.episode_length, ENV.dt)
  for b in range(roots.obs.shape[0]):
    state = (np.asarray(roots.core[b], np.float64), int(roots.time[b]))
    ref = reference_mcts.run(
        np_env, np_policy, np_value, state, out.tree.children_actions[b], out.dirichlet_noise[b],
        config,
    )
    np.testing.assert_array_equal(out.visits[b], ref["visits"])
    np.testing.assert_allclose(out.children_q[b], ref["q"], rtol=1e-4, atol=1e-5)
    assert out.action_index[b] == ref["index"]
    np.testing.assert_allclose(out.mean[b], ref["mean"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.std[b], ref["std"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(out.root_value[b], ref["root_value"], rtol=1e-4, atol=1e-5)
    assert out.tree.node_visits[b, Tree.ROOT_INDEX] == ref["root_visits"]


def test_storages_agree():
  """Keeping children states or re-stepping from node states gives the same search."""
  roots = make_roots(jax.random.PRNGKey(1), 8)
  a = run(SearchConfig(state_storage="edges"), roots)
  b = run(SearchConfig(state_storage="nodes"), roots)
  np.testing.assert_array_equal(a.visits, b.visits)
  np.testing.assert_allclose(a.children_q, b.children_q, rtol=1e-6)
  assert a.tree.states.obs.shape == (8, 33, 32, 2) and b.tree.states.obs.shape == (8, 33, 2)


# ------------------------------------------------------------------------------------------------
# 2. The search improves on the policy where the answer is known.


def _one_step_reward(env, obs, action):
  p = obs + env.dt * jnp.clip(action, -1.0, 1.0)
  return -jnp.sum(jnp.square(p), axis=-1) / env.action_size


def test_search_beats_policy_mean_and_concentrates():
  roots = make_roots(jax.random.PRNGKey(5), 64, scale=0.5)
  policy_mean, _ = policy_fn(roots.obs)
  best = ENV.best_action(roots.obs)
  fractions = []
  for s in (8, 32, 128):
    config = SearchConfig(num_simulations=s, dirichlet_weight=0.0, temperature_mode="greedy")
    out = run(config, roots)
    searched = _one_step_reward(ENV, roots.obs, out.action)
    assert jnp.mean(searched) > jnp.mean(_one_step_reward(ENV, roots.obs, policy_mean))
    distance = jnp.linalg.norm(out.action - best, axis=-1)
    assert jnp.mean(distance) < jnp.mean(jnp.linalg.norm(policy_mean - best, axis=-1))
    # The best child: the sampled action with the best true one-step reward.
    rewards = _one_step_reward(ENV, roots.obs[:, None], out.children_actions)
    best_child = jnp.argmax(rewards, axis=-1)
    fraction = out.visits[jnp.arange(64), best_child] / s
    fractions.append(float(jnp.mean(fraction)))
  assert fractions[0] < fractions[1] < fractions[2], fractions
  assert fractions[2] > 0.5, fractions


# ------------------------------------------------------------------------------------------------
# 3-4. Batch independence; traced once.


def test_batch_elements_are_independent():
  config = SearchConfig(num_simulations=16, num_actions=8)
  roots = make_roots(jax.random.PRNGKey(2), 4)
  other = make_roots(jax.random.PRNGKey(9), 4, time=3)
  mixed = jax.tree.map(lambda a, b: a.at[0].set(b[0]), other, roots)
  a, b = run(config, roots), run(config, mixed)
  for field in ("visits", "children_q", "mean", "std", "action"):
    np.testing.assert_array_equal(getattr(a, field)[0], getattr(b, field)[0])
  assert not np.array_equal(a.visits[1:], b.visits[1:])


def test_make_search_fn_traces_once():
  net = networks.make_networks(ENV.observation_size, ENV.action_size)
  params = net.init(jax.random.PRNGKey(0))
  stats = normalizer.init(ENV.observation_size)
  search_fn = search_lib.make_search_fn(ENV, net, SearchConfig(num_simulations=8, num_actions=4))
  traced = jax.jit(chex.assert_max_traces(search_fn, n=1))
  for seed in range(3):
    key = jax.random.PRNGKey(seed)
    roots = make_roots(key, 5)
    params = jax.tree.map(lambda x: x + 0.01, params)
    stats = normalizer.update(stats, roots.obs)
    out = traced(params, stats, roots, key)
  chex.assert_shape(out.action, (5, 2))
  chex.assert_shape(out.visits, (5, 4))
  assert int(out.visits.sum()) == 5 * 8


# ------------------------------------------------------------------------------------------------
# 5-6. No NaN at the edges; the tree's invariants.

EDGE_CASE_CONFIGS = [
    SearchConfig(num_simulations=1, num_actions=32),  # most children never visited
    SearchConfig(num_simulations=8, num_actions=1),  # K = 1
    SearchConfig(num_simulations=8, num_actions=1, parallel_simulations=4),  # forced collisions
    SearchConfig(num_simulations=16, num_actions=4, expand="lazy", parallel_simulations=4),
    SearchConfig(num_simulations=16, num_actions=8, prior="uniform", temperature_mode="softmax"),
]


@pytest.mark.parametrize("config", EDGE_CASE_CONFIGS)
def test_no_nan_at_edge_cases(config):
  zero_std = lambda obs: (jnp.zeros_like(obs), jnp.full_like(obs, networks.MIN_STD))
  with jax.debug_nans(True):
    for roots in (edge_roots(), make_roots(jax.random.PRNGKey(4), 4, time=ENV.episode_length)):
      for policy, value in ((policy_fn, value_fn), (zero_std, lambda obs: jnp.zeros(obs.shape[0:-1]))):
        out = run(config, roots, policy=policy, value=value)
        for leaf in jax.tree.leaves(out):
          assert not np.any(np.isnan(leaf))
        check_invariants(out.tree, config.num_simulations)


INVARIANT_CONFIGS = [
    SearchConfig(),
    SearchConfig(state_storage="nodes"),
    SearchConfig(expand="lazy"),
    SearchConfig(parallel_simulations=4),
    SearchConfig(parallel_simulations=8, virtual_loss=3.0),
    SearchConfig(parallel_simulations=32, virtual_loss=0.0),
    SearchConfig(expand="lazy", parallel_simulations=8, num_actions=8),
]


@pytest.mark.parametrize("config", INVARIANT_CONFIGS)
def test_tree_invariants(config):
  env = envs.PointEnv(action_size=2, episode_length=4)  # deep trees hit the time limit
  out = run(config, make_roots(jax.random.PRNGKey(6), 8, env=env), env=env)
  check_invariants(out.tree, config.num_simulations)
  root_visits = out.tree.node_visits[:, Tree.ROOT_INDEX]
  np.testing.assert_array_equal(root_visits, 1 + out.visits.sum(-1))
  if config.parallel_simulations == 1 or config.num_actions >= config.parallel_simulations:
    # Collisions only happen when a node has fewer free edges than the round's simulations.
    np.testing.assert_array_equal(out.visits.sum(-1), config.num_simulations)
  # Eq. (3): mu_TS is the visit-weighted mean of the root's children.
  weights = out.visits / out.visits.sum(-1, keepdims=True)
  np.testing.assert_allclose(
      out.mean, np.einsum("bk,bka->ba", weights, out.children_actions), rtol=1e-5, atol=1e-6
  )


def test_parallel_simulations_spread_over_the_tree():
  """With P > 1 the round's leaves are distinct edges, so no simulation is lost when K >= P."""
  config = SearchConfig(num_simulations=32, parallel_simulations=8)
  out = run(config, make_roots(jax.random.PRNGKey(8), 4))
  assert np.all(out.visits.sum(-1) == 32)
  assert np.all(out.tree.node_visits > 0, axis=-1).sum() == 4  # every slot holds a node


# ------------------------------------------------------------------------------------------------
# The decision and the config.


def test_decision_temperature():
  config = SearchConfig(num_simulations=32, num_actions=8)
  out = run(config, make_roots(jax.random.PRNGKey(0), 1))
  tree = jax.tree.map(jnp.asarray, out.tree)
  keys = jax.random.split(jax.random.PRNGKey(1), 4000)
  decide = jax.jit(jax.vmap(lambda t, k: search_lib._decide(tree, t, k, config)[0], (None, 0)))
  visits = out.visits[0]
  early = np.bincount(np.asarray(decide(jnp.array([0]), keys))[:, 0], minlength=8)
  np.testing.assert_allclose(early / 4000, visits / visits.sum(), atol=0.03)
  late = np.asarray(decide(jnp.array([int(config.temperature)]), keys))
  assert np.all(late == out.action_index[0]) and visits[out.action_index[0]] == visits.max()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"num_actions": 0},
        {"num_simulations": 0},
        {"num_simulations": 32, "parallel_simulations": 5},
        {"prior": "flat"},
        {"expand": "some"},
        {"state_storage": "disk"},
        {"temperature_mode": "softmax", "temperature": 0.0},
        {"dirichlet_weight": 1.5},
    ],
)
def test_config_validation(kwargs):
  with pytest.raises(ValueError, match="SearchConfig"):
    SearchConfig(**kwargs)


def test_config_defaults_are_table_2():
  c = SearchConfig()
  assert (c.num_simulations, c.num_actions, c.c_puct) == (32, 32, 3.0)
  assert (c.dirichlet_alpha, c.dirichlet_weight, c.discount, c.temperature) == (1.75, 0.5, 0.99, 5)
  assert hash(c) == hash(SearchConfig())
