"""Checkpoints of the *full* train state (params, optimiser, normaliser, envs, RNG, counters).

A restore is an exact continuation, not a warm start. Layout, one orbax `CheckpointManager`:

    runs/<name>/checkpoints/<iteration>/{state, meta, commit_success.txt}

`meta` is JSON: the effective config plus the sizes a restore must match. orbax writes each save
into a temporary folder and renames it when complete, so a crash mid-save leaves the previous
checkpoint usable; temporaries a crash leaves behind are removed on the next open. The step is the
global iteration counter, which only grows across phases (orbax skips a save whose step is not
above the latest).

After orbax commits a step, `files.json` beside it lists the size and CRC-32 of every file the
step holds, so damage (a truncated or altered array file) is found by `verify` before anything is
compiled or read by orbax. A save that fails (a full disk) removes its partial step and keeps the
previous one.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import logging
import os
import re
import shutil
import zlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as pp

from tpo_jax import config as config_lib
from tpo_jax import networks as networks_lib
from tpo_jax import normalizer

FORMAT_VERSION = 1
MANIFEST = "files.json"  # beside state/ and meta/ in each step folder


class CheckpointError(RuntimeError):
  """A checkpoint that cannot be used; the message is one line for the user."""


def _is_step_dir(path: str) -> bool:
  return os.path.isdir(os.path.join(path, "state")) or os.path.isfile(
    os.path.join(path, "_CHECKPOINT_METADATA")
  )


def resolve(path: str) -> tuple[str, int]:
  """Finds (checkpoints_dir, step) for a run dir, a checkpoints dir or one step's dir."""
  path = os.path.abspath(path)
  if not os.path.exists(path):
    raise CheckpointError(f"checkpoint path {path} does not exist")
  if _is_step_dir(path):
    name = os.path.basename(path)
    if not name.isdigit():
      raise CheckpointError(f"{path} is not a checkpoint step folder (expected a number)")
    return os.path.dirname(path), int(name)
  directory = (
    os.path.join(path, "checkpoints") if os.path.isdir(os.path.join(path, "checkpoints")) else path
  )
  steps = _complete_steps(directory)
  if not steps:
    raise CheckpointError(f"no complete checkpoint under {path}")
  return directory, max(steps)


def _complete_steps(directory: str) -> list[int]:
  if not os.path.isdir(directory):
    return []
  return sorted(
    int(n)
    for n in os.listdir(directory)
    if n.isdigit() and os.path.isfile(os.path.join(directory, n, "commit_success.txt"))
  )


def latest_complete(directory: str) -> int | None:
  """The newest fully written step under a checkpoints folder, or None."""
  steps = _complete_steps(directory)
  return max(steps) if steps else None


def _clean_temporaries(directory: str) -> None:
  """Removes folders an interrupted save left behind (orbax names them *.orbax-checkpoint-tmp*)."""
  if not os.path.isdir(directory):
    return
  for name in os.listdir(directory):
    full = os.path.join(directory, name)
    if "tmp" in name and os.path.isdir(full):
      shutil.rmtree(full, ignore_errors=True)


def _fill_empty(x):
  """orbax refuses zero-size arrays, and MJX data has some (hopper's `act`): store one element."""
  return np.zeros((1,), x.dtype) if np.size(x) == 0 else x


class Checkpointer:
  """Saves and restores TrainState pytrees under one run's `checkpoints/` folder."""

  def __init__(self, directory: str, max_to_keep: int = 3, keep_steps: tuple[int, ...] = ()):
    self.directory = os.path.abspath(directory)
    if jax.process_index() == 0:  # one process of a multi-process run tidies the shared folder
      _clean_temporaries(self.directory)
    # Keep the latest `max_to_keep`, plus named steps forever (the PPO checkpoint at the switch).
    policy = pp.AnyPreservationPolicy(
      [pp.LatestN(max_to_keep)] + ([pp.CustomSteps(list(keep_steps))] if keep_steps else [])
    )
    options = ocp.CheckpointManagerOptions(
      create=True, enable_async_checkpointing=False, preservation_policy=policy
    )
    self._manager = ocp.CheckpointManager(self.directory, options=options)

  def save(self, step: int, state: Any, meta: dict) -> None:
    """Saves `step`; on any failure (e.g. a full disk) removes what it wrote and raises
    CheckpointError naming the step that is kept."""
    meta = {**meta, "format_version": FORMAT_VERSION, "step": int(step)}
    state = jax.tree.map(_fill_empty, state)
    step_dir = os.path.join(self.directory, str(int(step)))
    # A failing save makes orbax log each failed write (absl) and asyncio each failed task: the
    # CheckpointError below says it once instead.
    quiet = [logging.getLogger(name) for name in ("absl", "asyncio")]
    levels = [logger.level for logger in quiet]
    for logger in quiet:
      logger.setLevel(logging.CRITICAL)
    try:
      self._manager.save(
        int(step),
        args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
        force=True,
      )
      self._manager.wait_until_finished()
      if jax.process_index() == 0:  # one writer of a multi-process run's shared folder
        write_manifest(step_dir)
    except Exception as e:  # orbax and tensorstore raise many kinds; OSError for a full disk
      gc.collect()  # the failed tasks report now, while their loggers are quiet
      if jax.process_index() == 0:
        _clean_temporaries(self.directory)
        if os.path.isdir(step_dir):
          shutil.rmtree(step_dir, ignore_errors=True)
      kept = latest_complete(self.directory)
      raise CheckpointError(
        f"could not save checkpoint {step} in {self.directory} ({_reason(e)}); "
        + (f"checkpoint {kept} is kept" if kept is not None else "no earlier checkpoint exists")
      ) from None
    finally:
      for logger, level in zip(quiet, levels, strict=True):
        logger.setLevel(level)

  def close(self) -> None:
    self._manager.close()


def _reason(e: BaseException) -> str:
  """A short, one-line reason: the OS's words for an OSError, else the exception's first line."""
  while not isinstance(e, OSError) and e.__cause__ is not None:
    e = e.__cause__
  if isinstance(e, OSError) and e.strerror:
    return e.strerror
  code = re.search(r"os_error_code='(\d+)'", str(e))  # tensorstore's wording of an OSError
  if code:
    return os.strerror(int(code.group(1)))
  text = str(e).strip().splitlines()
  return type(e).__name__ + (f": {text[0][:200]}" if text else "")


def _files(step_dir: str) -> dict[str, tuple[int, int]]:
  """{relative path: (size, crc32)} of every file of a step, the manifest left out."""
  out = {}
  for root, _, names in os.walk(step_dir):
    for name in names:
      full = os.path.join(root, name)
      rel = os.path.relpath(full, step_dir)
      if rel == MANIFEST:
        continue
      crc = 0
      with open(full, "rb") as f:
        while chunk := f.read(1 << 20):
          crc = zlib.crc32(chunk, crc)
      out[rel] = (os.path.getsize(full), crc)
  return out


def write_manifest(step_dir: str) -> None:
  """Records the size and CRC-32 of each file of a committed step (read back by `verify`)."""
  files = {rel: {"size": size, "crc32": crc} for rel, (size, crc) in _files(step_dir).items()}
  tmp = os.path.join(step_dir, MANIFEST + ".tmp")
  with open(tmp, "w") as f:
    json.dump({"format_version": FORMAT_VERSION, "files": files}, f)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, os.path.join(step_dir, MANIFEST))


def verify(step_dir: str) -> None:
  """Raises CheckpointError (one line) if a step is incomplete or its files differ from what was
  saved. Reads only files, never orbax: nothing is compiled and no array is built. Steps saved
  before manifests existed are checked for completeness only."""
  if not os.path.isfile(os.path.join(step_dir, "commit_success.txt")):
    raise CheckpointError(f"checkpoint {step_dir} is incomplete (its save never finished)")
  path = os.path.join(step_dir, MANIFEST)
  if not os.path.exists(path):
    return
  try:
    with open(path) as f:
      saved = json.load(f)["files"]
  except (OSError, ValueError, KeyError, TypeError):
    raise CheckpointError(
      f"checkpoint {step_dir} is corrupt: its {MANIFEST} does not parse"
    ) from None
  found = _files(step_dir)
  for rel, want in sorted(saved.items()):
    if rel not in found:
      raise CheckpointError(f"checkpoint {step_dir} is corrupt: {rel} is missing")
    size, crc = found[rel]
    if size != want.get("size"):
      raise CheckpointError(
        f"checkpoint {step_dir} is corrupt: {rel} is {size} bytes, saved as {want.get('size')}"
      )
    if crc != want.get("crc32"):
      raise CheckpointError(
        f"checkpoint {step_dir} is corrupt: {rel} does not match its saved checksum"
      )


def newest_intact(directory: str) -> tuple[int | None, list[tuple[int, str]]]:
  """(newest step that passes `verify` and whose metadata reads, [(newer damaged step, why)])."""
  damaged = []
  for step in reversed(_complete_steps(directory)):
    try:
      read_meta(os.path.join(directory, str(step)))
      return step, damaged
    except CheckpointError as e:
      damaged.append((step, str(e)))
  return None, damaged


def set_aside(directory: str, step: int) -> str:
  """Moves a damaged step out of the checkpoints folder (kept, never deleted); returns where."""
  target = os.path.join(
    os.path.dirname(os.path.abspath(directory)), "damaged_checkpoints", str(step)
  )
  if os.path.exists(target):
    target += f"-{len(os.listdir(os.path.dirname(target)))}"
  os.makedirs(os.path.dirname(target), exist_ok=True)
  shutil.move(os.path.join(directory, str(step)), target)
  return target


def read_meta(path: str) -> tuple[str, int, dict]:
  """(checkpoints_dir, step, meta) of the checkpoint at `path`; clear errors when unusable.

  Verifies the step's files against its manifest first (`verify`), so that a damaged
  checkpoint is reported here, in one line, before anything is compiled.
  """
  directory, step = resolve(path)
  step_dir = os.path.join(directory, str(step))
  verify(step_dir)
  try:
    manager = ocp.CheckpointManager(directory)
    meta = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore())).meta
    manager.close()
  except Exception as e:  # orbax raises many kinds on a damaged folder
    raise CheckpointError(
      f"checkpoint {step_dir} is corrupt: cannot read its metadata ({_reason(e)})"
    ) from None
  if not isinstance(meta, dict) or "config" not in meta:
    raise CheckpointError(f"checkpoint {step_dir} has no config in its metadata")
  return directory, step, meta


def check_compatible(meta: dict, expected: dict, path: str) -> None:
  """Refuses a checkpoint whose env or network/observation sizes differ from `expected`."""
  for key in ("env", "observation_size", "action_size", "hidden_sizes", "num_envs", "num_seeds"):
    saved, want = meta.get(key), expected.get(key)
    if isinstance(saved, list):
      saved = tuple(saved)
    if isinstance(want, list):
      want = tuple(want)
    if saved != want:
      raise CheckpointError(
        f"checkpoint {path} does not match this run: {key} is {saved} there, {want} here"
      )


def restore(path: str, target: Any, expected: dict) -> tuple[Any, dict]:
  """Restores the full state at `path` into the structure of `target` (a TrainState)."""
  directory, step, meta = read_meta(path)
  check_compatible(meta, expected, path)
  abstract = jax.tree.map(lambda x: ocp.utils.to_shape_dtype_struct(_fill_empty(x)), target)
  try:
    manager = ocp.CheckpointManager(directory)
    state = manager.restore(
      step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
    ).state
    manager.close()
  except Exception as e:
    raise CheckpointError(
      f"checkpoint {directory}/{step} is corrupt or does not match this "
      f"program's state ({_reason(e)})"
    ) from None
  # Zero-size leaves were stored as one element; give them back their real (empty) shape.
  state = jax.tree.map(
    lambda r, t: jnp.zeros(t.shape, t.dtype) if np.size(t) == 0 else r, state, target
  )
  _check_shapes(state, target, f"{directory}/{step}")
  return state, meta


def _check_shapes(restored: Any, target: Any, where: str) -> None:
  bad = [
    (jax.tree_util.keystr(k), np.shape(a), np.shape(b))
    for (k, a), b in zip(
      jax.tree_util.tree_leaves_with_path(restored), jax.tree.leaves(target), strict=True
    )
    if np.shape(a) != np.shape(b)
  ]
  if bad:
    k, a, b = bad[0]
    raise CheckpointError(
      f"checkpoint {where} does not match this run: {k} has shape {a}, expected {b}"
    )


def restore_raw(path: str) -> tuple[dict, dict]:
  """The saved state as nested dicts of arrays (no target needed), and its meta.

  Every array comes back on this process's first device, whatever the device count of the run
  that saved it (orbax refuses a checkpoint saved on another topology without a target, so the
  target is built from the saved shapes and dtypes).
  """
  directory, step, meta = read_meta(path)
  try:
    manager = ocp.CheckpointManager(
      directory,
      item_handlers={"state": ocp.StandardCheckpointHandler(), "meta": ocp.JsonCheckpointHandler()},
    )
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    abstract = jax.tree.map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
      manager.item_metadata(step)["state"],
    )
    state = manager.restore(
      step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
    ).state
    manager.close()
  except Exception as e:
    raise CheckpointError(f"checkpoint {directory}/{step} is corrupt ({_reason(e)})") from None
  return state, meta


@dataclasses.dataclass(frozen=True)
class Agent:
  """A trained agent rebuilt from one checkpoint."""

  config: config_lib.Config
  networks: networks_lib.Networks
  params: networks_lib.Params
  obs_stats: normalizer.RunningStats
  meta: dict  # the checkpoint's metadata
  checkpoint: str  # the step's folder
  step: int


def load_agent(path: str) -> Agent:
  """Rebuilds config, networks, parameters and normaliser from a run, checkpoints or step folder.

  The one checkpoint -> agent loader (`load_policy` and the evaluate CLI). Raises CheckpointError
  (one line) for anything unusable: missing, incomplete, corrupt, or not holding a policy of the
  sizes its config names. A vmapped-seeds run gives its first seed.
  """
  directory, step, _ = read_meta(path)
  where = os.path.join(directory, str(step))
  raw, meta = restore_raw(where)
  try:
    config = config_lib.from_dict(meta["config"])
  except (KeyError, TypeError):
    raise CheckpointError(f"checkpoint {where} holds no config") from None
  except config_lib.ConfigError as e:
    raise CheckpointError(f"checkpoint {where} has an unusable config: {e}") from None
  try:
    sizes = int(meta["observation_size"]), int(meta["action_size"])
    params = networks_lib.Params(policy=raw["params"]["policy"], value=raw["params"]["value"])
    stats = normalizer.RunningStats(**raw["obs_stats"])
  except (KeyError, TypeError, ValueError):
    raise CheckpointError(
      f"checkpoint {where} holds no policy (parameters, normaliser or sizes missing)"
    ) from None
  networks = networks_lib.make_networks(*sizes, config.hidden_sizes, config.init_std)
  if config.num_seeds > 1:  # a vmapped-seeds run: take the first seed
    params, stats = jax.tree.map(lambda x: x[0], (params, stats))
  expected = jax.eval_shape(networks.init, jax.random.PRNGKey(0))
  shapes = lambda tree: sorted(
    (jax.tree_util.keystr(k), np.shape(x)) for k, x in jax.tree_util.tree_leaves_with_path(tree)
  )
  if shapes(expected) != shapes(params):
    raise CheckpointError(
      f"checkpoint {where}: its network parameters do not match the sizes of its config"
    )
  return Agent(config, networks, params, stats, meta, where, step)


def make_policy(agent: Agent, deterministic: bool = True):
  """policy_fn(obs [..., O], key=None) -> action [..., A]: brax's make_inference_fn.

  The mean (or, not `deterministic`, a sample: it needs a key) of the Gaussian policy on the
  observation normalised with the saved statistics, in the normalised action box.
  """

  def policy_fn(obs, key=None):
    mean, std = agent.networks.policy(agent.params, normalizer.normalize(agent.obs_stats, obs))
    if deterministic:
      return mean
    return networks_lib.sample_action(key, mean, std)

  return policy_fn


def load_policy(path: str, deterministic: bool = True):
  """Rebuilds a policy from a checkpoint directory alone (its saved config names the sizes).

  Returns (policy_fn, config): `make_policy` of `load_agent(path)`.
  """
  agent = load_agent(path)
  return make_policy(agent, deterministic), agent.config
