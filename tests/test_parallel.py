"""Data parallelism: a 4-device run equals a 1-device run of the same global batch, checkpoints
move across device counts, and bad device counts fail with one clear line.

The multi-device checks need 4 CPU devices, which XLA only makes when
XLA_FLAGS=--xla_force_host_platform_device_count=4 is set before jax starts; this pytest process
has jax running already, so they run in a subprocess: this file run as a script (`_worker`).
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from tpo_jax import config as config_lib
from tpo_jax import envs, parallel, train_step

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUM_DEVICES = 4
# Both phases, episodes that end (and auto-reset) inside the run, P = 2 parallel simulations.
# 4 iterations of 8 envs x 8 steps: 2 PPO, then 2 TPO.
SMALL = dict(num_envs=8, unroll_length=8, minibatch_size=32, num_epochs=1, total_steps=8 * 8 * 4,
             switch_ratio=0.5, num_simulations=4, num_actions=4, parallel_simulations=2,
             episode_length=8, num_evals=1, num_eval_envs=2, checkpoint_every=1)


def _config(**overrides):
  return config_lib.make("point", overrides={**SMALL, **overrides})


# ------------------------------------------------------------------------------------------------
# In process (one CPU device): validation and the sharding layout, nothing compiled.


def test_num_envs_not_divisible_by_the_devices_is_one_clear_line():
  with pytest.raises(config_lib.ConfigError, match="num_envs 6 must be divisible by the number "
                                                   "of devices 4.*try num_envs 8"):
    parallel.check_divisible(6, 4)
  parallel.check_divisible(8, 4)
  with pytest.raises(config_lib.ConfigError, match="num_envs 6 must be divisible by num_devices 4"):
    _config(num_envs=6, minibatch_size=16, num_devices=4)
  with pytest.raises(config_lib.ConfigError, match="num_devices must be >= 0"):
    _config(num_devices=-1)


def test_more_devices_than_there_are_is_refused():
  have = jax.device_count()
  with pytest.raises(config_lib.ConfigError, match=f"more than the {have} cpu device"):
    parallel.resolve_num_devices(_config(num_devices=8 * have))
  assert parallel.resolve_num_devices(_config(num_devices=0)) == have  # 0: all of them


@pytest.mark.parametrize("num_seeds", [1, 2])
def test_env_batch_leaves_are_split_and_the_rest_replicated(num_seeds):
  c = _config()
  env = envs.load("point", c.episode_length)
  init_fn, _ = train_step.make_train_step(c, env)
  key = jax.random.PRNGKey(0)
  if num_seeds > 1:
    init_fn, key = jax.vmap(init_fn), jax.random.split(key, num_seeds)
  abstract = jax.eval_shape(init_fn, key)
  shardings = parallel.state_shardings(abstract, parallel.make_mesh(1))
  lead = (None,) * (num_seeds > 1)  # the seeds axis is never split
  spec = lambda tree: {tuple(s.spec) for s in jax.tree.leaves(tree)}
  assert spec(shardings.env_state) == {lead + ("data",)}
  assert spec((shardings.episodes.running_return, shardings.episodes.running_length)) == {
      lead + ("data",)}
  assert spec(shardings.replay.obs) == {lead + (None, None, "data")}
  assert spec(shardings.replay.mu) == {lead + (None, None, "data")}
  replicated = (shardings.params, shardings.opt_state, shardings.obs_stats, shardings.key,
                shardings.episodes.recent_returns, shardings.episodes.num_finished,
                shardings.replay.valid, shardings.replay.cursor, shardings.iteration)
  assert spec(replicated) == {()}
  assert jax.tree.structure(shardings) == jax.tree.structure(abstract)


# ------------------------------------------------------------------------------------------------
# Four CPU devices, in a subprocess.


def _worker(out_dir: str) -> dict:
  """Trains on 4 devices and on 1, restores across device counts; returns what the test checks."""
  jax.config.update("jax_compilation_cache_dir", os.path.join(ROOT, ".cache", "jax-tests"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
  from tpo_jax import checkpoint, train

  assert jax.device_count() == NUM_DEVICES, jax.devices()
  env = envs.load("point", SMALL["episode_length"])
  key = jax.random.PRNGKey(0)

  def restore_onto(path, num_devices):
    """The checkpoint at `path` restored onto a mesh of `num_devices`, and that mesh's layout."""
    c = _config(num_devices=num_devices)
    init_fn, step_fn = train_step.make_train_step(c, env)
    init_fn, _, shardings = parallel.jit_train_step(
        init_fn, step_fn, key, parallel.make_mesh(num_devices))
    state, _ = checkpoint.restore(path, init_fn(key), train._expected_meta(c, env))
    return state, shardings

  finals = {}
  for n in (NUM_DEVICES, 1):  # the same global batch of 8 envs: 2 per device, or 8 on one
    run_dir = os.path.join(out_dir, f"devices{n}")
    os.makedirs(run_dir)
    finals[n] = train.train(_config(num_devices=n), run_dir, progress=False)
  # A run restored from the 4-device run's checkpoint 3 onto 2 devices plays the last iteration.
  resumed_dir = os.path.join(out_dir, "resumed2")
  os.makedirs(resumed_dir)
  train.train(_config(num_devices=2), resumed_dir, progress=False,
              restore=os.path.join(out_dir, f"devices{NUM_DEVICES}", "checkpoints", "3"))

  four, _ = restore_onto(os.path.join(out_dir, f"devices{NUM_DEVICES}"), 1)
  one, _ = restore_onto(os.path.join(out_dir, "devices1"), 1)
  resumed, _ = restore_onto(resumed_dir, 1)
  four_on_two, shardings_two = restore_onto(os.path.join(out_dir, f"devices{NUM_DEVICES}"), 2)

  def worst(a_tree, b_tree):
    """Largest |a - b| / (atol + rtol |b|) over float leaves; -1 if an exact leaf differs."""
    score = 0.0
    for a, b in zip(jax.tree.leaves(a_tree), jax.tree.leaves(b_tree), strict=True):
      a, b = np.asarray(jax.device_get(a)), np.asarray(jax.device_get(b))
      if a.shape != b.shape:
        return -1.0
      if a.dtype.kind == "f":
        finite = np.isfinite(b)
        if not np.array_equal(finite, np.isfinite(a)):
          return -1.0
        err = np.abs(a - b)[finite] / (1e-5 + 1e-4 * np.abs(b)[finite])
        score = max(score, float(np.max(err, initial=0.0)))
      elif not np.array_equal(a, b):
        return -1.0
    return score

  layout = [(str(s.sharding.spec), len(s.sharding.device_set), str(w.spec))
            for s, w in zip(jax.tree.leaves(four_on_two), jax.tree.leaves(shardings_two),
                            strict=True)]
  return {
      "params_4_vs_1": worst(four.params, one.params),
      "state_4_vs_1": worst(four, one),
      "eval_4_vs_1": [finals[NUM_DEVICES]["eval/return"], finals[1]["eval/return"]],
      "resumed_on_2_vs_4": worst(resumed, four),
      "reshard_2_vs_1_exact": all(np.array_equal(jax.device_get(a), jax.device_get(b))
                                  for a, b in zip(jax.tree.leaves(four_on_two),
                                                  jax.tree.leaves(four), strict=True)),
      "layout_on_2": sorted(set(layout)),
      "iterations": int(four.iteration),
  }


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
  out_dir = tmp_path_factory.mktemp("parallel")
  flags = os.environ.get("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
  env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu",
         "XLA_FLAGS": f"{flags} --xla_force_host_platform_device_count={NUM_DEVICES}",
         "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
  done = subprocess.run([sys.executable, os.path.abspath(__file__), str(out_dir)], env=env,
                        capture_output=True, text=True, cwd=ROOT, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  # train() names its mesh: the first run really split its 8 envs over 4 devices.
  assert f"{NUM_DEVICES} device(s) (cpu; 1 process(es)), 2 envs per device" in done.stdout
  return json.loads(done.stdout.strip().splitlines()[-1])


def test_four_devices_equal_one_device_on_the_same_global_batch(four_devices):
  r = four_devices
  assert r["iterations"] == 4  # 2 PPO + 2 TPO iterations
  # Within rtol 1e-4 / atol 1e-5 (score <= 1); -1 would mean a shape or integer leaf differs.
  assert 0.0 <= r["params_4_vs_1"] <= 1.0, r
  assert 0.0 <= r["state_4_vs_1"] <= 1.0, r  # Adam moments, normaliser, envs, replay, episodes
  np.testing.assert_allclose(*r["eval_4_vs_1"], rtol=1e-4)


def test_checkpoint_restores_across_device_counts(four_devices):
  r = four_devices
  assert r["reshard_2_vs_1_exact"], r
  # Restored onto 2 devices, every leaf has the sharding the 2-device program asks for.
  assert all(spec == want and count == 2 for spec, count, want in r["layout_on_2"]), r
  assert {spec for spec, _, _ in r["layout_on_2"]} == {
      "P()", "P('data',)", "P(None, None, 'data')"}
  # Saved by 4 devices at iteration 3, continued on 2: the same final state as the 4-device run.
  assert 0.0 <= r["resumed_on_2_vs_4"] <= 1.0, r


if __name__ == "__main__":
  print(json.dumps(_worker(sys.argv[1])))
