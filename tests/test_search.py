"""Tests of the tree search on the tiny point env (CPU, no MJX).

XLA's CPU compiler takes seconds per search program, so the tests are built to compile few:
a handful of shared SearchConfigs, a hand-made policy and value whose coefficients are arguments
(`theta`) so that one compiled search serves them all, roots made in NumPy, and "rbg" PRNG keys
(threefry's CPU kernels alone cost ~1.5 s of compilation per program; the search does not care
which key implementation it gets). The programs compile at the suite's cheap settings
(tests/fast_compile.py; these tiny batches run in milliseconds either way); the checks of the
host's own arithmetic are jitted too (eager dispatch compiles a kernel per op). Every search
runs under `jax.debug_nans`.
"""

from __future__ import annotations

import dataclasses
import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fast_compile import FULL

from tests import reference_mcts
from tpo_jax import config as config_lib
from tpo_jax import envs, networks, normalizer, search_config
from tpo_jax import search as search_lib
from tpo_jax import tree as tree_lib
from tpo_jax.search import SearchConfig
from tpo_jax.tree import Tree

ENV = envs.PointEnv(action_size=2, episode_length=10)

# The policy is deliberately poor: its mean pushes half as hard as the optimum a* = clip(-4p, -1, 1)
# would, so the search has work to do. ZERO_THETA makes every sample the same action and every
# value 0, so all Qs of a node tie.
THETA = {"gain": -0.5, "std0": 0.6, "std1": 0.1, "value_scale": -3.0}
ZERO_THETA = {"gain": 0.0, "std0": networks.MIN_STD, "std1": 0.0, "value_scale": 0.0}


def policy_fn(theta, obs):
  return theta["gain"] * obs, theta["std0"] + theta["std1"] * jnp.tanh(obs)


def value_fn(theta, obs):
  return theta["value_scale"] * jnp.mean(jnp.square(obs), axis=-1)


def np_policy(obs):
  return THETA["gain"] * obs, THETA["std0"] + THETA["std1"] * np.tanh(obs)


def np_value(obs):
  return THETA["value_scale"] * float(np.mean(np.square(obs)))


def key(seed):
  return jax.random.key(seed, impl="rbg")


@functools.cache
def _compiled(config: SearchConfig):
  def fn(theta, roots, key):
    policy, value = functools.partial(policy_fn, theta), functools.partial(value_fn, theta)
    return search_lib.search(policy, value, ENV.step, roots, key, config)

  # S = 512 runs long enough for LLVM's optimisations to pay for themselves.
  return jax.jit(fn, compiler_options=FULL if config.num_simulations >= 256 else None)


@pytest.fixture(autouse=True)
def _debug_nans():
  """A NaN anywhere in a search raises."""
  with jax.debug_nans(True):
    yield


def run(config, roots, seed=0, theta=THETA):
  return jax.device_get(_compiled(config)(theta, roots, key(seed)))


# tree.regularized_policy jitted (c_puct traced: one program for every c_puct).
regularized_policy = jax.jit(tree_lib.regularized_policy)


BATCH = 16  # one batch size everywhere: a new shape would be a new compilation


def make_roots(seed, batch_size=BATCH, time=0, positions=None):
  """Point-env states: p ~ U[-1, 1]^2 (as PointEnv.reset) unless given, at episode time `time`."""
  if positions is None:
    positions = np.random.default_rng(seed).uniform(-1.0, 1.0, (batch_size, 2))
  p = np.asarray(positions, np.float32)
  zeros = np.zeros(p.shape[0], np.float32)
  times = np.broadcast_to(np.asarray(time, np.int32), zeros.shape)
  return envs.EnvState(p, p, zeros, zeros, zeros, times)


def edge_roots():
  """Roots whose subtrees terminate (|p| near 2) or truncate (one or two steps from the limit)."""
  edges = [[1.9, -0.3], [0.2, 0.4], [-1.95, 1.8], [0.5, -0.5]]
  positions = np.concatenate([edges, np.random.default_rng(1).uniform(-2, 2, (BATCH - 4, 2))])
  t = ENV.episode_length
  time = np.concatenate([[0, t - 1, t - 2, 3], np.arange(BATCH - 4) % t])
  return make_roots(0, positions=positions, time=time)


def check_invariants(tree: Tree, num_simulations: int) -> None:
  """The conventions stated in tree.py, node by node, in plain Python."""
  for b in range(tree.node_visits.shape[0]):
    visits, children = tree.node_visits[b], tree.children_visits[b]
    created = np.flatnonzero(visits > 0)
    assert created[0] == Tree.ROOT_INDEX
    # Every simulation but a dropped collision adds one visit to the root's children.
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
# 1. Agreement with the NumPy reference (and the invariants of the same trees).


def paper_literal(**settings) -> SearchConfig:
  """The paper's literal reading (raw Q in PUCT, sigma_TS of the visits), what the NumPy
  reference implements (and its per-node `siblings` Q transform); every other test here runs
  SearchConfig's defaults, the ones that train."""
  return SearchConfig(**{**search_config.PAPER_LITERAL, **settings})


REFERENCE_CONFIGS = {
  "all-edges-density-noise": paper_literal(num_simulations=16, num_actions=8, temperature=0),
  # Also the S = 16 point of the concentration test.
  "all-nodes-uniform": paper_literal(
    num_simulations=16,
    num_actions=8,
    state_storage="nodes",
    prior="uniform",
    c_puct=1.0,
    dirichlet_weight=0.0,
    temperature=0,
  ),
  # Per-node Q normalisation over living siblings (tree.q_siblings), the point env's walls fell.
  "all-edges-siblings": paper_literal(
    num_simulations=16, num_actions=8, q_transform="siblings", c_puct=1.0, temperature=0
  ),
  "lazy-density": paper_literal(
    num_simulations=24,
    num_actions=4,
    expand="lazy",
    c_puct=0.5,
    discount=0.9,
    dirichlet_weight=0.0,
    temperature_mode="greedy",
  ),
}


@pytest.mark.parametrize("name", REFERENCE_CONFIGS)
@pytest.mark.parametrize("where", ["random", "edges"])
def test_paper_literal_search_matches_numpy_reference(name, where):
  config = REFERENCE_CONFIGS[name]
  roots = make_roots(3) if where == "random" else edge_roots()
  out = run(config, roots, seed=7)
  np_env = reference_mcts.PointEnv(ENV.action_size, ENV.episode_length, ENV.dt)
  for b in range(BATCH):
    state = (np.asarray(roots.core[b], np.float64), int(roots.time[b]))
    ref = reference_mcts.run(
      np_env,
      np_policy,
      np_value,
      state,
      out.tree.children_actions[b],
      out.dirichlet_noise[b],
      config,
    )
    np.testing.assert_array_equal(out.visits[b], ref["visits"])
    np.testing.assert_allclose(out.children_q[b], ref["q"], rtol=1e-4, atol=1e-5)
    assert out.action_index[b] == ref["index"]
    np.testing.assert_allclose(out.mean[b], ref["mean"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.std[b], ref["std"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(out.root_value[b], ref["root_value"], rtol=1e-4, atol=1e-5)
    assert out.tree.node_visits[b, Tree.ROOT_INDEX] == ref["root_visits"]
  check_invariants(out.tree, config.num_simulations)
  assert np.all(out.visits.sum(-1) == config.num_simulations)
  # Eq. (3) by hand: mu_TS is the visit-weighted mean of the root's children.
  weights = out.visits / config.num_simulations
  np.testing.assert_allclose(
    out.mean, np.einsum("bk,bka->ba", weights, out.children_actions), rtol=1e-5, atol=1e-6
  )


# ------------------------------------------------------------------------------------------------
# 2. The search improves on the policy where the answer is known.


def one_step_reward(obs, actions):
  position = obs + ENV.dt * np.clip(actions, -1.0, 1.0)
  return -np.mean(np.square(position), axis=-1), position


def test_search_beats_policy_mean_and_concentrates():
  batch = BATCH
  fractions = []
  for s in (16, 512):
    # c_puct = 1 suits this env's reward scale (~0.1 per step); see docs/search.md.
    config = dataclasses.replace(REFERENCE_CONFIGS["all-nodes-uniform"], num_simulations=s)
    # A full-depth search from the start of an episode plays better than the policy mean.
    roots = make_roots(5)
    out = run(config, roots)
    policy_mean = THETA["gain"] * roots.obs
    reward = np.mean(one_step_reward(roots.obs, out.action)[0])
    mean_reward = np.mean(one_step_reward(roots.obs, policy_mean)[0])
    assert reward > mean_reward + 0.05, (reward, mean_reward)
    best = np.clip(-roots.obs / ENV.dt, -1.0, 1.0)  # PointEnv.best_action
    assert np.mean(np.abs(out.action - best)) < np.mean(np.abs(policy_mean - best))
    # One step before the time limit every child is truncated: the root is a K-armed bandit with
    # known arms Q_k = r(s, a_k) + gamma v(s'_k), and PUCT's visits concentrate on the best arm.
    roots = make_roots(5, time=ENV.episode_length - 1)
    out = run(config, roots)
    reward, position = one_step_reward(roots.obs[:, None], out.children_actions)
    arms = reward + config.discount * THETA["value_scale"] * np.mean(np.square(position), -1)
    np.testing.assert_allclose(out.children_q, arms, rtol=1e-5, atol=1e-6)
    best_child = np.argmax(arms, axis=-1)
    fractions.append(np.mean(out.visits[np.arange(batch), best_child] / s))
  assert fractions[1] > fractions[0] + 0.1 and fractions[1] > 0.7, fractions
  assert np.mean(out.action_index == best_child) > 0.9


@jax.jit
def _regularized_policy_objective():
  """(q, pi at 2 visits per child, pi at 1000, pi's objective, the best of 1024 other points',
  alpha) of test_regularized_policy_solves_its_objective, as one program."""
  key_q, key_p, key_y = jax.random.split(jax.random.PRNGKey(3), 3)
  q = jax.random.uniform(key_q, (6, 8))
  priors = jax.nn.softmax(jax.random.normal(key_p, (6, 8)))
  visits = jnp.full((6, 8), 2)
  pi = tree_lib.regularized_policy(q, priors, visits, c_puct=3.0)
  lam = 3.0 * np.sqrt(16.0) / (8 + 16)

  def objective(y):
    return jnp.sum(q * y, -1) - lam * jnp.sum(priors * (jnp.log(priors) - jnp.log(y)), -1)

  others = jax.random.dirichlet(key_y, jnp.ones(8), (512, 6))  # [512, 6, 8]
  others = jnp.concatenate([others, (0.9 * pi + 0.1 * others)], axis=0)  # and points near pi
  # Stationarity: pi_k (alpha - q_k) = lambda_N p_k for one alpha per row.
  alpha = q + lam * priors / pi
  many = tree_lib.regularized_policy(q, priors, jnp.full((6, 8), 1000), c_puct=3.0)
  return q, pi, many, objective(pi), jnp.max(jax.vmap(objective)(others), axis=0), alpha


def test_regularized_policy_solves_its_objective():
  """tree.regularized_policy is the maximiser of q.y - lambda_N KL(p || y) on the simplex: no
  point of the simplex scores higher, and it follows Q more as the visits grow (lambda_N falls)."""
  q, pi, many, score, best_other, alpha = jax.device_get(_regularized_policy_objective())
  np.testing.assert_allclose(np.sum(pi, -1), 1.0, rtol=1e-6)
  assert np.all(score >= best_other - 1e-6)
  np.testing.assert_allclose(alpha, alpha[:, :1] * np.ones((1, 8)), rtol=1e-4)
  best = np.argmax(q, -1)
  rows = np.arange(6)
  assert np.all(many[rows, best] > pi[rows, best])


def test_regularized_mean_target_is_the_mean_of_pi_bar():
  """mean_target="regularized": the same search, sigma_TS from the visits, and mu_TS the mean of
  the children under pi_bar of their min-max Q (the units PUCT compared) and root priors. On the
  bandit roots it is smoother than the visits (never 0 on a child) but ranks children alike."""
  base = dataclasses.replace(
    REFERENCE_CONFIGS["all-nodes-uniform"], num_simulations=16, q_transform="minmax"
  )
  roots = make_roots(5, time=ENV.episode_length - 1)
  visits_out = run(base, roots)
  reg_out = run(dataclasses.replace(base, mean_target="regularized"), roots)
  np.testing.assert_array_equal(visits_out.visits, reg_out.visits)  # the same search
  np.testing.assert_array_equal(visits_out.std, reg_out.std)
  q = np.asarray(reg_out.children_q)
  lo, hi = q.min(-1, keepdims=True), q.max(-1, keepdims=True)  # the root's edges span the tree's
  pi = regularized_policy((q - lo) / (hi - lo), reg_out.priors, reg_out.visits, 1.0)
  expected = np.sum(np.asarray(pi)[..., None] * np.asarray(reg_out.children_actions), axis=1)
  np.testing.assert_allclose(reg_out.mean, expected, rtol=1e-5, atol=1e-6)
  assert np.all(np.asarray(pi) > 0)
  assert np.mean(np.argmax(pi, -1) == np.argmax(reg_out.visits, -1)) > 0.9


def test_softmax_weights_hand_checked():
  """tree.softmax_weights on one node by hand: Q = (0, 1, 2, 3, -50), the last child fallen.
  median 1, absolute deviations (1, 0, 1, 2, 51), MAD 1, s = 1.4826; z = (Q - 3) / s =
  (-2.0235, -1.3490, -0.6745, 0, -35.7); softmax (0.0695, 0.1365, 0.2680, 0.5260, 0). A std for
  s (19.8 here, from the fallen child alone) would give the living four 0.23-0.26: the signal
  flattened. Equal Q gives 1/K; a large temperature, nearly 1/K."""
  q = jnp.asarray([0.0, 1.0, 2.0, 3.0, -50.0])
  w = np.asarray(tree_lib.softmax_weights(q, 1.0))
  np.testing.assert_allclose(w, [0.0695, 0.1365, 0.2680, 0.5260, 0.0], atol=2e-4)
  np.testing.assert_allclose(np.asarray(tree_lib.softmax_weights(jnp.full(4, 7.0), 1.0)), 0.25)
  hot = np.asarray(tree_lib.softmax_weights(q[:4], 1e3))
  np.testing.assert_allclose(hot, 0.25, atol=1e-3)
  cold = np.asarray(tree_lib.softmax_weights(q, 0.05))
  assert cold[3] > 0.999  # the best child


def test_softmax_mean_target_weights_the_children_by_their_q():
  """mean_target="softmax": the same search and sigma_TS; mu_TS is the children's mean under
  tree.softmax_weights of their raw Q, so it moves toward the better children as the visits'
  mean does, with weights that read every child's Q."""
  base = dataclasses.replace(REFERENCE_CONFIGS["all-nodes-uniform"], num_simulations=16)
  roots = make_roots(5, time=ENV.episode_length - 1)
  visits_out = run(base, roots)
  soft = run(dataclasses.replace(base, mean_target="softmax", q_temperature=0.5), roots)
  np.testing.assert_array_equal(visits_out.visits, soft.visits)
  np.testing.assert_array_equal(visits_out.std, soft.std)
  q = np.asarray(soft.children_q)
  centre = np.median(q, -1, keepdims=True)
  s = 1.4826 * np.median(np.abs(q - centre), -1, keepdims=True)
  w = np.exp((q - q.max(-1, keepdims=True)) / (0.5 * s))
  w = w / w.sum(-1, keepdims=True)
  expected = np.sum(w[..., None] * np.asarray(soft.children_actions), axis=1)
  np.testing.assert_allclose(soft.mean, expected, rtol=1e-4, atol=1e-5)
  # on the one-step bandit roots the best child by Q is the one the weights favour most
  assert np.all(np.argmax(w, -1) == np.argmax(q, -1))


def test_policy_mean_target_keeps_the_search_and_targets_the_policy_mean():
  """mean_target="policy" (the frozen control): the same tree, played child and sigma_TS; mu_TS
  is the searching policy's mean at the root, whatever the visits say."""
  base = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots = make_roots(5)
  visits_out = run(base, roots)
  frozen = run(dataclasses.replace(base, mean_target="policy"), roots)
  for field in ("visits", "children_actions", "std", "action", "action_index"):
    np.testing.assert_array_equal(getattr(visits_out, field), getattr(frozen, field))
  policy_mean = np.asarray(np_policy(np.asarray(roots.obs))[0])
  np.testing.assert_allclose(frozen.mean, policy_mean, rtol=1e-6, atol=1e-7)
  assert np.abs(visits_out.mean - policy_mean).max() > 1e-3  # Eq. (3)'s target is elsewhere


def test_mean_step_keeps_mu_ts_within_its_trust_region_of_the_policy_mean():
  """mean_step=e: the same search and sigma_TS; mu_TS is Eq. (3)'s target clipped, per
  dimension, to the policy's mean +- e x its std. Both the clipped and the inside are reached."""
  base = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots = make_roots(5)
  free = run(base, roots)
  bounded = run(dataclasses.replace(base, mean_step=0.1), roots)
  for field in ("visits", "std", "action", "action_index"):
    np.testing.assert_array_equal(getattr(free, field), getattr(bounded, field))
  mean, std = (np.asarray(x) for x in np_policy(np.asarray(roots.obs)))
  expected = mean + np.clip(np.asarray(free.mean) - mean, -0.1 * std, 0.1 * std)
  np.testing.assert_allclose(bounded.mean, expected, rtol=1e-5, atol=1e-6)
  outside = np.abs(np.asarray(free.mean) - mean) > 0.1 * std
  assert outside.any() and (~outside).any()


@pytest.mark.parametrize("step", [0.02, 0.5])
def test_bounded_sigma_target_is_the_unbiased_spread_within_a_step_of_the_policy_std(step):
  """sigma_target="bounded": the same search and mu_TS as "unbiased", and sigma_TS that spread
  clipped to [1 - step, 1 + step] x the acting policy's std, per dimension: both bounds and the
  inside are reached."""
  base = dataclasses.replace(REFERENCE_CONFIGS["all-edges-density-noise"], sigma_target="unbiased")
  roots = make_roots(5)
  free = run(base, roots)
  bounded = run(dataclasses.replace(base, sigma_target="bounded", sigma_step=step), roots)
  np.testing.assert_array_equal(free.visits, bounded.visits)
  np.testing.assert_array_equal(free.mean, bounded.mean)
  policy_std = np.asarray(np_policy(np.asarray(roots.obs))[1])
  lo, hi = (1 - step) * policy_std, (1 + step) * policy_std
  np.testing.assert_allclose(bounded.std, np.clip(free.std, lo, hi), rtol=1e-6)
  below, above = free.std < lo, free.std > hi
  assert below.any() and (above.any() if step == 0.02 else (~below & ~above).any())


def _keep_where(mask, new, old):
  return jnp.where(mask.reshape(mask.shape + (1,) * (new.ndim - mask.ndim)), new, old)


@jax.jit
def _lookahead_by_hand(children, gamma):
  """r_1 + gamma r_2 + gamma^2 v(s_2) along the policy's mean from each of `children` (the env
  stepped twice, a rollout that ends stopping there); returns (expected value, the discount
  left, whether it bootstraps, v of the children themselves)."""
  state, total, weight = children, 0.0, 1.0
  alive = children.done == 0
  boot = jnp.ones_like(alive)
  for _ in range(2):
    new = jax.vmap(jax.vmap(ENV.step))(state, policy_fn(THETA, state.obs)[0])
    total = total + jnp.where(alive, weight * new.reward, 0.0)
    weight = jnp.where(alive, weight * gamma, weight)
    stopped = alive & (new.done > 0)
    boot = jnp.where(stopped, new.terminated == 0, boot)
    state = jax.tree.map(functools.partial(_keep_where, alive), new, state)
    alive = alive & ~stopped
  expected = total + jnp.where(boot, weight * value_fn(THETA, state.obs), 0.0)
  expected = jnp.where(children.terminated > 0, 0.0, expected)
  return expected, weight, boot, value_fn(THETA, children.obs)


def test_lookahead_values_follow_the_policy_mean_then_the_critic():
  """lookahead=2: every stepped child's bootstrap value is r_1 + gamma r_2 + gamma^2 v(s_2) along
  the policy's mean from that child, recomputed here step by step with the env; lookahead=0 is
  v(s') itself. Roots near the time limit check that a rollout truncated after one step
  bootstraps from where it stopped."""
  config = dataclasses.replace(REFERENCE_CONFIGS["all-edges-density-noise"], lookahead=2)
  roots = make_roots(3, time=np.arange(BATCH) % 3 + ENV.episode_length - 3)
  out = run(config, roots)
  t = jax.device_get(out.tree)
  gamma = config.discount
  children = jax.tree.map(lambda x: x[:, 0], t.states)  # the root's K stepped children
  expected, weight, boot, children_values = jax.device_get(_lookahead_by_hand(children, gamma))
  np.testing.assert_allclose(t.children_values[:, 0], expected, rtol=1e-5, atol=1e-6)
  # children truncated at once (v(s')), rollouts truncated after one step, full two-step ones
  np.testing.assert_allclose(np.unique(weight), [gamma**2, gamma, 1.0], rtol=1e-6)
  assert boot.all()  # nothing terminates near the origin: every value bootstraps
  plain = run(dataclasses.replace(config, lookahead=0), roots)
  np.testing.assert_allclose(
    plain.tree.children_values[:, 0], children_values, rtol=1e-6, atol=1e-7
  )


def test_lookahead_at_root_rolls_out_the_roots_children_alone():
  """lookahead_at="root": the root's K children get the two-step values recomputed by hand, and
  every deeper node's children keep the critic's v(s'), as with lookahead=0."""
  config = dataclasses.replace(
    REFERENCE_CONFIGS["all-edges-density-noise"], lookahead=2, lookahead_at="root"
  )
  roots = make_roots(3, time=np.arange(BATCH) % 3 + ENV.episode_length - 3)
  t = jax.device_get(run(config, roots).tree)
  children = jax.tree.map(lambda x: x[:, 0], t.states)
  expected = jax.device_get(_lookahead_by_hand(children, config.discount))[0]
  np.testing.assert_allclose(t.children_values[:, 0], expected, rtol=1e-5, atol=1e-6)
  created = t.node_visits[:, 1:] > 0  # [B, N - 1] nodes below the root
  assert created.any()
  critic = np.asarray(value_fn(THETA, t.states.obs[:, 1:]))  # [B, N - 1, K]
  deep = t.children_values[:, 1:]
  critic = np.where(t.children_discounts[:, 1:] == 0, 0.0, critic)  # terminated: no bootstrap
  np.testing.assert_allclose(deep[created], critic[created], rtol=1e-5, atol=1e-6)


def test_long_lookahead_loops_to_the_same_values(monkeypatch):
  """A horizon past UNROLLED_LOOKAHEAD runs as a fori_loop: the same values as unrolled."""
  env = envs.load("point")
  a = env.action_size
  policy = lambda obs: (0.3 * jnp.ones(obs.shape[:-1] + (a,)), jnp.ones(obs.shape[:-1] + (a,)))
  value = lambda obs: jnp.sum(obs, axis=-1)

  def values(key):
    roots = jax.vmap(env.reset)(jax.random.split(key, 6))
    states = jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), roots)
    finite = jnp.ones((2, 3), bool)
    return search_lib.lookahead_value(policy, env.step, value, 0.9, 5, states, finite)

  unrolled = jax.device_get(jax.jit(values)(jax.random.PRNGKey(0)))
  monkeypatch.setattr(search_lib, "UNROLLED_LOOKAHEAD", 0)
  looped = jax.device_get(jax.jit(values)(jax.random.PRNGKey(0)))
  np.testing.assert_allclose(looped, unrolled, rtol=1e-6)


def test_mean_child_is_the_policy_mean_at_every_node():
  config = dataclasses.replace(REFERENCE_CONFIGS["all-edges-density-noise"], mean_child=True)
  roots = make_roots(5)
  out = run(config, roots)
  np.testing.assert_allclose(out.children_actions[:, 0], THETA["gain"] * roots.obs, rtol=1e-6)
  # Below the root too: every expanded node's child 0 is the policy mean at its own state (the
  # parent's stored child state, state_storage="edges"); the other K - 1 are samples.
  t = jax.device_get(out.tree)
  b, j = np.nonzero(t.parents >= 0)
  assert len(b) > 0
  obs = t.states.obs[b, t.parents[b, j], t.action_from_parent[b, j]]
  np.testing.assert_allclose(t.children_actions[b, j, 0], THETA["gain"] * obs, rtol=1e-5)
  assert np.all(t.children_actions[b, j, 1:] != t.children_actions[b, j, :1])


def test_child_std_scale_narrows_the_children_around_the_policy_mean():
  """child_std_scale=c draws a_k = mean + c * std * eps_k with the same eps: at the root every
  child's offset from the policy mean is c times the offset it has at c = 1."""
  config = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots = make_roots(5)
  mean = THETA["gain"] * roots.obs[:, None, :]  # [B, 1, A]: the policy mean at each root
  wide = run(config, roots).children_actions - mean
  narrow = run(dataclasses.replace(config, child_std_scale=0.25), roots).children_actions - mean
  np.testing.assert_allclose(narrow, 0.25 * wide, rtol=1e-5, atol=1e-6)
  assert np.abs(wide).max() > 0.1  # the children are spread, so the check is not vacuous


def test_clip_targets_average_the_actions_the_env_plays_and_clip_mean_stops_at_the_edge():
  """clip_targets: the same search, and mu_TS = sum_k w_k clip(a_k, -1, 1), the visit-weighted
  mean of what the env played; without it the children beyond the box pull mu_TS past the edge.
  clip_mean: the same search, and clip(mu_TS, -1, 1), at the edge where the average is beyond it."""
  config = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots = make_roots(5)
  theta = dict(THETA, gain=-2.0)  # a policy that pushes past the box: |mean| up to 2
  free = run(config, roots, theta=theta)
  clipped = run(dataclasses.replace(config, clip_targets=True), roots, theta=theta)
  np.testing.assert_array_equal(free.visits, clipped.visits)
  np.testing.assert_array_equal(free.children_actions, clipped.children_actions)
  w = free.visits / free.visits.sum(-1, keepdims=True)  # [B, K]
  a = np.asarray(free.children_actions)  # [B, K, A]
  np.testing.assert_allclose(free.mean, np.sum(w[..., None] * a, 1), rtol=1e-5, atol=1e-6)
  expected = np.sum(w[..., None] * np.clip(a, -1.0, 1.0), 1)
  np.testing.assert_allclose(clipped.mean, expected, rtol=1e-5, atol=1e-6)
  assert np.all(np.abs(clipped.mean) <= 1.0)
  assert np.abs(a).max() > 1.0 and np.abs(free.mean - clipped.mean).max() > 1e-3  # not vacuous
  at_edge = run(dataclasses.replace(config, clip_mean=True), roots, theta=theta)
  np.testing.assert_array_equal(free.visits, at_edge.visits)
  np.testing.assert_array_equal(at_edge.mean, np.clip(free.mean, -1.0, 1.0))
  assert np.any(np.abs(free.mean) > 1.0)  # some averages are beyond the edge


def test_play_target_plays_mu_ts_from_the_same_tree():
  """play_target: the same search and targets; the played action is mu_TS, not the most visited
  child, whose index is still reported."""
  config = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots = make_roots(5)
  child = run(config, roots)
  target = run(dataclasses.replace(config, play_target=True), roots)
  for field in ("visits", "children_actions", "mean", "std", "action_index"):
    np.testing.assert_array_equal(getattr(child, field), getattr(target, field))
  np.testing.assert_array_equal(target.action, child.mean)
  picked = np.take_along_axis(
    np.asarray(child.children_actions), child.action_index[:, None, None], 1
  )
  np.testing.assert_array_equal(child.action, picked[:, 0])
  assert np.abs(child.action - child.mean).max() > 1e-3  # the two actors differ here


# ------------------------------------------------------------------------------------------------
# 3-4. Batch independence; traced once.


def test_batch_elements_are_independent():
  config = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots, other = make_roots(2), make_roots(9, time=3)
  mixed = jax.tree.map(lambda a, b: np.concatenate([a[:1], b[1:]]), roots, other)
  a, b = run(config, roots), run(config, mixed)
  for field in ("visits", "children_q", "mean", "std", "action", "root_value"):
    np.testing.assert_array_equal(getattr(a, field)[0], getattr(b, field)[0])
  assert not np.array_equal(a.visits[1:], b.visits[1:])


def test_make_search_fn_traces_once():
  net = networks.make_networks(ENV.observation_size, ENV.action_size)
  # Random weights of the right shapes (NumPy: running flax's initialisers eagerly compiles a lot).
  rng = np.random.default_rng(0)
  shapes = jax.eval_shape(net.init, key(0))
  params = jax.tree.map(lambda x: rng.normal(0.0, 0.5, x.shape).astype(x.dtype), shapes)
  # On the host: eager updates of the statistics would each compile a kernel.
  stats = jax.tree.map(np.asarray, normalizer.init(ENV.observation_size))
  config = SearchConfig(num_simulations=8, num_actions=4, dirichlet_weight=0.0)
  traced = jax.jit(chex.assert_max_traces(search_lib.make_search_fn(ENV, net, config), n=1))
  for seed in range(3):
    roots = make_roots(seed)
    stats = normalizer.RunningStats(stats.count + 1.0, stats.mean + 0.1, stats.m2 + 0.5)
    out = traced(params, stats, roots, key(seed))
  chex.assert_shape((out.action, out.mean, out.std), (BATCH, 2))
  chex.assert_shape((out.visits, out.children_q, out.priors), (BATCH, 4))
  chex.assert_shape(out.children_actions, (BATCH, 4, 2))
  assert int(out.visits.sum()) == BATCH * 8


# ------------------------------------------------------------------------------------------------
# 5-6. Edge cases (no NaN: see the autouse fixture); parallel simulations; invariants.

EDGE_CONFIGS = {
  # P = 4 with K = 8: a round's leaves are distinct edges, so no simulation is dropped.
  "parallel": SearchConfig(
    num_simulations=16,
    num_actions=8,
    parallel_simulations=4,
    dirichlet_weight=0.0,
    temperature_mode="softmax",
    temperature=1.0,
  ),
  # K = 1 and P = 4: a fresh node has one edge, so some simulations collide and are dropped.
  "lazy-parallel-k1": SearchConfig(
    num_simulations=8,
    num_actions=1,
    expand="lazy",
    parallel_simulations=4,
    dirichlet_weight=0.0,
    virtual_loss=3.0,
  ),
}


@pytest.mark.parametrize("name", EDGE_CONFIGS)
def test_edge_cases_and_invariants(name):
  """Done states, equal Qs, zero-width policies, K = 1, collisions: no NaN, invariants hold."""
  config = EDGE_CONFIGS[name]
  cases = [
    make_roots(4),  # ordinary
    edge_roots(),  # terminations and truncations in the tree
    make_roots(4, time=ENV.episode_length),  # every child truncated
  ]
  for theta in (THETA, ZERO_THETA):  # ZERO_THETA: equal Qs, zero-width policy
    for roots in cases:
      out = run(config, roots, theta=theta)
      for leaf in jax.tree.leaves(out):
        assert not np.any(np.isnan(leaf))
      check_invariants(out.tree, config.num_simulations)
      root_visits = out.tree.node_visits[:, Tree.ROOT_INDEX]
      np.testing.assert_array_equal(root_visits, 1 + out.visits.sum(-1))
  out = run(config, cases[0])
  if config.num_actions >= config.parallel_simulations:
    assert np.all(out.visits.sum(-1) == config.num_simulations)
    assert np.all(out.tree.node_visits > 0)  # every slot holds a node: no lost simulation
  else:
    assert np.all(out.visits.sum(-1) < config.num_simulations)


# ------------------------------------------------------------------------------------------------
# The decision and the config.


def test_decision_temperature():
  out = run(REFERENCE_CONFIGS["all-edges-density-noise"], make_roots(0))
  config = SearchConfig(num_simulations=16, num_actions=8)  # threshold, tau = 5
  tree = jax.tree.map(lambda x: jnp.asarray(x[:1]), out.tree)
  keys = jax.random.split(key(1), 4000)
  decide = jax.jit(jax.vmap(lambda t, k: search_lib._decide(tree, t, k, config)[0], (None, 0)))
  visits = out.visits[0]
  # While time < tau the child is sampled with probability N_k / N.
  early = np.bincount(np.asarray(decide(jnp.array([4]), keys))[:, 0], minlength=8)
  np.testing.assert_allclose(early / 4000, visits / visits.sum(), atol=0.03)
  # From time tau on it is the most visited child (the greedy pick of the search).
  late = np.asarray(decide(jnp.array([5]), keys))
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
    {"c_puct": -1.0},
    {"lookahead_at": "leaves"},
    {"lookahead_at": "root", "expand": "lazy"},
  ],
)
def test_config_validation(kwargs):
  with pytest.raises(ValueError, match="SearchConfig"):
    SearchConfig(**kwargs)


@pytest.mark.parametrize(
  "expand, storage, lookahead, at, steps, calls",
  [
    ("all", "edges", 0, "all", 3 * 4 * 9, 1 + 8),
    ("all", "nodes", 0, "all", 3 * 4 * 9 + 3 * 8, 1 + 2 * 8),
    ("lazy", "nodes", 0, "all", 3 * 8, 8),
    ("lazy", "edges", 0, "all", 3 * 8, 8),
    ("all", "edges", 2, "all", 3 * 4 * 9 * 3, 3 + 3 * 8),
    ("lazy", "edges", 2, "all", 3 * 8 * 3, 3 * 8),
    ("all", "edges", 2, "root", 3 * 4 * (9 + 2), 3 + 8),
  ],
)
def test_env_step_account_matches_the_search(
  expand, storage, lookahead, at, steps, calls, monkeypatch
):
  """SearchConfig.env_steps/env_calls (sweep's estimate, bench_search) count what search() steps."""
  config = SearchConfig(
    num_simulations=8,
    num_actions=4,
    expand=expand,
    state_storage=storage,
    lookahead=lookahead,
    lookahead_at=at,
  )
  env = envs.load("point")
  counter = {"states": 0, "calls": 0}

  def step_fn(state, action):
    return env.step(state, action)

  def counting_step(states, actions):  # search._step, counted at trace time
    counter["calls"] += 1
    counter["states"] += states.obs.shape[0] * states.obs.shape[1]
    return jax.vmap(jax.vmap(step_fn))(states, actions)

  # Abstract roots and key: only the trace is counted, nothing runs.
  prng_key = jax.ShapeDtypeStruct((2,), jnp.uint32)  # a PRNGKey
  roots = jax.eval_shape(lambda k: jax.vmap(env.reset)(jax.random.split(k, 3)), prng_key)
  policy = lambda obs: (jnp.zeros(obs.shape[:-1] + (2,)), jnp.ones(obs.shape[:-1] + (2,)))
  value = lambda obs: jnp.zeros(obs.shape[:-1])
  monkeypatch.setattr(search_lib, "_step", lambda _, s, a: counting_step(s, a))
  # fori_loop traces its body once: this counts the root's call, then one round's.
  jax.eval_shape(
    lambda r, k: search_lib.search(policy, value, step_fn, r, k, config),
    roots,
    prng_key,
  )
  rounds = config.num_rounds
  root_calls = 0 if config.lazy else 1 + lookahead
  round_calls = counter["calls"] - root_calls
  round_states = counter["states"] - 3 * 4 * root_calls
  assert root_calls + rounds * round_calls == calls == config.env_calls
  assert 3 * 4 * root_calls + rounds * round_states == steps == config.env_steps(3)


def _hand_tree():
  """One tree (no B axis), K = 4, gamma = 1. The root: three living children with Q = 1 + v =
  2.4, 2.5, 2.6 and one fallen child (terminated, Q = r = 0.1), visits [1, 1, 1, 0], its own mean
  value 2.5; priors [0.1, 0.7, 0.1, 0.1]. Node 1 elsewhere in the tree: children Q -3, 5, 0, 0."""
  tree = jax.tree.map(lambda x: x[0], tree_lib.empty(1, 2, 4, 1, None))
  f = lambda *x: jnp.asarray(x, jnp.float32)
  return tree.replace(
    node_visits=jnp.asarray([4, 1], jnp.int32),
    node_value_sums=f(10.0, 1.0),
    parents=jnp.asarray([Tree.NO_PARENT, 0], jnp.int32),
    children_visits=jnp.asarray([[1, 1, 1, 0], [0, 0, 0, 0]], jnp.int32),
    children_value_sums=f([1.4, 1.5, 1.6, 0.0], [0, 0, 0, 0]),
    children_values=f([1.4, 1.5, 1.6, 0.0], [0, 0, 0, 0]),
    children_rewards=f([1.0, 1.0, 1.0, 0.1], [-3, 5, 0, 0]),
    children_discounts=f([1, 1, 1, 0], [1, 1, 1, 1]),
    children_done=jnp.asarray([[False, False, False, True], [False] * 4]),
    children_priors=f([0.1, 0.7, 0.1, 0.1], [0.25] * 4),
  )


def test_siblings_q_spans_a_nodes_living_children_where_minmax_squeezes_them():
  """q_transform="siblings" by hand: per node over its living children's Q and its own value.
  Whole-tree min-max (lo -3, hi 5) puts the root's living children at 0.675, 0.6875, 0.7, so at
  c_puct 0.5 the prior's favourite (child 1) wins; per node (lo 2.4, hi 2.6) they are 0, 0.5, 1,
  the fallen child -11.5, and the best child (2) wins."""
  tree, root = _hand_tree(), jnp.int32(0)
  q = tree_lib.qvalues(tree, root)
  np.testing.assert_allclose(q, [2.4, 2.5, 2.6, 0.1], rtol=1e-6)
  minmax = tree_lib.q_minmax(tree, tree_lib.EAGER)(root, q)
  np.testing.assert_allclose(minmax, [0.675, 0.6875, 0.7, 0.3875], rtol=1e-5)
  siblings = tree_lib.q_siblings(tree, tree_lib.EAGER)
  np.testing.assert_allclose(siblings(root, q), [0.0, 0.5, 1.0, -11.5], rtol=1e-5, atol=1e-5)
  # Node 1's own range, its value 1 inside it: (q + 3) / 8.
  q1 = tree_lib.qvalues(tree, jnp.int32(1))
  np.testing.assert_allclose(siblings(jnp.int32(1), q1), [0, 1, 0.375, 0.375], atol=1e-6)
  pick = lambda transform: int(
    jnp.argmax(tree_lib.puct_scores(tree, root, 0.5, tree_lib.EAGER, transform))
  )
  assert pick(tree_lib.q_minmax(tree, tree_lib.EAGER)) == 1
  assert pick(siblings) == 2
  # A node whose children all fell and that has no value yet: its own Q range.
  fallen = tree.replace(
    node_visits=tree.node_visits.at[1].set(0),
    children_discounts=tree.children_discounts.at[1].set(0),
  )
  np.testing.assert_allclose(
    tree_lib.q_siblings(fallen, tree_lib.EAGER)(jnp.int32(1), q1), [0, 1, 0.375, 0.375], atol=1e-6
  )


def test_every_named_variant_is_a_function():
  """SearchConfig's choices and the functions search.variant binds name the same variants."""
  assert tuple(search_lib.PRIOR_FNS) == search_config.PRIORS
  assert tuple(tree_lib.Q_TRANSFORM_FNS) == search_config.Q_TRANSFORMS
  for expand in search_config.EXPANDS:
    v = search_lib.variant(SearchConfig(expand=expand, q_transform="minmax", prior="uniform"))
    assert v.edges is (tree_lib.LAZY if expand == "lazy" else tree_lib.EAGER)
    assert v.q_transform is tree_lib.q_minmax and v.priors is search_lib.uniform_priors


def test_config_defaults_are_table_2_and_train():
  """Table 2's numbers, with the Q transform and sigma_TS that train (the base Config's search)."""
  c = SearchConfig()
  assert c == config_lib.BASE.search and (c.q_transform, c.sigma_target) == ("minmax", "bounded")
  assert dataclasses.replace(c, **search_config.PAPER_LITERAL).q_transform == "none"
  assert (c.num_simulations, c.num_actions, c.c_puct) == (32, 32, 3.0)
  assert (c.dirichlet_alpha, c.dirichlet_weight, c.discount, c.temperature) == (1.75, 0.5, 0.99, 5)
  assert (c.prior, c.expand, c.parallel_simulations, c.temperature_mode) == (
    "density",
    "all",
    1,
    "threshold",
  )
  assert hash(c) == hash(SearchConfig()) and c.num_nodes == 33


def test_lookahead_handles_zero_size_state_leaves():
  """An MJX state carries zero-size leaves (brax's contact arrays of a task without contacts):
  lookahead's reshape of the children must keep them, and give the same values."""
  env = envs.load("point")

  def padded_step(state, action):
    new = env.step(state.replace(core=state.core[0]), action)
    return new.replace(core=(new.core, state.core[1]))

  a = env.action_size
  policy = lambda obs: (0.3 * jnp.ones(obs.shape[:-1] + (a,)), jnp.ones(obs.shape[:-1] + (a,)))
  value = lambda obs: jnp.sum(obs, axis=-1)

  @jax.jit
  def both(key):  # one program (eagerly, each op would compile its own)
    roots = jax.vmap(env.reset)(jax.random.split(key, 6))
    states = jax.tree.map(lambda x: x.reshape((2, 3) + x.shape[1:]), roots)  # [B=2, M=3]
    padded = states.replace(core=(states.core, jnp.zeros((2, 3, 0, 4))))
    finite = jnp.ones((2, 3), bool)
    want = search_lib.lookahead_value(policy, env.step, value, 0.9, 2, states, finite)
    got = search_lib.lookahead_value(policy, padded_step, value, 0.9, 2, padded, finite)
    return want, got

  want, got = jax.device_get(both(jax.random.PRNGKey(0)))
  np.testing.assert_allclose(got, want, rtol=1e-6)
  assert got.shape == (2, 3)


@pytest.mark.parametrize("baseline", ["uniform", "priors"])
def test_target_baseline_is_mu_ts_less_the_baseline_mean_plus_the_policy_mean(baseline):
  """target_baseline: the same search, visits and sigma_TS; mu_TS less the children's mean under
  the baseline's weights (1/K, or the root's priors with their Dirichlet noise), plus the policy's
  mean at the root."""
  config = REFERENCE_CONFIGS["all-edges-density-noise"]
  roots = make_roots(5)
  plain = run(config, roots)
  centred = run(dataclasses.replace(config, target_baseline=baseline), roots)
  for field in ("visits", "children_actions", "priors", "std", "action", "action_index"):
    np.testing.assert_array_equal(getattr(plain, field), getattr(centred, field))
  a = np.asarray(plain.children_actions)  # [B, K, A]
  k = a.shape[1]
  b = np.asarray(plain.priors) if baseline == "priors" else np.full(a.shape[:2], 1.0 / k)
  policy_mean = THETA["gain"] * np.asarray(roots.obs)
  expected = plain.mean - np.sum(b[..., None] * a, 1) + policy_mean
  np.testing.assert_allclose(centred.mean, expected, rtol=1e-5, atol=1e-6)
  assert np.abs(centred.mean - plain.mean).max() > 1e-3  # not vacuous


def test_baselined_mean_keeps_the_target_and_drops_the_draws_scatter():
  """tree.baselined_mean on many draws a_k = mu + sigma eps_k and weights spread over the children
  as S = K = 16's visits are (the most visited child holds about a sixth), favouring those with
  the larger first action (an improvement direction) through a softmax: its average over draws
  is Eq. (3)'s (unbiased, with either baseline) and its scatter around that average smaller (by
  more than half with 1/K, which these weights follow more closely than the priors); with weights
  equal to the baseline's it is the policy's mean exactly."""
  rng = np.random.default_rng(0)
  n, k, a_dim = 20_000, 8, 2
  mu = np.array([0.3, -0.2], np.float32)
  eps = rng.standard_normal((n, k, a_dim)).astype(np.float32)
  actions = mu + 0.5 * eps
  w = np.exp(0.5 * eps[..., 0])
  w = (w / w.sum(-1, keepdims=True)).astype(np.float32)
  mu_ts = np.sum(w[..., None] * actions, 1)
  uniform = np.full((n, k), 1.0 / k, np.float32)
  density = np.exp(-0.5 * np.sum(eps**2, -1))
  density = (density / density.sum(-1, keepdims=True)).astype(np.float32)
  means = np.broadcast_to(mu, mu_ts.shape)
  for b, most in ((uniform, 0.5), (density, 0.8)):
    out = np.asarray(tree_lib.baselined_mean(mu_ts, actions, b, means))
    se = np.sqrt(mu_ts.var(0) / n + out.var(0) / n)
    np.testing.assert_array_less(np.abs(out.mean(0) - mu_ts.mean(0)), 4 * se)
    assert np.all(out.var(0) < most * mu_ts.var(0))
    exact = tree_lib.baselined_mean(np.sum(b[..., None] * actions, 1), actions, b, means)
    np.testing.assert_allclose(exact, means, atol=1e-5)
  assert mu_ts.mean(0)[0] - mu[0] > 0.1  # the weights carry a real improvement
  assert np.mean(w.max(-1)) < 0.3
