"""A plain NumPy/Python MCTS for the tests: one tree, one simulation at a time, objects and loops.

It follows docs/search.md line by line, written without any of the JAX search's array tricks
(no preallocated slots, no masks, no vmapped loops), in float64. To be comparable it consumes the
JAX search's random draws: the K actions of the node created by simulation t are read from slot
t + 1 of the JAX tree (slot 0 for the root), and the root's Dirichlet noise is given. Everything
else (priors, rewards, values, selection, backup, the decision) is recomputed here. Only
parallel_simulations = 1 (the paper's algorithm) is covered.
"""

from __future__ import annotations

import math

import numpy as np


class PointEnv:
  """NumPy twin of tpo_jax.envs.PointEnv; a state is (position [A], time)."""

  def __init__(self, action_size: int, episode_length: int, dt: float):
    self.action_size, self.episode_length, self.dt = action_size, episode_length, dt

  def step(self, state, action):
    position, time = state
    position = position + self.dt * np.clip(action, -1.0, 1.0)
    reward = -np.sum(np.square(position)) / self.action_size
    terminated = bool(np.any(np.abs(position) > 2.0))
    time = time + 1
    truncated = (time >= self.episode_length) and not terminated
    return (position, time), reward, terminated, truncated


class Node:
  def __init__(self, state, value, actions, priors):
    k = len(priors)
    self.state = state
    self.value = value  # v(s)
    self.visits = 1  # its creation counts once
    self.value_sum = value
    self.actions = actions  # [K, A]
    self.priors = priors  # [K]
    self.children: list[Node | None] = [None] * k
    self.edge_visits = np.zeros(k, np.int64)
    self.edge_sums = np.zeros(k)  # W(s, a_k)
    self.rewards = np.zeros(k)
    self.discounts = np.zeros(k)
    self.child_values = np.zeros(k)  # v(s'_k), 0 if terminal
    self.child_states: list = [None] * k
    self.done = np.zeros(k, bool)
    self.stepped = np.zeros(k, bool)


def priors_of(policy, obs, actions, kind):
  k = len(actions)
  if kind == "uniform":
    return np.full(k, 1.0 / k)
  mean, std = policy(obs)
  z = (actions - mean) / std
  log_prob = np.sum(-0.5 * z**2 - np.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)
  e = np.exp(log_prob - log_prob.max())
  return e / e.sum()


def q_values(node: Node, lazy: bool):
  q = np.empty(len(node.priors))
  for k in range(len(q)):
    n = node.edge_visits[k]
    if lazy and n == 0:
      q[k] = node.value_sum / node.visits  # parent's current mean value
    else:
      bootstrap = node.edge_sums[k] / n if n > 0 else node.child_values[k]
      q[k] = node.rewards[k] + node.discounts[k] * bootstrap
  return q


def transformed(node: Node, q, kind: str, lazy: bool):
  """The Q transforms the reference covers: none (raw, the paper) and siblings (per node, over
  its own mean value and its living stepped children's Q)."""
  if kind == "none":
    return q
  assert kind == "siblings", kind
  living = (node.stepped if lazy else np.ones(len(q), bool)) & (node.discounts > 0)
  bounds = [*q[living], node.value_sum / node.visits]
  lo, hi = min(bounds), max(bounds)
  return (q - lo) / max(hi - lo, 1e-8)


def puct(node: Node, c_puct: float, lazy: bool, q_transform: str = "none"):
  """Eq. (1) with N(s) = sum_k N(s, a_k); np.argmax breaks ties by the lowest index."""
  total = node.edge_visits.sum()
  u = c_puct * node.priors * math.sqrt(total) / (1.0 + node.edge_visits)
  return transformed(node, q_values(node, lazy), q_transform, lazy) + u


def run(env, policy, value, root_state, actions_by_slot, noise, config):
  """One search from `root_state`; returns a dict of the root's statistics and the decision."""
  lazy = config.expand == "lazy"
  gamma, w = config.discount, config.dirichlet_weight

  def obs(state):
    return state[0]

  def step_edge(node, k):
    child, reward, terminated, truncated = env.step(node.state, node.actions[k])
    node.child_states[k] = child
    node.rewards[k] = reward
    node.discounts[k] = 0.0 if terminated else gamma
    node.child_values[k] = 0.0 if terminated else value(obs(child))
    node.done[k] = terminated or truncated
    node.stepped[k] = True

  def make_node(state, value_estimate, slot):
    actions = np.asarray(actions_by_slot[slot], np.float64)
    priors = priors_of(policy, obs(state), actions, config.prior)
    node = Node(state, value_estimate, actions, priors)
    if not lazy:
      for k in range(len(actions)):
        step_edge(node, k)
    return node

  root = make_node(root_state, value(obs(root_state)), 0)
  root.priors = (1 - w) * root.priors + w * np.asarray(noise, np.float64)

  for sim in range(config.num_simulations):
    # Select.
    node, path = root, []
    while True:
      k = int(np.argmax(puct(node, config.c_puct, lazy, config.q_transform)))
      path.append((node, k))
      if node.children[k] is None:
        break
      node = node.children[k]
    # Expand and evaluate.
    if lazy and not node.stepped[k]:
      step_edge(node, k)
    leaf_value = node.child_values[k]
    if not node.done[k]:
      node.children[k] = make_node(node.child_states[k], leaf_value, sim + 1)
    # Back up: the leaf edge gets v(s'); each node on the path gets its return G.
    node.edge_visits[k] += 1
    node.edge_sums[k] += leaf_value
    g = node.rewards[k] + node.discounts[k] * leaf_value
    for depth in range(len(path) - 1, -1, -1):
      parent, a = path[depth]
      if depth < len(path) - 1:
        parent.edge_visits[a] += 1
        parent.edge_sums[a] += g
        g = parent.rewards[a] + parent.discounts[a] * g
      parent.visits += 1
      parent.value_sum += g

  visits = root.edge_visits
  q = q_values(root, lazy)
  scores = puct(root, config.c_puct, lazy, config.q_transform)
  index = int(np.argmax(np.where(visits == visits.max(), scores, -np.inf)))
  weights = visits / visits.sum()
  mean = weights @ root.actions
  std = np.sqrt(weights @ np.square(root.actions - mean))
  return {
    "visits": visits,
    "q": q,
    "index": index,
    "mean": mean,
    "std": std,
    "root_value": float(weights @ q),
    "root_visits": root.visits,
  }
