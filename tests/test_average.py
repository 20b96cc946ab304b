"""policy_average: a moving average of the parameters, kept beside them and evaluated, never read
by training; checkpoints with and without one restore into runs with and without one."""

import functools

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


DECAY = 0.75


@functools.cache
def _trajectories():
  """{policy_average: (config, final state, each iteration's parameters)} of the runs without and
  with an average: the formula test's, whose final states are also the checkpoints below."""
  configs = {0.0: _config(), DECAY: _config(policy_average=DECAY)}
  return {decay: (c, *_trajectory(c)) for decay, c in configs.items()}


def test_the_average_follows_its_formula_and_leaves_training_unchanged():
  decay = DECAY
  _, plain, plain_params = _trajectories()[0.0]
  _, kept, kept_params = _trajectories()[decay]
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


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  """{policy_average: (config, trained state, its checkpoints folder)}: the final states of the
  formula test's runs (both phases), saved once for the tests below (restoring reads a
  checkpoint and never writes it)."""
  out = {}
  for decay, (config, state, _) in _trajectories().items():
    env = envs.load("point", config.episode_length)
    folder = tmp_path_factory.mktemp(f"saved-{decay}")
    out[decay] = (config, state, _save(folder, config, state, env))
  return out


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


@pytest.mark.parametrize("saved_with", [0.0, DECAY])
@pytest.mark.parametrize("run_with", [0.0, 0.9])
def test_checkpoints_with_and_without_an_average_restore_into_either_run(
  saved, saved_with, run_with
):
  _, state, source = saved[saved_with]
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


def test_load_agent_gives_the_average_where_the_checkpoint_keeps_one(saved):
  import os

  from tpo_jax import agent

  _, state, kept = saved[DECAY]
  kept = os.path.dirname(kept)  # the run folder of its checkpoints
  averaged = agent.load_agent(kept, averaged=True)
  trained = agent.load_agent(kept)
  for a, b in zip(jax.tree.leaves(averaged.params), jax.tree.leaves(state.average), strict=True):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(jax.tree.leaves(trained.params), jax.tree.leaves(state.params), strict=True):
    np.testing.assert_array_equal(a, b)
  plain, _, none = saved[0.0]
  assert plain == _config()  # a run without the option
  with pytest.raises(checkpoint.CheckpointError, match="keeps no parameter average"):
    agent.load_agent(os.path.dirname(none), averaged=True)
