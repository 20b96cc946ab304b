"""Vectorised fixed-width MCTS over sampled continuous actions (paper §3.1), in pure JAX.

One decision for each of B environments: the root's K children are drawn from the policy, then S
simulations each select a leaf edge by PUCT (Eq. 1), expand the node it leads to by drawing K
actions from pi(.|s_leaf) and stepping all of them in one batched env call, and back the leaf's
value up the path (Eq. 2). The played action is the most visited root child; mu_TS (Eq. 3) and
sigma_TS are the visit-weighted mean and spread of the root's children, the targets of Eq. (8).

Every round of P simulations (P = 1 is the paper) calls the env exactly once on the whole batch,
unconditionally: B x P x K states with expand="all", B x P with expand="lazy" (state_storage=
"nodes" adds one B x P call that re-derives the leaves' states). Leaves that must not be expanded
(terminal, truncated, dropped) are stepped too and their results are masked, since under vmap a
`cond` would run both branches anyway. The root's expansion is one more B x K call. With
`lookahead=n` every call that steps new children is followed by n calls on the same states (n
steps of the policy's mean before the critic bootstraps them); `lookahead_at="root"` does so for
the root's children only. Selection and backup are vmapped
per tree (`tree.py`); the env and the networks see the whole batch. See docs/search.md for every
choice the paper leaves open.

Letters: B envs, S simulations, P parallel simulations, N = S + 1 nodes, K children per node,
A action dims, O observation size.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from tpo_jax import networks as networks_lib
from tpo_jax import normalizer
from tpo_jax import tree as tree_lib
from tpo_jax.envs import Env, EnvState
from tpo_jax.search_config import SearchConfig  # re-exported: search.SearchConfig
from tpo_jax.tree import Expansion, Tree

PolicyFn = Callable[[jax.Array], tuple[jax.Array, jax.Array]]  # obs [..., O] -> mean, std [..., A]
ValueFn = Callable[[jax.Array], jax.Array]  # obs [..., O] -> value [...]
StepFn = Callable[[EnvState, jax.Array], EnvState]  # one unbatched env step

__all__ = ["SearchConfig", "SearchOutput", "make_search_fn", "search"]


@struct.dataclass
class SearchOutput:
  """One decision per env, from the root's K children."""

  action: jax.Array  # [B, A] the played action (a sampled child, unsquashed; mu_TS if play_target)
  action_index: jax.Array  # [B] int32 the most visited child's index in 0..K-1
  mean: jax.Array  # [B, A] mu_TS of Eq. (3)
  std: jax.Array  # [B, A] sigma_TS, visit-weighted std per dimension
  root_value: jax.Array  # [B] sum_k N_k Q_k / sum_k N_k, the value of the tree policy
  raw_value: jax.Array  # [B] v_phi(s_root)
  visits: jax.Array  # [B, K] int32 N(s_root, a_k); sums to S (less any dropped collisions)
  children_actions: jax.Array  # [B, K, A]
  children_q: jax.Array  # [B, K] Q(s_root, a_k) of Eq. (2)
  priors: jax.Array  # [B, K] root priors, Dirichlet noise included
  dirichlet_noise: jax.Array  # [B, K] eta
  tree: Tree  # the whole tree (for tests and diagnostics; dropped by jit when unused)


def _step(step_fn: StepFn, states: EnvState, actions: jax.Array) -> EnvState:
  """The one env call: step_fn vmapped over both leading axes ([B, M, ...] -> [B, M, ...])."""
  return jax.vmap(jax.vmap(step_fn))(states, actions)


def _gather(tree_of_arrays, *indices):
  """x[b, i_bp, ...] for every leaf: indices [B, P] (or [B]) -> leaves [B, P, ...] (or [B, ...]).

  Batched over b (vmap), so the gather has b as a batch dimension: with the env batch split over
  devices (parallel.py) each device reads its own envs' rows and nothing moves. Indexing with an
  `arange(B)` row index instead makes XLA all-gather the indices and all-reduce the gathered
  values (env states included) in every simulation round (tests/test_parallel.py counts them).
  """
  take = lambda x, *index: x[index]
  return jax.tree.map(lambda x: jax.vmap(take)(x, *indices), tree_of_arrays)


def _write_block(buffer, block, start):
  """Writes block [B, P, ...] into buffer [B, N, ...] at nodes start..start+P-1."""
  return jax.tree.map(
    lambda x, y: jax.lax.dynamic_update_slice_in_dim(x, y.astype(x.dtype), start, axis=1),
    buffer,
    block,
  )


# ------------------------------------------------------------------------------------------------
# Variants. Each ablation of SearchConfig is a function, picked and bound once by `variant`
# (as mctx binds its Q transform): a new prior, expansion or Q transform is one more function.


def density_priors(mean: jax.Array, std: jax.Array, actions: jax.Array) -> jax.Array:
  """prior="density": softmax over the K samples of log pi(a_k|s). mean, std [..., A]."""
  log_prob = networks_lib.gaussian_log_prob(mean[..., None, :], std[..., None, :], actions)
  return jax.nn.softmax(log_prob, axis=-1)


def uniform_priors(mean: jax.Array, std: jax.Array, actions: jax.Array) -> jax.Array:
  """prior="uniform": 1/K for each of the K samples."""
  del mean, std
  return jnp.full(actions.shape[:-1], 1.0 / actions.shape[-2])


PRIOR_FNS = {"density": density_priors, "uniform": uniform_priors}
PriorFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class Fns(NamedTuple):
  """What the variants call, for one search: the bound sampler, the value, the env step."""

  sample: Callable  # (obs [..., O], noise [..., K, A]) -> (actions [..., K, A], priors [..., K])
  value: ValueFn
  step: StepFn
  discount: float
  leaf_value: Callable  # (states [B, ...], finite [B, ...]) -> the bootstrap value [B, ...]


class Variant(NamedTuple):
  """The functions one SearchConfig selects (`variant`)."""

  priors: PriorFn  # config.prior
  expand_root: Callable  # config.expand, config.state_storage: see _root_all / _root_lazy
  expand_leaf: Callable  # the same: see _leaf_all / _leaf_lazy
  edges: tree_lib.Edges  # config.expand: how the tree's edges read (tree.EAGER / tree.LAZY)
  q_transform: tree_lib.QTransform  # config.q_transform (tree.Q_TRANSFORM_FNS)


def _sample(policy_fn: PolicyFn, priors_fn: PriorFn, obs: jax.Array, noise: jax.Array):
  """K actions a_k = mean + std * noise_k from pi(.|s) for every state obs [..., O], and priors.

  Args: noise [..., K, A] normal draws (std `child_std_scale`, 1: the policy's own).
  Returns (actions [..., K, A], priors [..., K]).
  """
  mean, std = policy_fn(obs)  # [..., A]
  actions = mean[..., None, :] + std[..., None, :] * noise  # [..., K, A]
  return actions, priors_fn(mean, std, actions)


def _worst_finite(rewards: jax.Array, mask) -> jax.Array:
  """min over the last axis of the finite rewards where `mask`, 0 if there are none."""
  worst = jnp.min(jnp.where(mask & jnp.isfinite(rewards), rewards, jnp.inf), axis=-1)
  return jnp.where(jnp.isfinite(worst), worst, 0.0)


def _where(mask: jax.Array, new, old):
  """Leafwise where(mask, new, old), mask [L...] broadcast over each leaf's trailing axes."""
  expand = lambda x: jnp.reshape(mask, mask.shape + (1,) * (x.ndim - mask.ndim))
  return jax.tree.map(lambda n, o: jnp.where(expand(n), n, o), new, old)


def critic_value(value_fn: ValueFn, states: EnvState, finite: jax.Array) -> jax.Array:
  """lookahead=0: a stepped child's bootstrap is v(s') (non-finite observations read as 0)."""
  return value_fn(jnp.where(finite[..., None], states.obs, 0.0))


UNROLLED_LOOKAHEAD = 8  # lookahead horizons up to this are unrolled, longer ones loop


def lookahead_value(
  policy_fn: PolicyFn,
  fns_step: StepFn,
  value_fn: ValueFn,
  discount: float,
  steps: int,
  states: EnvState,
  finite: jax.Array,
) -> jax.Array:
  """lookahead=n: sum_{i<n} gamma^i r_{i+1} + gamma^n v(s_n) from each stepped child s, following
  the policy's mean for n steps (one batched env call each; states [B, ...] leaves).

  A rollout that ends (termination, time limit or non-finite physics) stops there: a terminated
  or non-finite one adds no bootstrap, a truncated one bootstraps from where it stopped, as GAE
  does. Non-finite children start from zeroed states; their value is masked by the caller.
  """
  lead = states.obs.shape[:-1]  # [B, ...]
  width = math.prod(lead[1:])  # explicit: an MJX state has zero-size leaves, where -1 fails
  flat = lambda x: x.reshape((lead[0], width) + x.shape[len(lead) :])
  state = jax.tree.map(flat, _where(finite, states, jax.tree.map(jnp.zeros_like, states)))
  alive = flat(finite) & (flat(states.done) == 0)
  boot = jnp.ones_like(alive)
  total = jnp.zeros(alive.shape)
  weight = jnp.ones(alive.shape)

  def one_step(_, carry):  # one counted env call per step
    state, alive, boot, total, weight = carry
    new = _step(fns_step, state, policy_fn(state.obs)[0])
    ok = jnp.isfinite(new.reward) & jnp.all(jnp.isfinite(new.obs), axis=-1)
    total = total + jnp.where(alive, weight * jnp.where(ok, new.reward, 0.0), 0.0)
    weight = jnp.where(alive, weight * discount, weight)
    stopped = alive & ((new.done > 0) | ~ok)
    boot = jnp.where(stopped, ok & (new.terminated == 0), boot)
    state = _where(alive & ok, new, state)  # [B, M, ...]
    return state, alive & ~stopped, boot, total, weight

  carry = (state, alive, boot, total, weight)
  if steps <= UNROLLED_LOOKAHEAD:  # a few steps: unrolled, as XLA fuses them best
    for i in range(steps):
      carry = one_step(i, carry)
  else:  # a long horizon (hopper's ~100 steps) compiles one step, not n
    carry = jax.lax.fori_loop(0, steps, one_step, carry)
  state, _, boot, total, weight = carry
  value = total + jnp.where(boot, weight * value_fn(state.obs), 0.0)
  return value.reshape(lead)


def _sanitize(children: EnvState, fns: Fns, worst: jax.Array):
  """(reward, discount, value, done) of stepped children, safe against broken physics.

  A child whose reward or observation is not finite (exploding physics) counts as terminated, with
  the reward `worst` (the worst finite reward of its siblings): never expanded, never preferred to
  a finite sibling, and no NaN reaches the statistics.
  """
  finite = jnp.isfinite(children.reward) & jnp.all(jnp.isfinite(children.obs), axis=-1)
  reward = jnp.where(finite, children.reward, worst)
  terminated = (children.terminated > 0) | ~finite
  value = jnp.where(terminated, 0.0, fns.leaf_value(children, finite))
  discount = jnp.where(terminated, 0.0, fns.discount)
  return reward, discount, value, terminated | (children.truncated > 0)


def _expand_all(fns: Fns, states: EnvState, noise):
  """Draws K actions at each state ([B, M]) and steps them all in one call ([B, M*K]).

  Returns the Expansion ([B, M, K]) and the children's states ([B, M, K, ...]).
  """
  b, m = states.obs.shape[:2]
  k = noise.shape[-2]
  actions, priors = fns.sample(states.obs, noise)
  repeated = jax.tree.map(lambda x: jnp.repeat(x, k, axis=1), states)
  flat = _step(fns.step, repeated, actions.reshape(b, m * k, -1))
  children = jax.tree.map(lambda x: x.reshape((b, m, k) + x.shape[2:]), flat)
  worst = _worst_finite(children.reward, True)[..., None]  # over the K siblings
  reward, discount, value, done = _sanitize(children, fns, worst)
  return Expansion(actions, priors, reward, discount, value, done), children


def _unstepped(fns: Fns, obs, noise) -> Expansion:
  """K sampled edges not stepped yet (expand="lazy"): rewards and values are filled on entry."""
  actions, priors = fns.sample(obs, noise)
  zeros = jnp.zeros(priors.shape)
  return Expansion(actions, priors, zeros, zeros, zeros, zeros > 0)


# expand_root(fns, states [B, 1], noise [B, 1, K, A]) -> (Expansion [B, 1, K], node 0's states).


def _root_all(fns: Fns, states: EnvState, noise, keep_children: bool):
  """expand="all": the root's K children stepped in one call; kept with state_storage="edges"."""
  expansion, children = _expand_all(fns, states, noise)
  return expansion, children if keep_children else states  # [B, 1, K, ...] or [B, 1, ...]


def _root_lazy(fns: Fns, states: EnvState, noise):
  """expand="lazy": the root's K actions, none stepped."""
  return _unstepped(fns, states.obs, noise), states


# expand_leaf(fns, tree, node, action, valid, noise [B, P, K, A]) -> (tree, Expansion [B, P, K],
# leaf value [B, P], create [B, P], the new nodes' states): one env call on the whole batch.


def _leaf_all(fns: Fns, tree: Tree, node, action, valid, noise, keep_children: bool):
  """expand="all": the leaf's child was stepped with its siblings; step its K children."""
  if keep_children:
    leaf = _gather(tree.states, node, action)
  else:  # Re-derive the leaf's state from its parent's: one more (B x P) env call.
    leaf = _step(fns.step, _gather(tree.states, node), _gather(tree.children_actions, node, action))
  expansion, children = _expand_all(fns, leaf, noise)
  leaf_value = _gather(tree.children_values, node, action)
  create = valid & ~_gather(tree.children_done, node, action)
  return tree, expansion, leaf_value, create, children if keep_children else leaf


def _leaf_lazy(fns: Fns, tree: Tree, node, action, valid, noise):
  """expand="lazy": step only the entered edge. A revisited terminal/truncated edge steps too
  (masked)."""
  leaf_action = _gather(tree.children_actions, node, action)  # [B, P, A]
  known_value = _gather(tree.children_values, node, action)
  child = _step(fns.step, _gather(tree.states, node), leaf_action)
  stepped = _gather(tree.children_visits, node) > 0  # [B, P, K] siblings stepped before
  worst = _worst_finite(_gather(tree.children_rewards, node), stepped)
  reward, discount, value, done = _sanitize(child, fns, worst)
  first_visit = valid & (_gather(tree.children_visits, node, action) == 0)
  tree = tree_lib.set_edges(tree, node, action, reward, discount, value, done, first_visit)
  leaf_value = jnp.where(first_visit, value, known_value)
  create = first_visit & ~done
  return tree, _unstepped(fns, child.obs, noise), leaf_value, create, child


def variant(config: SearchConfig) -> Variant:
  """The functions `config` selects, bound once."""
  keep = config.stores_children
  expansions = {
    "all": (
      functools.partial(_root_all, keep_children=keep),
      functools.partial(_leaf_all, keep_children=keep),
      tree_lib.EAGER,
    ),
    "lazy": (_root_lazy, _leaf_lazy, tree_lib.LAZY),
  }
  root, leaf, edges = expansions[config.expand]
  return Variant(
    PRIOR_FNS[config.prior], root, leaf, edges, tree_lib.Q_TRANSFORM_FNS[config.q_transform]
  )


# ------------------------------------------------------------------------------------------------
# The search.


def _select_round(tree: Tree, config: SearchConfig, v: Variant):
  """For one tree: P leaf edges, each selected with the previous ones pending. [P] each."""
  transform = v.q_transform(tree, v.edges)  # the tree's Q statistics, once per round
  select = functools.partial(
    tree_lib.select, c_puct=config.c_puct, edges=v.edges, q_transform=lambda *_: transform
  )
  if config.parallel_simulations == 1:
    node, action, collision, _ = select(tree)
    return node[None], action[None], collision[None]

  def body(pending, _):
    node, action, collision, pending = select(
      tree, pending=pending, virtual_loss=config.virtual_loss
    )
    return pending, (node, action, collision)

  pending = jnp.zeros(tree.children_index.shape, jnp.int32)
  _, leaves = jax.lax.scan(body, pending, None, length=config.parallel_simulations)
  return leaves


def _simulate(fns: Fns, gaussian, config: SearchConfig, v: Variant, rnd, tree: Tree):
  """One round of P simulations on every tree: select, step once, expand, back up.

  The round creates nodes first..first+P-1 and draws their actions from gaussian[first + p].
  """
  first = 1 + rnd * config.parallel_simulations
  noise = jnp.moveaxis(
    jax.lax.dynamic_slice_in_dim(gaussian, first, config.parallel_simulations), 0, 1
  )  # [B, P, K, A]
  node, action, collision = jax.vmap(functools.partial(_select_round, config=config, v=v))(tree)
  valid = ~collision  # [B, P]
  tree, expansion, leaf_value, create, new_states = v.expand_leaf(
    fns, tree, node, action, valid, noise
  )
  # Slots of simulations that create no node get states too; nothing ever reads them.
  tree = tree.replace(states=_write_block(tree.states, new_states, first))
  tree = tree_lib.add_nodes(tree, first, node, action, leaf_value, expansion, create)
  return jax.vmap(tree_lib.backup)(tree, node, action, leaf_value, valid)


def _init_tree(fns: Fns, root: EnvState, gaussian, key, config: SearchConfig, v: Variant):
  """A tree holding the root alone: K sampled children with Dirichlet noise on their priors.

  Returns (tree, eta [B, K]); eta is uniform when dirichlet_weight = 0.
  """
  batch_size, k = root.obs.shape[0], config.num_actions
  states = jax.tree.map(lambda x: x[:, None], root)  # [B, 1, ...]
  eps = gaussian[0][:, None]  # [B, 1, K, A]
  expansion, states = v.expand_root(fns, states, eps)
  w = config.dirichlet_weight
  if w > 0:
    alpha = jnp.full((k,), config.dirichlet_alpha)
    eta = jax.random.dirichlet(key, alpha, (batch_size,))  # [B, K]
    expansion = expansion.replace(priors=(1 - w) * expansion.priors + w * eta[:, None])
  else:  # No noise: skip the Gamma sampler, whose rejection loops are slow to compile.
    eta = jnp.full((batch_size, k), 1.0 / k)
  n = config.num_nodes
  buffer = jax.tree.map(lambda x: jnp.zeros((batch_size, n) + x.shape[2:], x.dtype), states)
  action_size = expansion.actions.shape[-1]
  tree = tree_lib.empty(batch_size, n, k, action_size, _write_block(buffer, states, 0))
  no_parent = jnp.full((batch_size, 1), Tree.NO_PARENT, jnp.int32)
  raw_value = fns.value(root.obs)[:, None]  # [B, 1]
  tree = tree_lib.add_nodes(
    tree, Tree.ROOT_INDEX, no_parent, no_parent * 0, raw_value, expansion, no_parent < 0
  )
  return tree, eta


def _decide(
  tree: Tree, root_time: jax.Array, key: jax.Array, config: SearchConfig, v: Variant | None = None
):
  """The played child: most visits, ties broken by Q + U; sampled while the temperature says so.

  threshold: sample k with probability N_k / N while the episode's time is < tau, else argmax.
  softmax:   sample k with probability N_k^(1/tau) / sum_b N_b^(1/tau).
  greedy:    argmax always.
  Returns (index [B], Q [B, K]).
  """
  v = variant(config) if v is None else v
  root = jnp.full(root_time.shape, Tree.ROOT_INDEX)
  q = jax.vmap(v.edges.qvalues)(tree, root)

  def puct(tree, node):
    transform = v.q_transform(tree, v.edges)
    return tree_lib.puct_scores(tree, node, config.c_puct, v.edges, transform)

  scores = jax.vmap(puct)(tree, root)
  visits = tree.children_visits[:, Tree.ROOT_INDEX]  # [B, K]
  most = visits == jnp.max(visits, axis=-1, keepdims=True)
  greedy = jnp.argmax(jnp.where(most, scores, -jnp.inf), axis=-1)
  if config.temperature_mode == "greedy" or config.temperature == 0:  # (softmax needs tau > 0)
    return greedy, q
  log_visits = jnp.log(visits.astype(jnp.float32))
  if config.temperature_mode == "softmax":
    return jax.random.categorical(key, log_visits / config.temperature), q
  sampled = jax.random.categorical(key, log_visits)
  return jnp.where(root_time < config.temperature, sampled, greedy), q


def search(
  policy_fn: PolicyFn,
  value_fn: ValueFn,
  step_fn: StepFn,
  root: EnvState,
  key: jax.Array,
  config: SearchConfig,
) -> SearchOutput:
  """Runs one search per env of the batch `root` ([B] leaves) and picks an action for each.

  Args:
    policy_fn: raw observations [..., O] -> (mean, std) [..., A] of the Gaussian pi(.|s).
    value_fn: raw observations [..., O] -> v(s) [...].
    step_fn: the unbatched `Env.step`; it is called once per round on the whole batch.
    root: EnvState with leaves [B, ...]; it should not be done (no auto-reset happens here).
    key: PRNG key.
    config: static settings.
  Returns:
    SearchOutput, shapes in its fields.
  """
  chex.assert_rank(root.obs, 2)
  key_actions, key_noise, key_decide = jax.random.split(key, 3)
  # Every Gaussian draw of the search at once, one [B, K, A] slab per node slot: one RNG call
  # instead of one per round (and the loop body is cheaper to compile).
  action_size = jax.eval_shape(policy_fn, root.obs)[0].shape[-1]
  shape = (config.num_nodes, root.obs.shape[0], config.num_actions, action_size)
  gaussian = jax.random.normal(key_actions, shape)  # [N, B, K, A]
  if config.child_std_scale != 1.0:  # children nearer the policy's mean (docs/search.md)
    gaussian = config.child_std_scale * gaussian
  if config.mean_child:  # a_0 = mean + std * 0: the policy's own choice is always a candidate
    gaussian = gaussian.at[:, :, 0, :].set(0.0)
  v = variant(config)
  critic = functools.partial(critic_value, value_fn)
  if config.lookahead:
    rolled = functools.partial(
      lookahead_value, policy_fn, step_fn, value_fn, config.discount, config.lookahead
    )
  else:
    rolled = critic
  sample = functools.partial(_sample, policy_fn, v.priors)
  # lookahead_at="root": the root's K children alone are valued by the rollout, deeper ones by
  # the critic (the decision's children are the ones Eq. 3 averages).
  deep = critic if config.lookahead_at == "root" else rolled
  fns = Fns(sample, value_fn, step_fn, config.discount, deep)
  tree, noise = _init_tree(fns._replace(leaf_value=rolled), root, gaussian, key_noise, config, v)
  simulate = functools.partial(_simulate, fns, gaussian, config, v)
  tree = jax.lax.fori_loop(0, config.num_rounds, simulate, tree)

  index, q = _decide(tree, root.time, key_decide, config, v)
  visits = tree.children_visits[:, Tree.ROOT_INDEX]
  weights = visits / jnp.maximum(jnp.sum(visits, axis=-1, keepdims=True), 1)
  clip = 1.0 if config.clip_targets else None
  mean_weights = None
  if config.mean_target == "regularized":  # in the units PUCT compared (the Q transform's)
    at_root = lambda t, q: v.q_transform(t, v.edges)(jnp.int32(Tree.ROOT_INDEX), q)
    q_puct = jax.vmap(at_root)(tree, q)
    priors = tree.children_priors[:, Tree.ROOT_INDEX]
    mean_weights = tree_lib.regularized_policy(q_puct, priors, visits, config.c_puct)
  elif config.mean_target == "softmax":  # raw Q: the weights are scale-free
    mean_weights = tree_lib.softmax_weights(q, config.q_temperature)
  mean, std = tree_lib.root_statistics(tree, config.sigma_target, clip, mean_weights)
  actions = tree.children_actions[:, Tree.ROOT_INDEX]  # [B, K, A]
  # The searching policy at the root (XLA drops it where no option below reads it).
  policy_mean, policy_std = policy_fn(root.obs)  # [B, A] each
  if config.target_baseline != "none":  # a control variate on mu_TS (tree.baselined_mean)
    if config.target_baseline == "priors":
      baseline_weights = tree.children_priors[:, Tree.ROOT_INDEX]
    else:
      baseline_weights = jnp.full(actions.shape[:-1], 1.0 / actions.shape[-2])
    mean = tree_lib.baselined_mean(mean, actions, baseline_weights, policy_mean)
  if config.mean_target == "policy":  # the control: no search in the mean's target
    mean = policy_mean
  if config.mean_step > 0:  # a trust region: mu_TS within mean_step stds of the policy's mean
    bound = config.mean_step * policy_std
    mean = policy_mean + jnp.clip(mean - policy_mean, -bound, bound)
  if config.clip_mean:  # the box's edge, not past it: no return reaches a mean beyond it
    mean = jnp.clip(mean, -1.0, 1.0)
  if config.sigma_target == "policy":  # sigma_TS := the std of the policy that searched
    std = policy_std
  elif config.sigma_target == "bounded":  # the visits' spread, a bounded step from that std
    step = config.sigma_step
    std = jnp.clip(std, (1.0 - step) * policy_std, (1.0 + step) * policy_std)
  played = mean if config.play_target else _gather(actions, index)
  output = SearchOutput(
    action=played,
    action_index=index.astype(jnp.int32),
    mean=mean,
    std=std,
    root_value=jnp.sum(weights * q, axis=-1),
    raw_value=tree.node_raw_values[:, Tree.ROOT_INDEX],
    visits=visits,
    children_actions=actions,
    children_q=q,
    priors=tree.children_priors[:, Tree.ROOT_INDEX],
    dirichlet_noise=noise,
    tree=tree,
  )
  chex.assert_shape(output.mean, root.obs.shape[:1] + actions.shape[-1:])
  return output


def make_search_fn(env: Env, networks: networks_lib.Networks, config: SearchConfig):
  """Binds `search` to an env and the networks (which see normalised observations).

  Returns search_fn(params, obs_stats, root [B], key, reward_scale=1.0) -> SearchOutput, pure and
  not jitted (jit it, or call it inside a jitted rollout). `reward_scale` multiplies every reward
  the search sees, so that with reward normalisation Q = r + gamma W/N is in the value network's
  units (the children's stored states keep the scaled reward; nothing else reads it).
  """

  def search_fn(
    params: networks_lib.Params,
    obs_stats: normalizer.RunningStats,
    root: EnvState,
    key: jax.Array,
    reward_scale: jax.Array | float = 1.0,
  ) -> SearchOutput:
    def policy_fn(obs):
      return networks.policy(params, normalizer.normalize(obs_stats, obs))

    def value_fn(obs):
      return networks.value(params, normalizer.normalize(obs_stats, obs))

    def step_fn(state, action):
      stepped = env.step(state, action)
      return stepped.replace(reward=stepped.reward * reward_scale)

    return search(policy_fn, value_fn, step_fn, root, key, config)

  return search_fn
