"""Losses and GAE against hand-worked numbers and a plain Python loop."""

import jax.numpy as jnp
import numpy as np
import pytest

from tpo_jax import losses, networks


def _gae_python(rewards, values, next_values, terminated, done, gamma, lam):
  T, B = rewards.shape
  adv = np.zeros((T, B))
  for b in range(B):
    running = 0.0
    for t in reversed(range(T)):
      delta = rewards[t, b] + gamma * (1 - terminated[t, b]) * next_values[t, b] - values[t, b]
      running = delta + gamma * lam * (1 - done[t, b]) * running
      adv[t, b] = running
  return adv


def test_gae_matches_python_loop():
  rng = np.random.default_rng(0)
  T, B = 13, 4
  rewards, values, next_values = (rng.normal(size=(T, B)) for _ in range(3))
  terminated = (rng.random((T, B)) < 0.1).astype(np.float32)
  truncated = ((rng.random((T, B)) < 0.1) & (terminated == 0)).astype(np.float32)
  done = np.maximum(terminated, truncated)
  adv, targets = losses.gae(
    *map(jnp.asarray, (rewards, values, next_values, terminated, done)), 0.99, 0.95
  )
  expected = _gae_python(rewards, values, next_values, terminated, done, 0.99, 0.95)
  np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(targets, expected + values, rtol=1e-5, atol=1e-5)


def test_gae_one_step_by_hand():
  # r=1, v=0.5, v'=2: δ = 1 + 0.9*2 - 0.5 = 2.3; terminated: δ = 1 - 0.5 = 0.5.
  one = lambda x: jnp.array([[x]], jnp.float32)
  adv, _ = losses.gae(one(1.0), one(0.5), one(2.0), one(0.0), one(1.0), 0.9, 0.5)
  assert float(adv[0, 0]) == pytest.approx(2.3)
  adv, _ = losses.gae(one(1.0), one(0.5), one(2.0), one(1.0), one(1.0), 0.9, 0.5)
  assert float(adv[0, 0]) == pytest.approx(0.5)


def test_clipped_value_error_by_hand():
  # old 0, new 1, target 2, ε=0.2: clipped V = 0.2 -> (1.8)^2 = 3.24 > (1)^2 -> 3.24.
  # old 0, new 0.1 (inside the clip), target 2 -> both are 1.9^2 = 3.61.
  e = losses.clipped_value_error(jnp.array([1.0, 0.1]), jnp.zeros(2), jnp.array([2.0, 2.0]), 0.2)
  np.testing.assert_allclose(e, [3.24, 3.61], rtol=1e-6)


def test_explained_variance_by_hand():
  targets = jnp.array([1.0, 2.0, 3.0, 4.0])  # variance 1.25
  np.testing.assert_allclose(losses.explained_variance(targets, targets), 1.0)
  np.testing.assert_allclose(losses.explained_variance(jnp.full(4, 2.5), targets), 0.0, atol=1e-7)
  # Residuals [1, -1, 1, -1]: variance 1, so 1 - 1 / 1.25 = 0.2.
  np.testing.assert_allclose(
    losses.explained_variance(targets - jnp.array([1.0, -1.0, 1.0, -1.0]), targets), 0.2, rtol=1e-6
  )
  # Masked samples do not count: the last one is garbage, the rest are perfect.
  values = jnp.array([1.0, 2.0, 3.0, 100.0])
  np.testing.assert_allclose(
    losses.explained_variance(values, targets, jnp.array([1.0, 1.0, 1.0, 0.0])), 1.0
  )
  assert float(losses.explained_variance(jnp.zeros(3), jnp.ones(3))) == 0.0  # constant targets


class _FixedPolicy:
  """A stand-in Networks object whose policy/value outputs are fixed arrays (params ignored)."""

  def __init__(self, mean, std, value):
    self.mean, self.std, self.v = mean, std, value

  def policy(self, params, obs):
    return self.mean, self.std

  def value(self, params, obs):
    return self.v


def test_ppo_loss_by_hand():
  # One sample, A=1, standard normal policy; action 0 -> log π = -0.5 log 2π.
  # old log π = log π - log 2 -> ratio τ = 2; advantage +1 (no normalisation):
  # surrogate = max(-2*1, -clip(2, .8, 1.2)*1) = -1.2.
  # value 1, old value 0, target 0: clipped 0.2 -> max(0.04, 1) = 1; c1 = 0.5 -> total -0.7.
  logp = -0.5 * np.log(2 * np.pi)
  nets = _FixedPolicy(jnp.zeros((1, 1)), jnp.ones((1, 1)), jnp.ones((1,)))
  batch = losses.PPOBatch(
    obs=jnp.zeros((1, 3)),
    action=jnp.zeros((1, 1)),
    log_prob=jnp.array([logp - np.log(2.0)]),
    value=jnp.zeros(1),
    advantage=jnp.ones(1),
    target=jnp.zeros(1),
  )
  loss, m = losses.ppo_loss(
    None, nets, batch, clip_eps=0.2, value_coef=0.5, normalize_advantages=False
  )
  assert float(m["ppo/policy_loss"]) == pytest.approx(-1.2, abs=1e-6)
  assert float(m["ppo/value_loss"]) == pytest.approx(1.0, abs=1e-6)
  assert float(loss) == pytest.approx(-0.7, abs=1e-6)
  # Negative advantage: τ=2, A=-1 -> max(2, 1.2) = 2 (the pessimistic bound is not clipped).
  batch = batch.replace(advantage=-jnp.ones(1))
  _, m = losses.ppo_loss(None, nets, batch, 0.2, 0.5, normalize_advantages=False)
  assert float(m["ppo/policy_loss"]) == pytest.approx(2.0, abs=1e-6)


def test_tpo_loss_by_hand():
  # μ_θ = (0, 0), σ_θ = (1, 1); μ_TS = (1, 2), σ_TS = (0.5, 2); c2 = 2.
  # Eq. 8: (1 + 4) + 2 * (0.25 + 1) = 7.5.   log-σ variant: 5 + 2 * 2 (log 2)^2 = 6.9218...
  mean, std = jnp.zeros((1, 2)), jnp.ones((1, 2))
  mu, sigma = jnp.array([[1.0, 2.0]]), jnp.array([[0.5, 2.0]])
  got = losses.tpo_policy_loss(mean, std, mu, sigma, 2.0, log_sigma=False)
  assert float(got[0]) == pytest.approx(7.5)
  got = losses.tpo_policy_loss(mean, std, mu, sigma, 2.0, log_sigma=True)
  assert float(got[0]) == pytest.approx(5 + 4 * np.log(2.0) ** 2, rel=1e-6)


def test_tpo_loss_ignores_empty_replay_slots():
  # Two samples, the second one invalid (weight 0) and huge: the loss is the first one's.
  nets = _FixedPolicy(jnp.zeros((2, 1)), jnp.ones((2, 1)), jnp.zeros((2,)))
  batch = losses.TPOBatch(
    obs=jnp.zeros((2, 1)),
    mu=jnp.array([[1.0], [100.0]]),
    sigma=jnp.ones((2, 1)),
    value=jnp.zeros(2),
    target=jnp.zeros(2),
    weight=jnp.array([1.0, 0.0]),
    action=jnp.zeros((2, 1)),
    log_prob=jnp.zeros(2),
    advantage=jnp.zeros(2),
    ppo_weight=jnp.zeros(2),
  )
  loss, m = losses.tpo_loss(None, nets, batch, 0.2, 0.5, 1.0, False)
  assert float(m["tpo/policy_loss"]) == pytest.approx(1.0)
  assert float(loss) == pytest.approx(1.0)
  assert "tpo/ppo_surrogate" not in m


def test_tpo_loss_ppo_term_by_hand():
  # Standard normal policy, played child 0: log π = -0.5 log 2π. Sample 0 (current rollout):
  # old log π = log π - log 2 -> τ = 2, A = +1 -> surrogate -1.2 (as in PPO's hand test).
  # Sample 1 is a replayed slot (ppo_weight 0) with a huge advantage: it must not count.
  # Eq. (8) part: μ_TS = 1 on sample 0 only (sample 1 matches): 1 / 2 over both valid samples.
  logp = -0.5 * np.log(2 * np.pi)
  nets = _FixedPolicy(jnp.zeros((2, 1)), jnp.ones((2, 1)), jnp.zeros((2,)))
  batch = losses.TPOBatch(
    obs=jnp.zeros((2, 1)),
    mu=jnp.array([[1.0], [0.0]]),
    sigma=jnp.ones((2, 1)),
    value=jnp.zeros(2),
    target=jnp.zeros(2),
    weight=jnp.ones(2),
    action=jnp.zeros((2, 1)),
    log_prob=jnp.array([logp - np.log(2.0), logp]),
    advantage=jnp.array([1.0, 1e6]),
    ppo_weight=jnp.array([1.0, 0.0]),
  )
  loss, m = losses.tpo_loss(
    None, nets, batch, 0.2, 0.5, 1.0, False, ppo_coef=0.5, normalize_advantages=False
  )
  assert float(m["tpo/policy_loss"]) == pytest.approx(0.5)
  assert float(m["tpo/ppo_surrogate"]) == pytest.approx(-1.2, abs=1e-6)
  assert float(loss) == pytest.approx(0.5 + 0.5 * -1.2, abs=1e-6)
  # Normalised over the weighted samples only: one sample's advantage normalises to 0.
  _, m = losses.tpo_loss(None, nets, batch, 0.2, 0.5, 1.0, False, ppo_coef=0.5)
  assert float(m["tpo/ppo_surrogate"]) == pytest.approx(0.0, abs=1e-6)


def test_network_shapes_and_init_std():
  nets = networks.make_networks(5, 3, (64, 64), init_std=0.5)
  import jax

  params = nets.init(jax.random.PRNGKey(0))
  obs = jnp.zeros((7, 5))
  mean, std = nets.policy(params, obs)
  assert mean.shape == (7, 3) and std.shape == (7, 3)
  assert nets.value(params, obs).shape == (7,)
  np.testing.assert_allclose(std, 0.5, atol=0.02)
  # Separate, 64-64 weights: no shared parameters between policy and value.
  shapes = jax.tree.map(lambda x: x.shape, params.policy["params"])
  assert [v["kernel"] for v in shapes["_MLP_0"].values()] == [(5, 64), (64, 64), (64, 6)]
