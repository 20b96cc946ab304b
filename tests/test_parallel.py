"""Data parallelism: a 4-device run equals a 1-device run of the same global batch, the compiled
4-device program moves nothing in the search and all-reduces gradients in the SGD, checkpoints
move across device counts, two processes share one run, and bad device counts fail with one
clear line.

The multi-device checks need 4 CPU devices, which XLA only makes when
XLA_FLAGS=--xla_force_host_platform_device_count=4 is set before jax starts; this pytest process
has jax running already, so they run in a subprocess: this file run as a script (one process,
`_worker` then `_collectives_worker`, so the 4-device program compiles once), or
`python -m tpo_jax.train` as two processes of one jax.distributed run. The subprocesses compile
at the suite's cheap settings, which they inherit (tests/fast_compile.py; these runs are a few
milliseconds of compute). Every subprocess has a timeout, so a hang fails the test.
"""

import json
import os
import re
import socket
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cli_child import ROOT, child_env

from tpo_jax import config as config_lib
from tpo_jax import envs, parallel, train_step

NUM_DEVICES = 4
# Both phases, episodes that end (and auto-reset) inside the run, P = 2 parallel simulations.
# 4 iterations of 8 envs x 8 steps: 2 PPO, then 2 TPO.
SMALL = dict(
  num_envs=8,
  unroll_length=8,
  minibatch_size=32,
  num_epochs=1,
  total_steps=8 * 8 * 4,
  switch_ratio=0.5,
  num_simulations=4,
  num_actions=4,
  parallel_simulations=2,
  episode_length=8,
  num_evals=1,
  num_eval_envs=2,
  checkpoint_every=1,
)


def _config(**overrides):
  return config_lib.make("point", overrides={**SMALL, **overrides})


# ------------------------------------------------------------------------------------------------
# In process (one CPU device): validation and the sharding layout, nothing compiled.


def test_num_envs_not_divisible_by_the_devices_is_one_clear_line():
  with pytest.raises(
    config_lib.ConfigError,
    match="num_envs 6 must be divisible by the number of devices 4.*try num_envs 8",
  ):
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
    lead + ("data",)
  }
  assert spec(shardings.replay.obs) == {lead + (None, None, "data")}
  assert spec(shardings.replay.mu) == {lead + (None, None, "data")}
  replicated = (
    shardings.params,
    shardings.opt_state,
    shardings.obs_stats,
    shardings.key,
    shardings.episodes.recent_returns,
    shardings.episodes.num_finished,
    shardings.replay.valid,
    shardings.replay.cursor,
    shardings.iteration,
  )
  assert spec(replicated) == {()}
  assert jax.tree.structure(shardings) == jax.tree.structure(abstract)


# ------------------------------------------------------------------------------------------------
# Four CPU devices, in a subprocess.


def _run_worker(args: list[str], num_devices: int = NUM_DEVICES, timeout: int = 600):
  """This file run as a script on `num_devices` forced CPU devices; returns the finished process."""
  env = child_env(
    XLA_FLAGS=f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count={num_devices}",
    JAX_DEFAULT_MATMUL_PRECISION="highest",
  )
  done = subprocess.run(
    [sys.executable, os.path.abspath(__file__), *args],
    env=env,
    capture_output=True,
    text=True,
    cwd=ROOT,
    timeout=timeout,
  )
  assert done.returncode == 0, done.stderr[-3000:]
  return done


def _worker(out_dir: str) -> dict:
  """Trains on 4 devices and on 1, restores across device counts; returns what the test checks."""
  jax.config.update("jax_compilation_cache_dir", os.path.join(ROOT, ".cache", "jax-tests"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
  from tpo_jax import checkpoint, train

  assert jax.device_count() == NUM_DEVICES, jax.devices()
  env = envs.load("point", SMALL["episode_length"])
  key = jax.random.PRNGKey(0)
  targets = {}  # num_devices -> (the state's shapes on that mesh, the layout)

  def restore_onto(path, num_devices):
    """The checkpoint at `path` restored onto a mesh of `num_devices`, and that mesh's layout."""
    c = _config(num_devices=num_devices)
    if num_devices not in targets:
      init_fn, step_fn = train_step.make_train_step(c, env)
      init_fn, _, shardings = parallel.jit_train_step(
        init_fn, step_fn, key, parallel.make_mesh(num_devices)
      )
      targets[num_devices] = (parallel.abstract_state(init_fn, key, shardings), shardings)
    target, shardings = targets[num_devices]
    state, _ = checkpoint.restore(path, target, train._expected_meta(c, env))
    return state, shardings

  finals = {}
  for n in (NUM_DEVICES, 1):  # the same global batch of 8 envs: 2 per device, or 8 on one
    run_dir = os.path.join(out_dir, f"devices{n}")
    os.makedirs(run_dir)
    finals[n] = train.train(_config(num_devices=n), run_dir, progress=False)
  # A run restored from the 4-device run's checkpoint 3 onto 2 devices plays the last iteration.
  resumed_dir = os.path.join(out_dir, "resumed2")
  os.makedirs(resumed_dir)
  train.train(
    _config(num_devices=2),
    resumed_dir,
    progress=False,
    restore=os.path.join(out_dir, f"devices{NUM_DEVICES}", "checkpoints", "3"),
  )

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

  layout = [
    (str(s.sharding.spec), len(s.sharding.device_set), str(w.spec))
    for s, w in zip(jax.tree.leaves(four_on_two), jax.tree.leaves(shardings_two), strict=True)
  ]
  return {
    "params_4_vs_1": worst(four.params, one.params),
    "state_4_vs_1": worst(four, one),
    "eval_4_vs_1": [finals[NUM_DEVICES]["eval/return"], finals[1]["eval/return"]],
    "resumed_on_2_vs_4": worst(resumed, four),
    "reshard_2_vs_1_exact": all(
      np.array_equal(jax.device_get(a), jax.device_get(b))
      for a, b in zip(jax.tree.leaves(four_on_two), jax.tree.leaves(four), strict=True)
    ),
    "layout_on_2": sorted(set(layout)),
    "iterations": int(four.iteration),
  }


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
  """One 4-device subprocess: `_worker`'s runs, then `_collectives_worker`'s compiled program."""
  out_dir = tmp_path_factory.mktemp("parallel")
  done = _run_worker(["train", str(out_dir)])
  # train() names its mesh: the first run really split its 8 envs over 4 devices.
  assert f"{NUM_DEVICES} device(s) (cpu; 1 process(es)), 2 envs per device" in done.stdout
  runs, compiled = json.loads(done.stdout.strip().splitlines()[-1])
  return {**runs, "out_dir": str(out_dir)}, compiled


@pytest.fixture(scope="module")
def four_devices(worker):
  return worker[0]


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
  assert {spec for spec, _, _ in r["layout_on_2"]} == {"P()", "P('data',)", "P(None, None, 'data')"}
  # Saved by 4 devices at iteration 3, continued on 2: the same final state as the 4-device run.
  assert 0.0 <= r["resumed_on_2_vs_4"] <= 1.0, r


def test_a_four_device_checkpoint_loads_without_a_target_on_one_device(four_devices):
  """evaluate's path (agent.load_policy) on this 1-device process: orbax refuses a checkpoint
  of another topology unless given a target, which restore_raw builds from the saved shapes."""
  from tpo_jax import agent

  assert jax.device_count() == 1
  four, _ = agent.load_policy(os.path.join(four_devices["out_dir"], f"devices{NUM_DEVICES}"))
  one, _ = agent.load_policy(os.path.join(four_devices["out_dir"], "devices1"))
  obs = np.linspace(-2.0, 2.0, 8, dtype=np.float32).reshape(4, 2)
  np.testing.assert_allclose(four(obs), one(obs), rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# What XLA makes of the 4-device program: the collectives of its compiled HLO, by program part.

SEARCH_SCOPE, SGD_SCOPE = "test_scope_search", "test_scope_sgd"
_COLLECTIVE = re.compile(
  r" = (.+?) (all-reduce|all-gather|all-to-all|collective-permute|"
  r"reduce-scatter)(?:-start)?\("
)
_ARRAY = re.compile(r"\b([a-z]+\d*)\[([\d,]*)\]")


def _arrays(text: str) -> list[tuple[str, tuple[int, ...]]]:
  """The (dtype, shape) of every array in an HLO shape, tuple shapes included."""
  return [
    (dtype, tuple(int(d) for d in dims.split(",") if d)) for dtype, dims in _ARRAY.findall(text)
  ]


def _op_name(line: str) -> str:
  found = re.search(r'op_name="([^"]*)"', line)
  return found.group(1) if found else ""


def _collectives(hlo: str) -> list[dict]:
  """Every collective of a compiled HLO module: kind, operand arrays and JAX name stack."""
  found = []
  for line in hlo.splitlines():
    match = _COLLECTIVE.search(line)
    if match:
      found.append(
        {"kind": match.group(2), "arrays": _arrays(match.group(1)), "op_name": _op_name(line)}
      )
  return found


def _scoped(fn, name):
  """fn with every op it traces under the named scope `name` (shows in the HLO's op_name)."""

  def wrapped(*args, **kwargs):
    with jax.named_scope(name):
      return fn(*args, **kwargs)

  return wrapped


def _add_scopes() -> None:
  """Traces the search and the SGD under named scopes from now on (in this process), so each
  collective of a compiled program is attributed to the part of the program it is in."""
  from tpo_jax import search

  make_search_fn = search.make_search_fn
  search.make_search_fn = lambda *a, **k: _scoped(make_search_fn(*a, **k), SEARCH_SCOPE)
  train_step._sgd = _scoped(train_step._sgd, SGD_SCOPE)


def _collectives_worker() -> dict:
  """Compiles the train step (both phases, as train.py does) for 4 devices; reads its HLO.

  Run after `_add_scopes` (and, in the worker, after `_worker`'s 4-device run of the same
  program, which the compile cache then serves). Returns what the tests check (JSON-friendly).
  """
  assert jax.device_count() == NUM_DEVICES, jax.devices()
  c = _config()
  env = envs.load("point", c.episode_length)
  init_fn, step_fn = train_step.make_train_step(c, env)
  key = jax.random.PRNGKey(0)
  mesh = parallel.make_mesh(NUM_DEVICES)
  init_fn, step_fn, _ = parallel.jit_train_step(init_fn, step_fn, key, mesh)
  abstract = jax.eval_shape(init_fn, key)
  hlo = step_fn.lower(abstract, jax.ShapeDtypeStruct((), jnp.bool_)).compile().as_text()

  # Shapes in the search scope: the trees' [envs, nodes, K] arrays, per device.
  search_config = c.search
  tree_dims = (search_config.num_nodes, search_config.num_actions)
  search_shapes = {
    shape[:3]
    for line in hlo.splitlines()
    if SEARCH_SCOPE in _op_name(line)
    for _, shape in _arrays(line.split(" = ", 1)[-1].split("(", 1)[0])
    if shape[1:3] == tree_dims
  }

  # The state on the mesh, after one TPO iteration: every env-batch leaf's shards are b envs.
  state, _ = step_fn(init_fn(key), jnp.asarray(True))
  batch = (state.env_state, state.episodes.running_return, state.episodes.running_length)
  env_shards = {
    (leaf.shape[0], shard.data.shape[0])
    for leaf in jax.tree.leaves(batch)
    for shard in leaf.addressable_shards
  }
  replay_shards = {
    (leaf.shape[2], shard.data.shape[2])
    for leaf in jax.tree.leaves(state.replay)
    if leaf.ndim > 2
    for shard in leaf.addressable_shards
  }
  return {
    "collectives": _collectives(hlo),
    "param_shapes": [list(x.shape) for x in jax.tree.leaves(abstract.params)],
    "search_tree_shapes": sorted(search_shapes),
    "env_shards": sorted(env_shards),
    "replay_shards": sorted(replay_shards),
    "num_envs": c.num_envs,
    "samples": c.num_envs * c.unroll_length,
  }


@pytest.fixture(scope="module")
def compiled_four_devices(worker):
  return worker[1]


def _part(collective: dict) -> str:
  name = collective["op_name"]
  return "search" if SEARCH_SCOPE in name else "sgd" if SGD_SCOPE in name else "other"


def test_the_search_moves_nothing_between_devices(compiled_four_devices):
  """Each device searches its own envs' trees: the only collectives left in the search are the
  one-bit all-reduces that end its vmapped while_loops together (every tree's loop is done)."""
  search = [c for c in compiled_four_devices["collectives"] if _part(c) == "search"]
  moving = [
    c
    for c in search
    if c["kind"] != "all-reduce" or any(dtype != "pred" or shape for dtype, shape in c["arrays"])
  ]
  assert not moving, moving[:5]
  assert search  # the scope did catch the search (its loop flags)


def test_the_sgd_all_reduces_gradients_once_per_minibatch(compiled_four_devices):
  r = compiled_four_devices
  # Compared as sorted dims: XLA may carry a kernel's gradient transposed ([64, 2] for [2, 64]).
  dims = lambda shape: tuple(sorted(shape))
  params = sorted(dims(s) for s in r["param_shapes"])
  sgd = [c for c in r["collectives"] if _part(c) == "sgd"]
  assert not [c for c in sgd if c["kind"] != "all-reduce"], sgd  # no gather of the batch
  # Gradient all-reduces: those that carry parameter-shaped arrays. One per SGD (the PPO and the
  # TPO branch), inside the minibatch loop (the scan over epochs, then over minibatches), and
  # that one carries every parameter's gradient.
  grads = [c for c in sgd if any(dims(shape) in params for _, shape in c["arrays"] if shape)]
  assert len(grads) == 2, grads
  for c in grads:
    assert c["op_name"].split(SGD_SCOPE, 1)[1].count("while/body") == 2, c["op_name"]
    carried = sorted(dims(shape) for _, shape in c["arrays"] if dims(shape) in params)
    assert carried == params, (carried, params)
  assert {c["op_name"].split(SGD_SCOPE)[0] for c in grads} == {
    c["op_name"].split(SGD_SCOPE)[0] for c in sgd
  }  # one per branch


def test_no_collective_gathers_the_rollout(compiled_four_devices):
  """Nowhere in the program (SGD, normaliser, losses) is a per-sample array all-gathered; what is
  gathered is a few [B] vectors per env step (the ring of the last 100 episodes)."""
  r = compiled_four_devices
  gathered = [c for c in r["collectives"] if c["kind"] != "all-reduce"]
  big = [
    c for c in gathered if any(int(np.prod(shape)) >= r["samples"] for _, shape in c["arrays"])
  ]
  assert not big, big[:5]


def test_each_device_searches_and_plays_its_own_envs(compiled_four_devices):
  r = compiled_four_devices
  b = r["num_envs"] // NUM_DEVICES
  # The search's tree arrays [envs, nodes, K] are [b, nodes, K] on each device, never [B, ...].
  assert r["search_tree_shapes"] and {s[0] for s in r["search_tree_shapes"]} == {b}, r
  assert r["env_shards"] == [[r["num_envs"], b]], r  # env states, running returns and lengths
  assert r["replay_shards"] == [[r["num_envs"], b]], r


# ------------------------------------------------------------------------------------------------
# Two processes, one run: `python -m tpo_jax.train` as processes 0 and 1 of a jax.distributed run
# over 127.0.0.1, 2 CPU devices each, sharing one run directory.

TWO_PROCESS_FLAGS = [
  "--env",
  "point",
  "--mode",
  "ppo",
  "--name",
  "shared",
  "--no-progress",
  "--num_envs",
  "8",
  "--unroll_length",
  "8",
  "--minibatch_size",
  "32",
  "--num_epochs",
  "1",
  "--episode_length",
  "8",
  "--num_evals",
  "1",
  "--num_eval_envs",
  "2",
  "--checkpoint_every",
  "1",
]


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _two_processes(run_dir, log_dir, flags, timeout) -> list[tuple[int, str, str]]:
  """Runs both processes to the end, or kills both after `timeout` s (a hang fails fast).

  Returns each process's (returncode, stdout, stderr).
  """
  port, procs, logs = _free_port(), [], []
  for rank in (0, 1):
    env = child_env(
      XLA_FLAGS=f"{os.environ['XLA_FLAGS']} --xla_force_host_platform_device_count=2",
      JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
      JAX_NUM_PROCESSES="2",
      JAX_PROCESS_ID=str(rank),
    )
    out, err = (
      open(os.path.join(log_dir, f"{len(os.listdir(log_dir))}-{rank}.{s}"), "w+")
      for s in ("out", "err")
    )
    logs.append((out, err))
    procs.append(
      subprocess.Popen(
        [sys.executable, "-m", "tpo_jax.train", *flags, "--run_dir", str(run_dir)],
        env=env,
        stdout=out,
        stderr=err,
        cwd=ROOT,
      )
    )
  deadline = time.monotonic() + timeout
  try:
    for proc in procs:
      proc.wait(timeout=max(deadline - time.monotonic(), 1))
  except subprocess.TimeoutExpired:
    pass
  finally:
    for proc in procs:
      if proc.poll() is None:
        proc.kill()
        proc.wait()
  results = []
  for proc, (out, err) in zip(procs, logs, strict=True):
    out.seek(0)
    err.seek(0)
    results.append((proc.returncode, out.read(), err.read()))
    out.close()
    err.close()
  return results


def test_two_processes_share_one_run_directory(tmp_path):
  run_root, logs = tmp_path / "runs", tmp_path / "logs"
  run_dir = run_root / "shared"
  logs.mkdir()

  def launch(*flags, timeout=300):
    results = _two_processes(run_root, logs, TWO_PROCESS_FLAGS + list(flags), timeout)
    return [code for code, _, _ in results], results

  def rows():
    with open(run_dir / "metrics.jsonl") as f:
      return [json.loads(line)["env_steps"] for line in f]

  # A new run: both processes train it; only process 0 writes config, metrics and events.
  codes, results = launch("--total_steps", str(8 * 8 * 2))
  assert codes == [0, 0], [(c, err[-2000:]) for c, _, err in results]
  for _, out, _ in results:
    assert "4 device(s) (cpu; 2 process(es)), 2 envs per device" in out
  assert rows() == [64, 128]  # one row per iteration, not one per process
  assert len(os.listdir(run_dir / "tb")) == 1
  assert {"config.json", "final_metrics.json"} <= set(os.listdir(run_dir))
  assert os.path.isfile(run_dir / "checkpoints" / "2" / "commit_success.txt")

  # Without --resume the existing directory is refused: by process 0, and process 1 follows it
  # instead of waiting for a run that never starts.
  codes, results = launch("--total_steps", str(8 * 8 * 4), timeout=120)
  assert codes == [2, 2], [(c, err[-2000:]) for c, _, err in results]
  assert "already exists" in results[0][2]
  assert "process 0 refused the run directory" in results[1][2]

  # --resume on both: they continue from checkpoint 2 to the new end, iteration 4.
  codes, results = launch("--total_steps", str(8 * 8 * 4), "--resume")
  assert codes == [0, 0], [(c, err[-2000:]) for c, _, err in results]
  assert rows() == [64, 128, 192, 256]
  assert len(os.listdir(run_dir / "tb")) == 2  # one events file per launch, from process 0
  assert os.path.isfile(run_dir / "checkpoints" / "4" / "commit_success.txt")
  with open(run_dir / "final_metrics.json") as f:
    assert json.load(f)["train/iteration"] == 4


if __name__ == "__main__":
  _add_scopes()  # the scopes change no computation: _worker's runs are the same
  runs = _worker(sys.argv[2])
  print(json.dumps([runs, _collectives_worker()]))
