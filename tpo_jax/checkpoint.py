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

FORMAT_VERSION = 1
MANIFEST = "files.json"  # beside state/ and meta/ in each step folder


class CheckpointError(RuntimeError):
  """A checkpoint that cannot be used; the message is one line for the user."""


def _is_step_dir(path: str) -> bool:
  """A step's folder holds this module's `state` item (orbax's own files are not read)."""
  return os.path.isdir(os.path.join(path, "state"))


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
  step = latest_complete(directory)
  if step is None:
    raise CheckpointError(f"no complete checkpoint under {path}")
  return directory, step


def complete_steps(directory: str) -> list[int]:
  """The steps orbax has finalised under a checkpoints folder (`all_steps`), oldest first."""
  if not os.path.isdir(directory):
    return []
  manager = ocp.CheckpointManager(directory)
  try:
    return sorted(manager.all_steps())
  finally:
    manager.close()


def latest_complete(directory: str) -> int | None:
  """The newest fully written step under a checkpoints folder, or None."""
  steps = complete_steps(directory)
  return steps[-1] if steps else None


def _clean_temporaries(directory: str) -> None:
  """Removes the folders an interrupted save left behind (orbax's `cleanup_tmp_directories`)."""
  if not os.path.isdir(directory):
    return
  options = ocp.CheckpointManagerOptions(create=False, cleanup_tmp_directories=True)
  manager = ocp.CheckpointManager(directory, options=options)
  manager.wait_until_finished()  # the clean-up runs in the background until waited on
  manager.close()
  # ...and may not be done when close() returns on a loaded machine (seen once in a full test
  # run): remove what is left by orbax's naming of a temporary step, so the outcome is certain.
  for name in os.listdir(directory):
    if ".orbax-checkpoint-tmp" in name:
      shutil.rmtree(os.path.join(directory, name), ignore_errors=True)


def _fill_empty(x):
  """orbax refuses zero-size arrays, and MJX data has some (hopper's `act`): store one element."""
  return np.zeros((1,), x.dtype) if np.size(x) == 0 else x


class Checkpointer:
  """Saves and restores TrainState pytrees under one run's `checkpoints/` folder."""

  def __init__(self, directory: str, max_to_keep: int = 3, keep_steps: tuple[int, ...] = ()):
    self.directory = os.path.abspath(directory)
    # Keep the latest `max_to_keep`, plus named steps forever (the PPO checkpoint at the switch).
    policy = pp.AnyPreservationPolicy(
      [pp.LatestN(max_to_keep)] + ([pp.CustomSteps(list(keep_steps))] if keep_steps else [])
    )
    # Temporaries an interrupted save left behind are removed on open (by the primary process).
    options = ocp.CheckpointManagerOptions(
      create=True,
      enable_async_checkpointing=False,
      preservation_policy=policy,
      cleanup_tmp_directories=True,
    )
    self._manager = ocp.CheckpointManager(self.directory, options=options)
    self._manager.wait_until_finished()

  def save(self, step: int, state: Any, meta: dict) -> None:
    """Saves `step`; on any failure (e.g. a full disk) removes what it wrote and raises
    CheckpointError naming the step that is kept."""
    meta = {**meta, "format_version": FORMAT_VERSION, "step": int(step)}
    state = jax.tree.map(_fill_empty, _stored_fields(state))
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
  """Raises CheckpointError (one line) if a step's files differ from what was saved. Reads only
  files, never orbax: nothing is compiled and no array is built. Steps saved before manifests
  existed are not checked."""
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
  for step in reversed(complete_steps(directory)):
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

  Checks that orbax finalised the step and verifies its files against its manifest (`verify`),
  so that a damaged checkpoint is reported here, in one line, before anything is compiled.
  """
  directory, step = resolve(path)
  step_dir = os.path.join(directory, str(step))
  if step not in complete_steps(directory):
    raise CheckpointError(f"checkpoint {step_dir} is incomplete (its save never finished)")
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


def expected_meta(config: config_lib.Config, env) -> dict:
  """What a checkpoint must match to continue `config` on `env`: the compatibility keys, listed
  here only (saved in every step's meta, compared by `check_compatible`)."""
  return {
    "env": config.env,
    "observation_size": env.observation_size,
    "action_size": env.action_size,
    "hidden_sizes": list(config.hidden_sizes),
    "num_envs": config.num_envs,
    "num_seeds": config.num_seeds,
  }


def check_compatible(meta: dict, expected: dict, path: str) -> None:
  """Refuses a checkpoint whose values of `expected`'s keys (`expected_meta`) differ."""
  for key in expected:
    saved, want = meta.get(key), expected.get(key)
    if isinstance(saved, list):
      saved = tuple(saved)
    if isinstance(want, list):
      want = tuple(want)
    if saved != want:
      raise CheckpointError(
        f"checkpoint {path} does not match this run: {key} is {saved} there, {want} here"
      )


def _stored_fields(state: Any) -> Any:
  """What a checkpoint stores of `state`: a dataclass (TrainState) as the dict of its fields, less
  those that are None (an option's field that is off, `TrainState.average`), so a state saved
  with the option off has the layout of one saved before the field existed; other trees as
  they are."""
  if not dataclasses.is_dataclass(state):
    return state
  fields = {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
  return {name: value for name, value in fields.items() if value is not None}


def restore(path: str, target: Any, expected: dict, meta: dict | None = None) -> tuple[Any, dict]:
  """Restores the full state at `path` into the structure of `target` (a TrainState). `meta`:
  what `read_meta(path)` returned, if the caller has verified the step already (once per load)."""
  if meta is None:
    directory, step, meta = read_meta(path)
  else:
    directory, step = resolve(path)
  check_compatible(meta, expected, path)
  stored = _stored_fields(target)
  abstract = jax.tree.map(lambda x: ocp.utils.to_shape_dtype_struct(_fill_empty(x)), stored)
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
  if dataclasses.is_dataclass(target):
    state = target.replace(**state)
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


def restore_raw(path: str, meta: dict | None = None) -> tuple[dict, dict]:
  """The saved state as nested dicts of arrays (no target needed), and its meta.

  Every array comes back on this process's first device, whatever the device count of the run
  that saved it (orbax refuses a checkpoint saved on another topology without a target, so the
  target is built from the saved shapes and dtypes). `meta`: what `read_meta(path)` returned
  already (the step is then not verified a second time).
  """
  if meta is None:
    directory, step, meta = read_meta(path)
  else:
    directory, step = resolve(path)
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
