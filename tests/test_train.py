"""The jitted train step on the tiny env: it learns, is traced once, and is deterministic."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpo_jax import config as config_lib
from tpo_jax import envs, train_step


def _point_config(**overrides):
  base = dict(num_envs=16, unroll_length=16, minibatch_size=64, num_epochs=4,
              total_steps=16 * 16 * 30, num_simulations=4, num_actions=4)
  return config_lib.make("point", overrides={**base, **overrides})


def _run(config, phases=("ppo",), iterations=None, seed=0):
  env = envs.load("point", config.episode_length)
  init_fn, step_fn = train_step.make_train_step(config, env, phases)
  state = jax.jit(init_fn)(jax.random.PRNGKey(seed))
  step_fn = jax.jit(step_fn)
  history = []
  for it in range(iterations or config.num_iterations):
    state, metrics = step_fn(state, jnp.asarray(it >= config.switch_iteration))
    history.append(jax.device_get(metrics))
  return state, history


def test_ppo_learns_the_point_env():
  # A random policy (std 1) scores about -20 per 50-step episode; the optimum is about -0.3.
  _, history = _run(_point_config())
  first, last = history[0]["train/return"], history[-1]["train/return"]
  assert first < -10.0
  assert last > -2.0, f"PPO only reached {last}"


def test_same_seed_same_metrics():
  c = _point_config(total_steps=16 * 16 * 3)
  _, a = _run(c)
  _, b = _run(c)
  for ma, mb in zip(a, b, strict=True):
    for k in ma:
      np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
  _, other = _run(c, seed=1)
  assert other[-1]["train/return"] != a[-1]["train/return"]


def test_train_step_is_traced_once():
  c = _point_config(total_steps=16 * 16 * 4)
  env = envs.load("point", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
  step_fn = jax.jit(chex.assert_max_traces(step_fn, n=1))
  state = jax.jit(init_fn)(jax.random.PRNGKey(0))
  for _ in range(4):
    state, _ = step_fn(state, jnp.asarray(False))
  chex.clear_trace_counter()


def test_seeds_vmap_in_one_program():
  c = _point_config(total_steps=16 * 16 * 2)
  env = envs.load("point", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
  keys = jax.random.split(jax.random.PRNGKey(0), 3)
  states = jax.jit(jax.vmap(init_fn))(keys)
  states, metrics = jax.jit(jax.vmap(step_fn, in_axes=(0, None)))(states, jnp.asarray(False))
  assert metrics["ppo/policy_loss"].shape == (3,)
  # Seed 0 of the vmapped run equals a run of that key alone.
  single = jax.jit(init_fn)(keys[0])
  single, m0 = jax.jit(step_fn)(single, jnp.asarray(False))
  np.testing.assert_allclose(metrics["ppo/policy_loss"][0], m0["ppo/policy_loss"], rtol=1e-5)


def test_phases_validated():
  c = _point_config()
  with pytest.raises(ValueError, match="phases"):
    train_step.make_train_step(c, envs.load("point"), ("sac",))
