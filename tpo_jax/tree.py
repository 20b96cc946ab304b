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

The functions below work on one tree (no B axis); `search.py` vmaps them over the batch.

Letters: B envs, N nodes, K children per node, A action dims, P parallel simulations.
"""

from __future__ import annotations

from typing import Any, ClassVar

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


def qvalues(tree: Tree, node: jax.Array, lazy: bool) -> jax.Array:
  """Eq. (2) for the K children of `node`: Q(s, a_k) = r(s, a_k) + gamma_k * W(s, a_k) / N(s, a_k).

  gamma_k = gamma * (1 - terminated(s'_k)), so a terminal child is not bootstrapped. An unvisited
  child of a node expanded with expand="all" was stepped with its siblings, so v(s'_k) stands in
  for W/N: Q = r + gamma_k * v(s'_k) is defined before the first visit and does not jump at it.
  Under expand="lazy" an unvisited child has not been stepped; its Q is the parent's current mean
  value W(s) / N(s), the best guess of Q(s, a) for an a drawn from the policy.

  Returns: [K] float32.
  """
  visits = tree.children_visits[node]
  mean = tree.children_value_sums[node] / jnp.maximum(visits, 1)
  bootstrap = jnp.where(visits > 0, mean, tree.children_values[node])
  q = tree.children_rewards[node] + tree.children_discounts[node] * bootstrap
  if lazy:
    parent_value = tree.node_value_sums[node] / jnp.maximum(tree.node_visits[node], 1)
    q = jnp.where(visits > 0, q, parent_value)
  return q


def expandable(tree: Tree, node: jax.Array, lazy: bool) -> jax.Array:
  """[K] bool: entering the edge would create a node (or, lazily, step it for the first time)."""
  unexpanded = tree.children_index[node] == Tree.UNVISITED
  if lazy:
    return unexpanded & (tree.children_visits[node] == 0)
  return unexpanded & ~tree.children_done[node]


def puct_scores(
    tree: Tree, node: jax.Array, pending: jax.Array, c_puct: float, virtual_loss: float, lazy: bool
) -> jax.Array:
  """Q + U of Eq. (1) for the K children of `node`, with a virtual loss for pending simulations.

    U(s, a_k) = c_puct * pi(a_k|s) * sqrt(sum_b N(s, a_b)) / (1 + N(s, a_k))

  N(s) is the sum of the children's visits (AlphaZero's definition, and the normaliser of Eq. 3),
  so at a node's first selection U = 0 and the pick is argmax of the one-step lookahead Q.
  Ties go to the lowest index; the K children are i.i.d. samples, so that is an unbiased choice.

  `pending` [N, K] counts the simulations of the current round already routed through each edge
  (all zero with parallel_simulations = 1, where this is exactly Eq. 1). Each counts as
  `virtual_loss` extra visits that returned the node's worst child Q, and an expandable edge that
  is already pending is blocked (-inf) so that one round does not create the same node twice.

  Returns: [K] float32.
  """
  q = qvalues(tree, node, lazy)
  visits = tree.children_visits[node].astype(jnp.float32)
  virtual = virtual_loss * pending[node].astype(jnp.float32)
  total = visits + virtual
  worst = jnp.min(q)
  q = jnp.where(virtual > 0, (visits * q + virtual * worst) / jnp.where(virtual > 0, total, 1.0), q)
  u = c_puct * tree.children_priors[node] * jnp.sqrt(jnp.sum(total)) / (1.0 + total)
  blocked = (pending[node] > 0) & expandable(tree, node, lazy)
  return jnp.where(blocked, -jnp.inf, q + u)


def select(
    tree: Tree, pending: jax.Array, c_puct: float, virtual_loss: float, lazy: bool
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
  """Descends from the root by argmax(Q + U) until an edge without a node.

  Args:
    pending: [N, K] int32 edges taken by earlier simulations of this round.
  Returns:
    (pending with this path added, leaf node [], leaf edge [], collision []): the simulation ends
    on edge (node, edge); `collision` is true when every edge there was blocked, so the pick is an
    edge another simulation of this round already expands (the caller drops it).
  """

  def cond(carry):
    return ~carry[3]

  def body(carry):
    node, _, pending, _, _ = carry
    scores = puct_scores(tree, node, pending, c_puct, virtual_loss, lazy)
    action = jnp.argmax(scores).astype(jnp.int32)
    collision = scores[action] == -jnp.inf
    child = tree.children_index[node, action]
    pending = pending.at[node, action].add(1)
    is_leaf = child == Tree.UNVISITED
    return jnp.where(is_leaf, node, child), action, pending, is_leaf, collision

  init = (jnp.int32(Tree.ROOT_INDEX), jnp.int32(0), pending, jnp.bool_(False), jnp.bool_(False))
  node, action, pending, _, collision = jax.lax.while_loop(cond, body, init)
  return pending, node, action, collision


def set_edge(tree: Tree, node, action, reward, discount, value, done, apply) -> Tree:
  """Writes what stepping edge (node, action) revealed (expand="lazy"), if `apply`."""

  def put(x, v):
    return x.at[node, action].set(jnp.where(apply, v, x[node, action]))

  return tree.replace(
      children_rewards=put(tree.children_rewards, reward),
      children_discounts=put(tree.children_discounts, discount),
      children_values=put(tree.children_values, value),
      children_done=put(tree.children_done, done),
  )


def add_node(tree: Tree, index, parent, action, raw_value, expansion: Expansion, create) -> Tree:
  """Fills empty slot `index` with the child of edge (parent, action), if `create`.

  The creating simulation is the node's first visit: node_visits = 1, node_value_sums = v(s).
  `expansion` holds the node's K edges ([K, ...]); the backup then adds the visit to the path.
  The root is added with parent NO_PARENT.
  """

  def put(x, v):
    return x.at[index].set(jnp.where(create, v, x[index]))

  edge = (jnp.maximum(parent, 0), action)
  linked = create & (parent != Tree.NO_PARENT)
  link = tree.children_index.at[edge].set(jnp.where(linked, index, tree.children_index[edge]))
  return tree.replace(
      node_visits=put(tree.node_visits, 1),
      node_raw_values=put(tree.node_raw_values, raw_value),
      node_value_sums=put(tree.node_value_sums, raw_value),
      parents=put(tree.parents, parent),
      action_from_parent=put(tree.action_from_parent, action),
      children_index=link,
      children_actions=put(tree.children_actions, expansion.actions),
      children_priors=put(tree.children_priors, expansion.priors),
      children_rewards=put(tree.children_rewards, expansion.rewards),
      children_discounts=put(tree.children_discounts, expansion.discounts),
      children_values=put(tree.children_values, expansion.values),
      children_done=put(tree.children_done, expansion.done),
  )


def backup(tree: Tree, node, action, leaf_value, apply) -> Tree:
  """Backs one simulation up from its leaf edge (node, action) to the root, if `apply`.

  The leaf edge receives the value of its child, W += v(s'); every node on the path then receives
  its return G and passes G_parent = r + gamma_k * G up the edge it was reached by (Eq. 2):

    G_leaf_node = r(s, a) + gamma_a * v(s'),   W(parent, a_node) += G_node,   N += 1 on the way.
  """
  weight = apply.astype(jnp.int32)

  def add(x, index, v):
    return x.at[index].add(jnp.where(apply, v, jnp.zeros_like(v)))

  tree = tree.replace(
      children_visits=tree.children_visits.at[node, action].add(weight),
      children_value_sums=add(tree.children_value_sums, (node, action), leaf_value),
  )
  value = tree.children_rewards[node, action] + tree.children_discounts[node, action] * leaf_value

  def cond(carry):
    return carry[1] != Tree.NO_PARENT

  def body(carry):
    tree, node, value = carry
    parent = tree.parents[node]
    edge = (jnp.maximum(parent, 0), tree.action_from_parent[node])
    has_parent = parent != Tree.NO_PARENT
    tree = tree.replace(
        node_visits=tree.node_visits.at[node].add(weight),
        node_value_sums=add(tree.node_value_sums, node, value),
        children_visits=tree.children_visits.at[edge].add(weight * has_parent),
        children_value_sums=add(tree.children_value_sums, edge, jnp.where(has_parent, value, 0.0)),
    )
    value = tree.children_rewards[edge] + tree.children_discounts[edge] * value
    return tree, parent, value

  tree, _, _ = jax.lax.while_loop(cond, body, (tree, node, value))
  return tree


def root_statistics(tree: Tree) -> tuple[jax.Array, jax.Array]:
  """Eq. (3) and its spread, over the root's children ([..., A] each).

    mu_TS = sum_k N_k / N * a_k,   sigma_TS = sqrt(sum_k N_k / N * (a_k - mu_TS)^2),  N = sum_k N_k

  sigma_TS is the visit-weighted (population) standard deviation per action dimension.
  """
  visits = tree.children_visits[..., Tree.ROOT_INDEX, :].astype(jnp.float32)
  weights = visits / jnp.maximum(jnp.sum(visits, axis=-1, keepdims=True), 1.0)
  actions = tree.children_actions[..., Tree.ROOT_INDEX, :, :]
  mean = jnp.sum(weights[..., None] * actions, axis=-2)
  var = jnp.sum(weights[..., None] * jnp.square(actions - mean[..., None, :]), axis=-2)
  return mean, jnp.sqrt(var)
