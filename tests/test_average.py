"""policy_average: a moving average of the parameters, kept beside them and evaluated, never read
by training; checkpoints with and without one restore into runs with and without one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpo_jax import checkpoint, envs, parallel, train, train_step
from tpo_jax import config as config_lib

# The fields of a TrainState saved before `average` existed (the committed tests/data checkpoints).
OLD_LAYOUT = (
  "params",
  "opt_state",
  "obs_stats",
  "reward_stats",
  "env_state",
  "episodes",
  "replay",
  "key",
  "iteration",
  "env_steps",
)


def _config(**overrides):
  base = dict(
    num_envs=8,
    unroll_length=8,
    minibatch_size=32,
    num_epochs=2,
    total_steps=8 * 8 * 4,
    switch_ratio=0.5,
    num_simulations=4,
    num_actions=4,
    num_eval_envs=4,
  )
  return config_lib.make("point", overrides={**base, **overrides})


def _trajectory(config):
  """Both phases, one iteration at a time: the final state and each iteration's parameters."""
  env = envs.load("point", config.episode_length)
  init_fn, step_fn = train_step.make_train_step(config, env, ("ppo", "tpo"))
  state = jax.jit(init_fn)(jax.random.PRNGKey(0))
  step_fn = jax.jit(step_fn)
  params = [state.params]
  for it in range(config.num_iterations):
    state, _ = step_fn(state, jnp.asarray(it >= config.switch_iteration))
    params.append(state.params)
  return state, params


def test_the_average_follows_its_formula_and_leaves_training_unchanged():
  decay = 0.75
  plain, plain_params = _trajectory(_config())
  kept, kept_params = _trajectory(_config(policy_average=decay))
  assert plain.average is None
  for a, b in zip(jax.tree.leaves(plain_params), jax.tree.leaves(kept_params), strict=True):
    np.testing.assert_array_equal(a, b)  # bit for bit, through both phases
  # average_0 = params_0; average_i = decay * average_{i-1} + (1 - decay) * params_i.
  want = kept_params[0]
  for p in kept_params[1:]:
    want = jax.tree.map(lambda a, x: decay * a + (1 - decay) * x, want, p)
  for a, b in zip(jax.tree.leaves(kept.average), jax.tree.leaves(want), strict=True):
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)
  last = jax.tree.leaves(kept.params)[0]
  assert not np.allclose(jax.tree.leaves(kept.average)[0], last)  # it lags the parameters


def test_policy_average_must_be_below_one():
  with pytest.raises(config_lib.ConfigError, match="policy_average"):
    _config(policy_average=1.0)


def test_the_evaluator_scores_the_average_on_the_same_episodes():
  c = _config(policy_average=0.5)
  env = envs.load("point", c.episode_length)
  init_fn, _ = train_step.make_train_step(c, env, ("ppo",))
  state = jax.jit(init_fn)(jax.random.PRNGKey(0))
  evaluate = train._make_evaluator(c, env)
  same = jax.device_get(evaluate(state))  # the average starts at the parameters
  assert same["eval_avg/return"] == same["eval/return"]
  assert set(same) == {"eval/return", "eval/return_std", "eval/episode_length"} | {
    "eval_avg/return",
    "eval_avg/return_std",
    "eval_avg/episode_length",
  }
  moved = state.replace(average=jax.tree.map(lambda x: x + 0.5, state.params))
  other = jax.device_get(evaluate(moved))
  assert other["eval/return"] == same["eval/return"]
  assert other["eval_avg/return"] != same["eval_avg/return"]
  plain = train._make_evaluator(_config(), env)(state.replace(average=None))
  assert "eval_avg/return" not in plain


def _trained(config, steps=2):
  env = envs.load("point", config.episode_length)
  init_fn, step_fn = train_step.make_train_step(config, env, ("ppo",))
  state = jax.jit(init_fn)(jax.random.PRNGKey(0))
  for _ in range(steps):
    state, _ = jax.jit(step_fn)(state, jnp.asarray(False))
  return env, state


def _save(tmp_path, config, state, env):
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {**train._expected_meta(config, env), "config": config.to_dict()})
  ck.close()
  return str(tmp_path / "checkpoints")


def _restored(config, source):
  env = envs.load("point", config.episode_length)
  mesh = parallel.make_mesh(parallel.resolve_num_devices(config))
  state, _ = train._build(
    config, env, ("ppo", "tpo"), mesh, source, train._expected_meta(config, env)
  )
  return state


@pytest.mark.parametrize("saved_with", [0.0, 0.9])
@pytest.mark.parametrize("run_with", [0.0, 0.9])
def test_checkpoints_with_and_without_an_average_restore_into_either_run(
  tmp_path, saved_with, run_with
):
  saved_config = _config(policy_average=saved_with)
  env, state = _trained(saved_config)
  source = _save(tmp_path, saved_config, state, env)
  raw, _ = checkpoint.restore_raw(source)
  # Off, a checkpoint has the layout of one saved before the option existed (tests/data/*).
  assert set(raw) == set(OLD_LAYOUT) | ({"average"} if saved_with > 0 else set())
  restored = _restored(_config(policy_average=run_with), source)
  for a, b in zip(jax.tree.leaves(restored.params), jax.tree.leaves(state.params), strict=True):
    np.testing.assert_array_equal(a, b)
  if run_with == 0:
    assert restored.average is None
  else:  # the saved average where there is one, else it starts at the restored parameters
    want = state.average if saved_with > 0 else state.params
    for a, b in zip(jax.tree.leaves(restored.average), jax.tree.leaves(want), strict=True):
      np.testing.assert_array_equal(a, b)


def test_load_agent_gives_the_average_where_the_checkpoint_keeps_one(tmp_path):
  from tpo_jax import agent

  c = _config(policy_average=0.9)
  env, state = _trained(c)
  _save(tmp_path / "kept", c, state, env)
  averaged = agent.load_agent(str(tmp_path / "kept"), averaged=True)
  trained = agent.load_agent(str(tmp_path / "kept"))
  for a, b in zip(jax.tree.leaves(averaged.params), jax.tree.leaves(state.average), strict=True):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(jax.tree.leaves(trained.params), jax.tree.leaves(state.params), strict=True):
    np.testing.assert_array_equal(a, b)
  plain = _config()
  env, state = _trained(plain)
  _save(tmp_path / "none", plain, state, env)
  with pytest.raises(checkpoint.CheckpointError, match="keeps no parameter average"):
    agent.load_agent(str(tmp_path / "none"), averaged=True)
