"""Data parallelism across devices with JAX's own partitioner (GSPMD): no hand-written collectives.

    mesh = parallel.make_mesh(parallel.resolve_num_devices(config))
    init_fn, step_fn, shardings = parallel.jit_train_step(init_fn, step_fn, key, mesh)

One 1-D `Mesh` with axis "data" over D devices. Every TrainState leaf that carries the env batch B
is split along that axis (B/D envs per device); everything else (params, Adam moments, normaliser,
keys, counters, the episode ring) is replicated. Which leaves carry B is read from the TrainState
fields, not guessed from sizes:

    env_state                          [B, ...]        axis 0
    episodes.running_return / _length  [B]             axis 0
    replay.obs, mu, sigma, reward, ... [R, T, B, ...]  axis 2
    (seeds vmapped: one more leading axis, so every env axis moves up by one)

The train step itself is unchanged: `jax.jit` with these shardings as in/out shardings lets XLA
partition the rollout and the tree search (both vmapped over envs, gathers included, so each
device plays and searches its own B/D envs, trees included, and the search moves nothing between
devices). The SGD deals its minibatches per env (`train_step._sgd`), so each device computes the
gradient of its envs' share of a minibatch and XLA all-reduces the gradients. Where else the
program mixes envs (normaliser statistics, episode returns, the losses' means) sums become
all-reduces. docs/multi_gpu.md lists the collectives read from the compiled program, and
tests/test_parallel.py keeps them so. The result is the same program as on one device, up to
float summation order, so a D-device run of a global batch B equals a 1-device run of the same B
(tests/test_parallel.py).

Multi-host: `initialize_distributed()` (before anything else touches jax) joins the processes, and
the mesh then spans every process's devices; see docs/multi_gpu.md.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tpo_jax import config as config_lib

AXIS = "data"  # the mesh axis the env batch is split over

# Replay fields laid out [R, T, B, ...]; `valid` [R] and `cursor` [] are replicated.
_REPLAY_BATCHED = ("obs", "mu", "sigma", "reward", "terminated", "done", "next_obs")
_REPLAY_ENV_AXIS = 2
# EpisodeStats fields laid out [B]; the ring of finished episodes and its counter are replicated.
_EPISODES_BATCHED = ("running_return", "running_length")


def initialize_distributed() -> None:
  """Joins a multi-process (multi-host) run with `jax.distributed.initialize`.

  `python -m tpo_jax.train` calls it with --distributed or when JAX_COORDINATOR_ADDRESS is set.
  JAX reads the coordinator address from JAX_COORDINATOR_ADDRESS and detects SLURM, Open MPI and
  Kubernetes launches by itself; for a manual launch JAX_NUM_PROCESSES and JAX_PROCESS_ID give
  this process's place. Must run before any jax computation or device query.
  """
  num_processes = os.environ.get("JAX_NUM_PROCESSES")
  process_id = os.environ.get("JAX_PROCESS_ID")
  jax.distributed.initialize(
    num_processes=int(num_processes) if num_processes else None,
    process_id=int(process_id) if process_id else None,
  )


def resolve_num_devices(config: config_lib.Config) -> int:
  """D: config.num_devices, or every device of the run (all processes') when it is 0.

  Raises ConfigError (one line) when D is more than there are, or does not divide num_envs.
  """
  available = jax.device_count()
  num_devices = config.num_devices or available
  if num_devices > available:
    raise config_lib.ConfigError(
      f"num_devices {num_devices} is more than the {available} "
      f"{jax.devices()[0].platform} device(s) available"
    )
  if jax.process_count() > 1 and num_devices != available:
    raise config_lib.ConfigError(
      f"num_devices {num_devices}: a multi-process run uses all {available} devices of its "
      f"{jax.process_count()} processes (set num_devices 0)"
    )
  check_divisible(config.num_envs, num_devices)
  return num_devices


def check_divisible(num_envs: int, num_devices: int) -> None:
  """The env batch is split evenly: B must be a multiple of D."""
  if num_envs % num_devices:
    raise config_lib.ConfigError(
      f"num_envs {num_envs} must be divisible by the number of devices {num_devices} (each "
      f"device plays num_envs / num_devices envs); try num_envs "
      f"{-(-num_envs // num_devices) * num_devices} or num_devices with --num_devices"
    )


def make_mesh(num_devices: int) -> Mesh:
  """A 1-D mesh, axis "data", over the first `num_devices` devices (of all processes)."""
  devices = jax.devices()
  if not 1 <= num_devices <= len(devices):
    raise ValueError(f"make_mesh: need 1..{len(devices)} devices, got {num_devices}")
  return Mesh(np.asarray(devices[:num_devices]), (AXIS,))


def _split(mesh: Mesh, tree: Any, axis: int, num_envs: int) -> Any:
  """NamedShardings that split every leaf of `tree` along `axis` (which must have size B)."""

  def one(leaf):
    if leaf.shape[axis] != num_envs:
      raise ValueError(
        f"state_shardings: expected the env batch {num_envs} on axis {axis} of a "
        f"leaf of shape {leaf.shape}"
      )
    return NamedSharding(mesh, PartitionSpec(*([None] * axis), AXIS))

  return jax.tree.map(one, tree)


def state_shardings(state: Any, mesh: Mesh) -> Any:
  """A TrainState of NamedShardings: env-batch leaves split over "data", the rest replicated.

  Args:
    state: a TrainState of arrays or of ShapeDtypeStructs (`jax.eval_shape(init_fn, key)`); with
      vmapped seeds every leaf has a leading [num_seeds] axis.
  Returns:
    The same structure with a NamedSharding at every leaf.
  """
  lead = np.ndim(state.iteration)  # 0, or 1 when seeds are vmapped ([num_seeds])
  num_envs = state.episodes.running_return.shape[lead]
  every = lambda tree: jax.tree.map(lambda _: replicated(mesh), tree)
  split = lambda tree, axis: _split(mesh, tree, lead + axis, num_envs)
  episodes = every(state.episodes).replace(
    **{f: split(getattr(state.episodes, f), 0) for f in _EPISODES_BATCHED}
  )
  replay = every(state.replay).replace(
    **{f: split(getattr(state.replay, f), _REPLAY_ENV_AXIS) for f in _REPLAY_BATCHED}
  )
  return every(state).replace(env_state=split(state.env_state, 0), episodes=episodes, replay=replay)


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def jit_train_step(init_fn, step_fn, key: jax.Array, mesh: Mesh):
  """Jits init_fn(key) and step_fn(state, use_search) with the env batch split over `mesh`.

  The step donates its input state, as the single-device program did. The key, `use_search` and
  the metrics are replicated, so every process of a multi-host run can read the metrics.
  Returns (init_fn, step_fn, shardings) where shardings is `state_shardings` of the state.
  """
  shardings = state_shardings(jax.eval_shape(init_fn, key), mesh)
  rep = replicated(mesh)
  init_fn = jax.jit(init_fn, in_shardings=rep, out_shardings=shardings)
  step_fn = jax.jit(
    step_fn, in_shardings=(shardings, rep), out_shardings=(shardings, rep), donate_argnums=0
  )
  return init_fn, step_fn, shardings


def abstract_state(init_fn, key: jax.Array, shardings):
  """The shapes of init_fn(key) with `shardings` (leaves jax.ShapeDtypeStruct): a target to
  restore a checkpoint onto without compiling or running the init."""
  layout = lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s)
  return jax.tree.map(layout, jax.eval_shape(init_fn, key), shardings)


def describe(mesh: Mesh, num_envs: int) -> str:
  """One line for the log: devices and envs per device."""
  devices = mesh.devices.ravel()
  kinds = sorted({d.device_kind for d in devices})
  return (
    f"{len(devices)} device(s) ({', '.join(kinds)}; {jax.process_count()} process(es)), "
    f"{num_envs // len(devices)} envs per device"
  )
