"""The search tree: preallocated arrays for an MCTS over K sampled continuous actions per node.

A node is an env state; its K outgoing edges are actions sampled from the policy at that state.
As in the paper (§3.1) the statistics live on the edges: visits N(s, a_k), value sums W(s, a_k),
the reward r(s, a_k) and the bootstrap value v(s'_k) of the child. Node 0 is the root and the
node created by simulation t (0-based) is node t + 1, so S simulations need N = S + 1 nodes; a
simulation that creates no node (it ended on a terminal/truncated edge, or it was dropped as a
collision under parallel simulations) leaves its slot empty.

Conventions (checked by `tests/test_search.py`):
  * node_visits[j] = 1 + sum_k children_visits[j, k] for every node in the tree: the 1 is the
    evaluation that created it (the root's is its evaluation before the first simulation), so
    after S simulations node_visits[ROOT] = S + 1 and the root's children hold S visits.
  * A non-root node j with parent p = parents[j], reached by edge a = action_from_parent[j], has
    children_visits[p, a] == node_visits[j] and children_value_sums[p, a] == node_value_sums[j].
  * An edge whose child is terminal or truncated (children_done) never gets a node; its visits are
    counted on the edge only.

`qvalues`, `puct_scores`, `select` and `backup` work on one tree (no B axis) and are vmapped by
`search.py`; `add_nodes` and `set_edges` write a round's results into the batched tree. The
variants are functions that `search.py` binds once, as mctx binds its Q transform: the reading of
the edges per expansion variant (`EAGER`, `LAZY`) and the Q transform (`Q_TRANSFORM_FNS`).

Letters: B envs, N nodes, K children per node, A action dims, P parallel simulations.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Tree:
  """The state of a batch of searches. Per-tree functions see the same fields without the [B]."""

  node_visits: jax.Array  # [B, N] int32 simulations through the node, +1 for its creation
  node_raw_values: jax.Array  # [B, N] float32 v_phi(s) of the node's state
  node_value_sums: jax.Array  # [B, N] float32 v_phi(s) + sum of the returns backed up into it
  parents: jax.Array  # [B, N] int32 parent node, NO_PARENT for the root and empty slots
  action_from_parent: jax.Array  # [B, N] int32 index of the edge leading here, 0 if none
  children_index: jax.Array  # [B, N, K] int32 node the edge leads to, UNVISITED if none
  children_actions: jax.Array  # [B, N, K, A] float32 sampled action a_k (unsquashed)
  children_priors: jax.Array  # [B, N, K] float32 prior pi(a_k|s) normalised over K (+ noise)
  children_visits: jax.Array  # [B, N, K] int32 N(s, a_k)
  children_value_sums: jax.Array  # [B, N, K] float32 W(s, a_k): sum of values of the child
  children_rewards: jax.Array  # [B, N, K] float32 r(s, a_k)
  children_discounts: jax.Array  # [B, N, K] float32 gamma * (1 - terminated(s'_k))
  children_values: jax.Array  # [B, N, K] float32 v_phi(s'_k), 0 if terminated; bootstrap
  children_done: jax.Array  # [B, N, K] bool child terminated or truncated: never expanded
  # EnvState with leaves [B, N, K, ...] (children states, state_storage="edges") or
  # [B, N, ...] (node states, state_storage="nodes" and expand="lazy").
  states: Any

  ROOT_INDEX: ClassVar[int] = 0
  UNVISITED: ClassVar[int] = -1
  NO_PARENT: ClassVar[int] = -1

  @property
  def num_nodes(self) -> int:
    return self.children_index.shape[-2]

  @property
  def num_actions(self) -> int:
    return self.children_index.shape[-1]

  def node_values(self) -> jax.Array:
    """Mean value of each node, W(s) / N(s) ([..., N]); 0 for empty slots."""
    return self.node_value_sums / jnp.maximum(self.node_visits, 1)


@struct.dataclass
class Expansion:
  """The K edges of freshly created nodes (leading axes [...] = [B, P] in the search)."""

  actions: jax.Array  # [..., K, A] float32 sampled actions
  priors: jax.Array  # [..., K] float32
  rewards: jax.Array  # [..., K] float32 (zeros under expand="lazy": filled when entered)
  discounts: jax.Array  # [..., K] float32
  values: jax.Array  # [..., K] float32
  done: jax.Array  # [..., K] bool


def empty(batch_size: int, num_nodes: int, num_actions: int, action_size: int, states) -> Tree:
  """A tree with every slot empty; `states` is the preallocated state buffer."""
  b, n, k = batch_size, num_nodes, num_actions
  zeros = jnp.zeros((b, n, k), jnp.float32)
  return Tree(
    node_visits=jnp.zeros((b, n), jnp.int32),
    node_raw_values=jnp.zeros((b, n), jnp.float32),
    node_value_sums=jnp.zeros((b, n), jnp.float32),
    parents=jnp.full((b, n), Tree.NO_PARENT, jnp.int32),
    action_from_parent=jnp.zeros((b, n), jnp.int32),
    children_index=jnp.full((b, n, k), Tree.UNVISITED, jnp.int32),
    children_actions=jnp.zeros((b, n, k, action_size), jnp.float32),
    children_priors=zeros,
    children_visits=jnp.zeros((b, n, k), jnp.int32),
    children_value_sums=zeros,
    children_rewards=zeros,
    children_discounts=zeros,
    children_values=zeros,
    children_done=jnp.zeros((b, n, k), bool),
    states=states,
  )


# ------------------------------------------------------------------------------------------------
# Per-tree operations (no B axis).


def qvalues(tree: Tree, node: jax.Array) -> jax.Array:
  """Eq. (2) for the K children of `node`: Q(s, a_k) = r(s, a_k) + gamma_k * W(s, a_k) / N(s, a_k).

  gamma_k = gamma * (1 - terminated(s'_k)), so a terminal child is not bootstrapped. An unvisited
  child of a node expanded with expand="all" was stepped with its siblings, so v(s'_k) stands in
  for W/N: Q = r + gamma_k * v(s'_k) is defined before the first visit and does not jump at it.

  Returns: [K] float32.
  """
  visits = tree.children_visits[node]
  mean = tree.children_value_sums[node] / jnp.maximum(visits, 1)
  bootstrap = jnp.where(visits > 0, mean, tree.children_values[node])
  return tree.children_rewards[node] + tree.children_discounts[node] * bootstrap


def lazy_qvalues(tree: Tree, node: jax.Array) -> jax.Array:
  """`qvalues` under expand="lazy", where an unvisited child has not been stepped: its Q is the
  parent's current mean value W(s) / N(s), the best guess of Q(s, a) for an a drawn from the
  policy. Returns: [K] float32.
  """
  q = qvalues(tree, node)
  parent_value = tree.node_value_sums[node] / jnp.maximum(tree.node_visits[node], 1)
  return jnp.where(tree.children_visits[node] > 0, q, parent_value)


def known_edges(tree: Tree) -> jax.Array:
  """[N, K] bool: edges whose Q is known. expand="all" steps every child at its node's creation."""
  return jnp.broadcast_to((tree.node_visits > 0)[:, None], tree.children_visits.shape)


def lazy_known_edges(tree: Tree) -> jax.Array:
  """`known_edges` under expand="lazy": an edge is known once it was visited (stepped)."""
  return known_edges(tree) & (tree.children_visits > 0)


def expandable(tree: Tree, node: jax.Array) -> jax.Array:
  """[K] bool: entering the edge would create a node (it has none and its child is not done)."""
  return (tree.children_index[node] == Tree.UNVISITED) & ~tree.children_done[node]


def lazy_expandable(tree: Tree, node: jax.Array) -> jax.Array:
  """`expandable` under expand="lazy": entering the edge would step it for the first time."""
  return (tree.children_index[node] == Tree.UNVISITED) & (tree.children_visits[node] == 0)


class Edges(NamedTuple):
  """How an expansion variant reads a tree's edges; `search.py` binds one of `EAGER`, `LAZY`."""

  qvalues: Callable[[Tree, jax.Array], jax.Array]  # (tree, node) -> Q [K]
  known: Callable[[Tree], jax.Array]  # tree -> [N, K] bool, the edges Q transforms may read
  expandable: Callable[[Tree, jax.Array], jax.Array]  # (tree, node) -> [K] bool


EAGER = Edges(qvalues, known_edges, expandable)  # expand="all"
LAZY = Edges(lazy_qvalues, lazy_known_edges, lazy_expandable)  # expand="lazy"


def q_bounds(tree: Tree, known: Callable[[Tree], jax.Array]) -> tuple[jax.Array, jax.Array]:
  """MuZero's min-max statistics: the least and greatest Q (Eq. 2) over the `known` edges.

  Returns (lo [], hi []); (0, 0) for a tree without known edges.
  """
  visits = tree.children_visits
  mean = tree.children_value_sums / jnp.maximum(visits, 1)
  bootstrap = jnp.where(visits > 0, mean, tree.children_values)
  q = tree.children_rewards + tree.children_discounts * bootstrap  # [N, K]
  mask = known(tree)
  lo = jnp.min(jnp.where(mask, q, jnp.inf))
  hi = jnp.max(jnp.where(mask, q, -jnp.inf))
  empty = ~jnp.any(mask)
  return jnp.where(empty, 0.0, lo), jnp.where(empty, 0.0, hi)


# Q transforms (config.q_transform): (tree, edges) -> the map (node, Q [K]) -> [K] that PUCT
# applies to a node's Q before adding U. Bound once per descent (per tree), so whole-tree
# statistics cost one pass; a new transform is one more function here and its name in
# search_config.Q_TRANSFORMS.
QTransform = Callable[[Tree, Edges], Callable[[jax.Array, jax.Array], jax.Array]]


def _rescale(q: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
  return (q - lo) / jnp.maximum(hi - lo, 1e-8)


def q_identity(tree: Tree, edges: Edges) -> Callable[[jax.Array, jax.Array], jax.Array]:
  """Raw Q, as in the paper."""
  del tree, edges
  return lambda node, q: q


def q_minmax(tree: Tree, edges: Edges) -> Callable[[jax.Array, jax.Array], jax.Array]:
  """(q - lo) / (hi - lo) with the tree's `q_bounds` (in [0, 1] for known edges; MuZero), so
  that c_puct means the same whatever the reward scale."""
  lo, hi = q_bounds(tree, edges.known)
  return lambda node, q: _rescale(q, lo, hi)


def q_siblings(tree: Tree, edges: Edges) -> Callable[[jax.Array, jax.Array], jax.Array]:
  """(q - lo) / (hi - lo) per node, lo and hi the least and greatest of the node's own mean value
  W(s) / N(s) and the Q of its living known children (not terminated: gamma_k > 0). As mctx's
  `qtransform_by_parent_and_siblings`, with fallen children left out of the bounds.

  Under `q_minmax` one fallen child (Q = r, next to living siblings' r + gamma v) and every other
  node's Q set the scale, so the differences between a node's living children shrink against U;
  here they span the node's own range, and a fallen child falls below 0, still ranked last.
  """
  known, values = edges.known(tree), tree.node_values()

  def transform(node, q):
    living = known[node] & (tree.children_discounts[node] > 0)
    value = values[node]
    has_value = tree.node_visits[node] > 0
    lo = jnp.minimum(jnp.min(jnp.where(living, q, jnp.inf)), jnp.where(has_value, value, jnp.inf))
    hi = jnp.maximum(jnp.max(jnp.where(living, q, -jnp.inf)), jnp.where(has_value, value, -jnp.inf))
    empty = ~(jnp.any(living) | has_value)  # nothing to scale by: the node's own Q range
    lo = jnp.where(empty, jnp.min(q), lo)
    hi = jnp.where(empty, jnp.max(q), hi)
    return _rescale(q, lo, hi)

  return transform


Q_TRANSFORM_FNS: dict[str, QTransform] = {
  "none": q_identity,
  "minmax": q_minmax,
  "siblings": q_siblings,
}


def puct_scores(
  tree: Tree,
  node: jax.Array,
  c_puct: float,
  edges: Edges = EAGER,
  transform: Callable[[jax.Array, jax.Array], jax.Array] = lambda node, q: q,
  pending=None,
  virtual_loss: float = 0.0,
) -> jax.Array:
  """Q + U of Eq. (1) for the K children of `node`, with a virtual loss for pending simulations.

    U(s, a_k) = c_puct * pi(a_k|s) * sqrt(sum_b N(s, a_b)) / (1 + N(s, a_k))

  N(s) is the sum of the children's visits (AlphaZero's definition, and the normaliser of Eq. 3),
  so at a node's first selection U = 0 and the pick is argmax of the one-step lookahead Q.
  Ties go to the lowest index; the K children are i.i.d. samples, so that is an unbiased choice.

  `transform` (a Q transform's map (node, Q) -> Q, bound to this tree; the identity is raw Q, as
  in the paper) rescales Q before U is added.

  `pending` [N, K] (parallel simulations only; None is exactly Eq. 1) counts the simulations of
  the current round already routed through each edge. Each counts as `virtual_loss` extra visits
  that returned the node's worst child Q, and an expandable edge that is already pending is
  blocked (-inf), so that one round does not create the same node twice.

  Returns: [K] float32.
  """
  q = transform(node, edges.qvalues(tree, node))
  visits = tree.children_visits[node].astype(jnp.float32)
  if pending is None:
    return q + c_puct * tree.children_priors[node] * jnp.sqrt(jnp.sum(visits)) / (1.0 + visits)
  virtual = virtual_loss * pending[node].astype(jnp.float32)
  total = visits + virtual
  worst = jnp.min(q)
  q = jnp.where(virtual > 0, (visits * q + virtual * worst) / jnp.where(virtual > 0, total, 1.0), q)
  u = c_puct * tree.children_priors[node] * jnp.sqrt(jnp.sum(total)) / (1.0 + total)
  blocked = (pending[node] > 0) & edges.expandable(tree, node)
  return jnp.where(blocked, -jnp.inf, q + u)


def select(
  tree: Tree,
  c_puct: float,
  edges: Edges = EAGER,
  q_transform: QTransform = q_identity,
  pending=None,
  virtual_loss: float = 0.0,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """Descends from the root by argmax(Q + U) until an edge without a node.

  Args:
    edges: the expansion variant's reading of the tree (`EAGER` or `LAZY`).
    q_transform: applied to Q before U (its statistics taken once, before the descent).
    pending: None, or [N, K] int32 edges taken by earlier simulations of this round.
  Returns:
    (leaf node [], leaf edge [], collision [], pending with this path added): the simulation ends
    on edge (node, edge); `collision` is true when every edge there was blocked, so the pick is an
    edge another simulation of this round already expands (the caller drops it).
  """

  def cond(carry):
    return ~carry[2] & (carry[5] < tree.num_nodes)  # a path has at most N edges

  def body(carry):
    node, _, _, _, pending, depth = carry
    scores = puct_scores(tree, node, c_puct, edges, transform, pending, virtual_loss)
    action = jnp.argmax(scores).astype(jnp.int32)
    child = tree.children_index[node, action]
    is_leaf = child == Tree.UNVISITED
    collision = jnp.bool_(False)
    if pending is not None:
      collision = scores[action] == -jnp.inf
      pending = pending.at[node, action].add(1)
    return jnp.where(is_leaf, node, child), action, is_leaf, collision, pending, depth + 1

  transform = q_transform(tree, edges)
  root = jnp.int32(Tree.ROOT_INDEX)
  init = (root, jnp.int32(0), jnp.bool_(False), jnp.bool_(False), pending, jnp.int32(0))
  node, action, _, collision, pending, _ = jax.lax.while_loop(cond, body, init)
  return node, action, collision, pending


def backup(tree: Tree, node, action, leaf_value, apply) -> Tree:
  """Backs P simulations up from their leaf edges (node, action) ([P] each) to the root.

  Each leaf edge receives the value of its child, W += v(s'); then every edge and node on the way
  up receives the return G of the node below it (Eq. 2):

    W(s, a) += g,  N(s, a) += 1,  G(s) = r(s, a) + gamma_a * g,  W(s) += G(s),  N(s) += 1,

  and g <- G(s) for the parent's edge. All P paths walk up together; their updates are sums, so
  paths that share edges need no ordering. A simulation with `apply` false is dropped. Only the
  four updated arrays are carried by the loop (under vmap every carried array is re-selected on
  each iteration, and the states buffer can be large).
  """

  def cond(carry):
    return jnp.any(carry[4]) & (carry[5] < tree.num_nodes)  # a path has at most N edges

  def body(carry):
    (edge_visits, edge_sums, node_visits, node_sums), node, action, value, live, depth = carry
    ret = tree.children_rewards[node, action] + tree.children_discounts[node, action] * value
    stats = (
      edge_visits.at[node, action].add(live.astype(jnp.int32)),
      edge_sums.at[node, action].add(jnp.where(live, value, 0.0)),
      node_visits.at[node].add(live.astype(jnp.int32)),
      node_sums.at[node].add(jnp.where(live, ret, 0.0)),
    )
    parent = tree.parents[node]
    live = live & (parent != Tree.NO_PARENT)
    return stats, jnp.maximum(parent, 0), tree.action_from_parent[node], ret, live, depth + 1

  stats = (tree.children_visits, tree.children_value_sums, tree.node_visits, tree.node_value_sums)
  init = (stats, node, action, leaf_value, apply, jnp.int32(0))
  stats = jax.lax.while_loop(cond, body, init)[0]
  return tree.replace(
    children_visits=stats[0],
    children_value_sums=stats[1],
    node_visits=stats[2],
    node_value_sums=stats[3],
  )


# ------------------------------------------------------------------------------------------------
# Batched writes (leading B axis), used once per round of the search.


def add_nodes(tree: Tree, first, parent, action, raw_value, expansion: Expansion, create) -> Tree:
  """Fills the empty slots first..first+P-1 with the children of edges (parent, action).

  Args: parent, action, raw_value (v(s) of the new node), create: [B, P]; expansion [B, P, K, ...].
  Slot first + p receives simulation p's node if create[:, p]; the others stay empty (the root is
  added with parent NO_PARENT). The creating
  simulation is the node's first visit: node_visits = 1, node_value_sums = v(s); the backup then
  adds the visit to the path. The new rows are one contiguous block (a dynamic_update_slice); the
  edges are linked by one scatter that drops the simulations which create nothing.
  """
  num_nodes, k = tree.num_nodes, tree.num_actions
  b, p = parent.shape
  chex.assert_shape([parent, action, raw_value, create], (b, p))
  chex.assert_shape(expansion.actions, (b, p, k, tree.children_actions.shape[-1]))
  chex.assert_shape(
    [expansion.priors, expansion.rewards, expansion.discounts, expansion.values, expansion.done],
    (b, p, k),
  )

  def put(x, v, fill):
    mask = create.reshape(create.shape + (1,) * (v.ndim - create.ndim))
    v = jnp.where(mask, v, fill).astype(x.dtype)
    return jax.lax.dynamic_update_slice_in_dim(x, v, first, axis=1)

  index = first + jnp.arange(parent.shape[1], dtype=jnp.int32)[None]
  target = jnp.where(create & (parent != Tree.NO_PARENT), parent, num_nodes)  # else: dropped
  # Batched over trees (vmap), so each device scatters into its own envs' trees (see set_edges).
  link = jax.vmap(lambda x, t, a, i: x.at[t, a].set(i, mode="drop"))
  return tree.replace(
    node_visits=put(tree.node_visits, jnp.ones_like(parent), 0),
    node_raw_values=put(tree.node_raw_values, raw_value, 0.0),
    node_value_sums=put(tree.node_value_sums, raw_value, 0.0),
    parents=put(tree.parents, parent, Tree.NO_PARENT),
    action_from_parent=put(tree.action_from_parent, action, 0),
    children_index=link(tree.children_index, target, action, jnp.broadcast_to(index, parent.shape)),
    children_actions=put(tree.children_actions, expansion.actions, 0.0),
    children_priors=put(tree.children_priors, expansion.priors, 0.0),
    children_rewards=put(tree.children_rewards, expansion.rewards, 0.0),
    children_discounts=put(tree.children_discounts, expansion.discounts, 0.0),
    children_values=put(tree.children_values, expansion.values, 0.0),
    children_done=put(tree.children_done, expansion.done, False),
  )


def set_edges(tree: Tree, node, action, reward, discount, value, done, apply) -> Tree:
  """Writes what stepping edges (node, action) revealed (expand="lazy"); all args [B, P].

  The edges of one round are distinct wherever `apply` holds; the others are dropped.
  """
  target = jnp.where(apply, node, tree.num_nodes)  # else: dropped

  # A scatter batched over trees (vmap), not one indexed by an `arange(B)` row: with the env
  # batch split over devices (parallel.py), XLA then keeps each tree's scatter on its device
  # instead of all-gathering the indices.
  def put(x, v):
    one = lambda x, t, a, v: x.at[t, a].set(v, mode="drop")
    return jax.vmap(one)(x, target, action, v.astype(x.dtype))

  return tree.replace(
    children_rewards=put(tree.children_rewards, reward),
    children_discounts=put(tree.children_discounts, discount),
    children_values=put(tree.children_values, value),
    children_done=put(tree.children_done, done),
  )


def baselined_mean(
  mu_ts: jax.Array, actions: jax.Array, baseline_weights: jax.Array, policy_mean: jax.Array
) -> jax.Array:
  """Eq. (3)'s target with a control variate: mu_TS - sum_k b_k a_k + mu.  [..., A]

  The children a_k = mu + sigma eps_k are draws of the policy, so any weights b_k fixed before
  their values are known (1/K, or priors that depend on the draws only through |eps_k|) give
  E[sum_k b_k a_k] = mu: subtracting that sum and adding mu back leaves the target's expectation
  where it was and removes the scatter of the K draws themselves, which Eq. (8) would otherwise
  fit as if it were the search's signal. What is left is sum_k (w_k - b_k)(a_k - mu), the part of
  the visits that departs from the baseline; with w = b it is mu itself.

  mu_ts [..., A], actions [..., K, A], baseline_weights [..., K] (summing to 1), policy_mean
  [..., A].
  """
  chex.assert_equal_shape([mu_ts, policy_mean])
  chex.assert_equal_shape_prefix([actions, baseline_weights], baseline_weights.ndim)
  baseline = jnp.sum(baseline_weights[..., None] * actions, axis=-2)
  return mu_ts - baseline + policy_mean


def regularized_policy(
  q: jax.Array, priors: jax.Array, visits: jax.Array, c_puct: float, iterations: int = 32
) -> jax.Array:
  """The policy that PUCT's visit counts approximate (Grill et al. 2020, "Monte-Carlo tree search
  as regularized policy optimization"), over a node's K children:

    pi_bar = argmax_y  q . y - lambda_N KL(priors || y),   lambda_N = c_puct sqrt(N) / (K + N)

  whose solution is pi_bar_k = lambda_N priors_k / (alpha - q_k), with alpha the one value in
  [max_k(q_k + lambda_N priors_k), max_k q_k + lambda_N] that makes pi_bar sum to 1 (found by
  `iterations` bisection steps; the sum falls as alpha grows). Unlike the visits it is not
  quantised to S / K counts per child, and it reads every child's Q, visited or not.

  q, priors [..., K] (q in the units PUCT compares, e.g. min-max normalised); visits [..., K].
  Returns [..., K], summing to 1.
  """
  n = jnp.sum(visits.astype(jnp.float32), axis=-1, keepdims=True)
  k = q.shape[-1]
  lam = c_puct * jnp.sqrt(n) / (k + n)
  lam = jnp.maximum(lam, 1e-6)  # N = 0: the prior itself (alpha -> inf)
  lo = jnp.max(q + lam * priors, axis=-1, keepdims=True)
  hi = jnp.max(q, axis=-1, keepdims=True) + lam

  def policy(alpha):
    return lam * priors / jnp.maximum(alpha - q, 1e-12)

  def bisect(_, bounds):
    lo, hi = bounds
    mid = 0.5 * (lo + hi)
    above = jnp.sum(policy(mid), axis=-1, keepdims=True) > 1.0  # sum > 1: alpha too small
    return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

  lo, hi = jax.lax.fori_loop(0, iterations, bisect, (lo, hi))
  pi = policy(0.5 * (lo + hi))
  return pi / jnp.sum(pi, axis=-1, keepdims=True)


def softmax_weights(q: jax.Array, temperature: float) -> jax.Array:
  """MPPI's / CEM's weights over a node's K children from their Q alone, scale-free:

    w_k = exp(z_k / temperature) / sum_b exp(z_b / temperature),
    z_k = (Q_k - max Q) / s,  s = 1.4826 * median_k |Q_k - median Q|

  s is the children's spread by the median absolute deviation (the std for Gaussian Q), so one
  fallen child (Q = r, far below its living siblings) gets weight ~0 without flattening the
  others' differences as a std or min-max would. The children were drawn from the policy, so no
  prior multiplies them. Children with equal Q get 1/K each; since the weights are scale-free,
  tiny differences between Q weigh as much as large ones (the temperature is the only knob).
  q [..., K] -> [..., K].
  """
  centre = jnp.median(q, axis=-1, keepdims=True)
  spread = 1.4826 * jnp.median(jnp.abs(q - centre), axis=-1, keepdims=True)
  z = (q - jnp.max(q, axis=-1, keepdims=True)) / jnp.maximum(spread, 1e-6)
  return jax.nn.softmax(z / temperature, axis=-1)


def root_statistics(
  tree: Tree,
  sigma_target: str = "visits",
  clip: float | None = None,
  mean_weights: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
  """Eq. (3) and the spread target, over the root's children ([..., A] each).

    mu_TS = sum_k w_k a_k,  w_k = N_k / N,  N = sum_k N_k

  `mean_weights` [..., K] replaces w_k in mu_TS (e.g. `regularized_policy`); the spreads below
  keep the visits.

  With `clip`, a_k is the action the env played, clip(a_k, -clip, clip): a mean of samples
  beyond the box's edge (all equally good there) would otherwise pull the policy's mean out of
  the box, where no return reaches it.

  sigma_TS, by `sigma_target` (docs/fidelity.md measures them):
    "visits"    sqrt(sum_k w_k (a_k - mu_TS)^2): the visit-weighted (population) std, the
                literal reading of the paper; it is below the policy's std whenever the visits
                concentrate, so Eq. (8) shrinks sigma every iteration.
    "smoothed"  the same spread with weights (N_k + 1) / (N + K), as the visit distribution of
                google-research's `polish` TPO code: never concentrated on one child.
    "unbiased"  the visit-weighted variance corrected for the effective number of samples
                n = 1 / sum_k w_k^2 (Kish), times n / (n - 1), with n >= 2.
    "policy"    not computed here (NaN): the caller puts the acting policy's std, so Eq. (8) moves
                the mean alone and sigma stays where the PPO phase left it.
    "bounded"   "unbiased" here; the caller keeps it within 1 +- sigma_step of the acting
                policy's std (search.search), so sigma moves by at most that per iteration.
  """
  visits = tree.children_visits[..., Tree.ROOT_INDEX, :].astype(jnp.float32)
  weights = visits / jnp.maximum(jnp.sum(visits, axis=-1, keepdims=True), 1.0)
  actions = tree.children_actions[..., Tree.ROOT_INDEX, :, :]
  if clip is not None:
    actions = jnp.clip(actions, -clip, clip)
  w_mean = weights if mean_weights is None else mean_weights
  mean = jnp.sum(w_mean[..., None] * actions, axis=-2)
  if sigma_target == "smoothed":
    weights = (visits + 1.0) / jnp.sum(visits + 1.0, axis=-1, keepdims=True)
    spread_mean = jnp.sum(weights[..., None] * actions, axis=-2)
  else:  # the visits' own mean (mu_TS itself unless `mean_weights` is given)
    spread_mean = jnp.sum(weights[..., None] * actions, axis=-2)
  var = jnp.sum(weights[..., None] * jnp.square(actions - spread_mean[..., None, :]), axis=-2)
  if sigma_target in ("unbiased", "bounded"):
    n_eff = jnp.maximum(1.0 / jnp.maximum(jnp.sum(jnp.square(weights), axis=-1), 1e-12), 2.0)
    var = var * (n_eff / (n_eff - 1.0))[..., None]
  elif sigma_target == "policy":
    var = jnp.full_like(var, jnp.nan)
  return mean, jnp.sqrt(var)
