"""Numerical faults: a NaN env is reset alone; a NaN loss stops the run and keeps the last save."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpo_jax import checkpoint, envs, losses, normalizer, rollout, train
from tpo_jax import config as config_lib
from tpo_jax import run_dir as run_dir_lib


class _ExplodingPoint(envs.PointEnv):
  """Point env whose physics returns NaN (instead of terminating) once |p| leaves [-1.5, 1.5]."""

  def _step(self, core, ctrl):
    p, obs, reward, terminated = super()._step(core, ctrl)
    bad = jnp.any(jnp.abs(p) > 1.5)
    nan = jnp.where(bad, jnp.nan, 0.0)
    return p + nan, obs + nan, reward + nan, jnp.zeros((), bool)


def test_nonfinite_env_is_reset_alone_and_counted():
  env = _ExplodingPoint(episode_length=100)
  num_envs = 4
  state = jax.jit(lambda k: jax.vmap(env.reset)(jax.random.split(k, num_envs)))(
    jax.random.PRNGKey(0)
  )
  stats = jax.jit(lambda obs: normalizer.update(normalizer.init(2), obs))(state.obs)

  def act(key, obs, s):  # env 0 runs off to +inf; the others stay still
    push = jnp.zeros((num_envs, 2)).at[0].set(1.0)
    return push, {}

  out_state, episodes, tr, metrics = jax.jit(
    lambda s, e, k: rollout.rollout(env, act, lambda o: jnp.zeros(o.shape[:-1]), stats, s, e, k, 20)
  )(state, rollout.init_episode_stats(num_envs), jax.random.PRNGKey(1))
  assert int(metrics["rollout/nonfinite_resets"]) >= 1
  assert np.all(np.isfinite(tr.reward)) and np.all(np.isfinite(tr.obs))
  assert np.all(np.isfinite(out_state.obs))
  # Only env 0 ever ended an episode; the others ran on untouched.
  np.testing.assert_array_equal(np.asarray(tr.done)[:, 1:], 0.0)
  assert float(np.asarray(tr.terminated)[:, 0].sum()) >= 1


def test_search_stats_stay_finite_on_exploding_physics():
  from tpo_jax import networks, search

  env = _ExplodingPoint(episode_length=100)
  nets = networks.make_networks(2, 2)
  fn = search.make_search_fn(env, nets, search.SearchConfig(num_simulations=8, num_actions=4))

  @jax.jit
  def searched():  # the set-up inside the one program (eagerly, each op compiles its own)
    params = nets.init(jax.random.PRNGKey(0))
    root = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 3))
    root = root.replace(core=root.core.at[0].set(1.4), obs=root.obs.at[0].set(1.4))  # the edge
    return fn(params, normalizer.update(normalizer.init(2), root.obs), root, jax.random.PRNGKey(2))

  out = searched()
  for name in ("action", "mean", "std", "root_value", "children_q"):
    assert np.all(np.isfinite(getattr(out, name))), name


def _small(tmp_path, **kw):
  return config_lib.make(
    "point",
    overrides={
      "num_envs": 8,
      "unroll_length": 8,
      "minibatch_size": 32,
      "num_epochs": 1,
      "total_steps": 8 * 8 * 6,
      "num_evals": 0,
      "checkpoint_every": 1,
      "run_dir": str(tmp_path),
      **kw,
    },
  )


def test_nonfinite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
  c = _small(tmp_path, total_steps=8 * 8 * 3)
  owner = run_dir_lib.prepare(c, "r", resume=False)
  owner.release()
  run_dir = owner.run_dir
  train.train(c, run_dir, ("ppo",), progress=False)
  good = checkpoint.latest_complete(os.path.join(run_dir, "checkpoints"))
  assert good == 3

  real = losses.ppo_loss

  def poisoned(*args, **kwargs):
    loss, metrics = real(*args, **kwargs)
    return loss * jnp.nan, metrics

  monkeypatch.setattr(losses, "ppo_loss", poisoned)
  longer = _small(tmp_path, total_steps=8 * 8 * 6)
  with pytest.raises(train.NonFiniteError, match="non-finite .* at iteration 4; the last good"):
    train.train(longer, run_dir, ("ppo",), resume=True, progress=False)
  assert checkpoint.latest_complete(os.path.join(run_dir, "checkpoints")) == good
  raw, _ = checkpoint.restore_raw(run_dir)
  assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(raw["params"]))
