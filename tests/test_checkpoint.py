"""Checkpoints: exact round trips, agent.load_policy, clear refusals, surviving SIGKILL."""

import functools
import json
import os
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cli_child import ROOT, child_env, interrupt_train

from tpo_jax import agent, checkpoint, envs, train, train_step
from tpo_jax import config as config_lib
from tpo_jax import run_dir as run_dir_lib

SMALL = [
  "--env",
  "point",
  "--num_envs",
  "8",
  "--unroll_length",
  "8",
  "--minibatch_size",
  "32",
  "--num_epochs",
  "2",
  "--num_simulations",
  "4",
  "--num_actions",
  "4",
  "--num_evals",
  "0",
  "--num_eval_envs",
  "2",
  "--no-progress",
]


def _cli(tmp_path, *args, **kwargs):
  env = child_env()
  return subprocess.run(
    [sys.executable, "-m", "tpo_jax.train", *SMALL, "--run_dir", str(tmp_path), *args],
    env=env,
    capture_output=True,
    text=True,
    cwd=ROOT,
    **kwargs,
  )


@functools.cache
def _state_and_config():
  """(config, env, init_fn, state after one PPO iteration), built once for the module's tests
  (each only reads them: jax arrays are immutable)."""
  c = config_lib.make("point", overrides={"num_envs": 8, "unroll_length": 8, "minibatch_size": 32})
  env = envs.load("point", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
  init_fn = jax.jit(init_fn)
  state, _ = jax.jit(step_fn)(init_fn(jax.random.PRNGKey(0)), jnp.asarray(False))
  return c, env, init_fn, state


def _meta(c, env):
  return train._expected_meta(c, env)


def test_round_trip_restores_the_full_state(tmp_path):
  c, env, init_fn, state = _state_and_config()
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {**_meta(c, env), "config": c.to_dict()})
  ck.close()
  fresh = init_fn(jax.random.PRNGKey(7))
  restored, meta = checkpoint.restore(str(tmp_path), fresh, _meta(c, env))
  # The metadata comes back as saved, plus the step and format the Checkpointer adds.
  assert meta["step"] == 1 and meta["format_version"] == checkpoint.FORMAT_VERSION
  assert config_lib.from_dict(meta["config"]) == c
  assert {k: meta[k] for k in _meta(c, env)} == json.loads(json.dumps(_meta(c, env)))
  for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state), strict=True):
    np.testing.assert_array_equal(a, b)  # params, Adam moments, normaliser, envs, key, counters


def test_load_policy_from_the_directory_alone(tmp_path):
  c, env, _, state = _state_and_config()
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {**_meta(c, env), "config": c.to_dict()})
  ck.close()
  policy_fn, loaded_config = agent.load_policy(str(tmp_path))
  assert loaded_config == c
  obs = jnp.ones((3, env.observation_size))
  nets = train_step.make_networks(c, env)
  from tpo_jax import normalizer

  want, _ = nets.policy(state.params, normalizer.normalize(state.obs_stats, obs))
  np.testing.assert_allclose(policy_fn(obs), want, rtol=1e-6)


def test_load_policy_checks_the_parameter_shapes(tmp_path):
  """The one loader (load_agent, behind load_policy and the evaluate CLI) checks shapes."""
  c, env, _, state = _state_and_config()
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {**_meta(c, env), "config": {**c.to_dict(), "hidden_sizes": [32, 32]}})
  ck.close()
  with pytest.raises(checkpoint.CheckpointError, match="do not match the sizes of its config"):
    agent.load_policy(str(tmp_path))


def test_restore_refuses_missing_corrupt_and_mismatched(tmp_path):
  c, env, init_fn, state = _state_and_config()
  with pytest.raises(checkpoint.CheckpointError, match="does not exist"):
    checkpoint.read_meta(str(tmp_path / "nowhere"))
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {**_meta(c, env), "config": c.to_dict()})
  ck.close()
  other = {**_meta(c, env), "hidden_sizes": [32, 32]}
  with pytest.raises(checkpoint.CheckpointError, match="hidden_sizes is"):
    checkpoint.restore(str(tmp_path), state, other)
  with pytest.raises(checkpoint.CheckpointError, match="env is point there, ant here"):
    checkpoint.check_compatible(
      checkpoint.read_meta(str(tmp_path))[2], {**_meta(c, env), "env": "ant"}, "x"
    )
  # Corrupt: truncate every array file of the saved state.
  state_dir = tmp_path / "checkpoints" / "1" / "state"
  for root, _, files in os.walk(state_dir):
    for f in files:
      if f not in ("_METADATA", "_sharding"):
        open(os.path.join(root, f), "wb").close()
  before = sorted(os.listdir(tmp_path / "checkpoints"))
  with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
    checkpoint.restore(str(tmp_path), state, _meta(c, env))
  assert sorted(os.listdir(tmp_path / "checkpoints")) == before  # nothing deleted or overwritten
  # Partial: a save that never committed (orbax leaves it under a temporary name).
  os.rename(tmp_path / "checkpoints" / "1", tmp_path / "checkpoints" / "1.orbax-checkpoint-tmp-0")
  with pytest.raises(checkpoint.CheckpointError, match="no complete checkpoint"):
    checkpoint.read_meta(str(tmp_path))


def test_orbax_errors_keep_their_cause_on_one_line(tmp_path, monkeypatch):
  c, env, _, state = _state_and_config()
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {**_meta(c, env), "config": c.to_dict()})
  ck.close()

  original = checkpoint.ocp.CheckpointManager.restore
  broken_items = set()

  def broken(self, step, args=None, **kwargs):
    if broken_items & set(args.keys()):
      raise ValueError("tensorstore: chunk 0 is unreadable\nsecond line")
    return original(self, step, args=args, **kwargs)

  monkeypatch.setattr(checkpoint.ocp.CheckpointManager, "restore", broken)
  for items, load in (
    ({"meta"}, checkpoint.read_meta),
    ({"state"}, checkpoint.restore_raw),
    ({"state"}, agent.load_policy),
    ({"state"}, lambda p: checkpoint.restore(p, state, _meta(c, env))),
  ):
    broken_items.clear()
    broken_items.update(items)
    with pytest.raises(checkpoint.CheckpointError) as e:
      load(str(tmp_path))
    assert str(e.value).endswith("(ValueError: tensorstore: chunk 0 is unreadable)"), str(e.value)


def test_existing_run_dir_is_never_reused_silently(tmp_path):
  (tmp_path / "r").mkdir()
  (tmp_path / "r" / "keep.txt").write_text("mine")
  c = config_lib.make("point", overrides={"run_dir": str(tmp_path)})
  with pytest.raises(train.TrainError, match="already exists; continue it with --resume"):
    run_dir_lib.prepare(c, "r", resume=False)
  assert (tmp_path / "r" / "keep.txt").read_text() == "mine"


def _final_params(run_dir):
  raw, meta = checkpoint.restore_raw(os.path.join(run_dir, "checkpoints"))
  return raw["params"], meta


def test_sigkill_then_resume_equals_uninterrupted_run(tmp_path):
  steps = ["--total_steps", str(8 * 8 * 60), "--checkpoint_every", "5", "--mode", "ppo"]
  full = _cli(tmp_path, *steps, "--name", "full")
  assert full.returncode == 0, full.stderr[-2000:]
  first = tmp_path / "killed" / "checkpoints" / "5" / "commit_success.txt"
  rc, _, _ = interrupt_train(
    *SMALL,
    "--run_dir",
    str(tmp_path),
    *steps,
    "--name",
    "killed",
    when=first,
    signals=(signal.SIGKILL,),
  )
  assert rc == -signal.SIGKILL
  last = checkpoint.latest_complete(str(tmp_path / "killed" / "checkpoints"))
  assert last is not None and last < 60, "the kill came too late to test anything"
  # Starting again without --resume is refused; with it, the run continues.
  again = _cli(tmp_path, *steps, "--name", "killed")
  assert again.returncode == 2 and "--resume --name killed" in again.stderr
  resumed = _cli(tmp_path, *steps, "--name", "killed", "--resume")
  assert resumed.returncode == 0, resumed.stderr[-2000:]
  a, meta_a = _final_params(tmp_path / "full")
  b, meta_b = _final_params(tmp_path / "killed")
  assert meta_a["iteration"] == meta_b["iteration"] == 60
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
    np.testing.assert_array_equal(x, y)  # bit for bit
  rows = [json.loads(line) for line in open(tmp_path / "killed" / "metrics.jsonl")]
  assert [r["train/iteration"] for r in rows] == list(range(1, 61))  # no duplicated rows
  fa = json.load(open(tmp_path / "full" / "final_metrics.json"))
  fb = json.load(open(tmp_path / "killed" / "final_metrics.json"))
  for k in fa:
    if k not in ("train/sps", "train/iteration_seconds"):
      assert fa[k] == fb[k], k


def test_sigint_saves_a_checkpoint(tmp_path):
  rc, _, err = interrupt_train(
    *SMALL,
    "--run_dir",
    str(tmp_path),
    "--total_steps",
    str(8 * 8 * 100_000),
    "--mode",
    "ppo",
    "--checkpoint_every",
    "100000",
    "--name",
    "int",
    when=tmp_path / "int" / "metrics.jsonl",
  )
  assert rc == 130, err[-2000:]
  assert "--resume --name int" in err
  assert checkpoint.latest_complete(str(tmp_path / "int" / "checkpoints")) is not None


def test_zero_size_leaves_round_trip(tmp_path):
  # MJX data has empty arrays (hopper's `act`), which orbax alone refuses to save.
  state = {"w": jnp.arange(3.0), "act": jnp.zeros((4, 0)), "i": jnp.int32(2)}
  ck = checkpoint.Checkpointer(str(tmp_path / "checkpoints"))
  ck.save(1, state, {"config": {}})
  ck.close()
  restored, _ = checkpoint.restore(str(tmp_path), state, {})
  assert restored["act"].shape == (4, 0)
  np.testing.assert_array_equal(restored["w"], state["w"])
