"""A run's folder: its name, layout, owner, record (config.json), status and the hints about it.

    runs/<name>/
      .lock                the owner's lock (fcntl.flock; the kernel drops it when the owner dies)
      config.json          the run's settings and mode: what --resume reads back
      checkpoints/ metrics.jsonl metrics.csv tb/ final_metrics.json     modes tpo and ppo
      ppo/ tpo/ summary.json                                             mode pair, one branch each

A run has one owner at a time: `own` takes an exclusive, non-blocking lock on `.lock`; a second
process (a second --resume, a sweep over the same folder) is refused in one line naming the
first one's pid. Files a refused or killed start can leave (the lock file, a write probe, a
temporary) are `leftovers`: a folder holding only those counts as empty, so neither the plain
command nor --resume is blocked by them.

A branch (or a single-branch run) is *done* when its final_metrics.json is written at its last
iteration (`branch_done`); a pair run when both branches are (`status`). train, sweep and report
all ask here.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import sys
import time

from tpo_jax import config as config_lib

LOCK = ".lock"
PROBE = ".write-test-"
TMP_SUFFIX = ".tmp"
RECORD = "config.json"
FINAL = "final_metrics.json"
SUMMARY = "summary.json"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]*$")


class RunError(RuntimeError):
  """A run that cannot start or go on; one line for the user (train.TrainError is this class)."""


# ------------------------------------------------------------------------------------------------
# Names and layout.


def check_name(name: str) -> None:
  """A run name is one folder under run_dir: never a path, never outside it."""
  if not _NAME.match(name) or name in (".", ".."):
    raise config_lib.ConfigError(
      f"--name {name!r}: use letters, digits and . _ - = + only, starting with a letter or "
      f"digit (one folder under run_dir; no '/', no '..')"
    )


def path_for(config: config_lib.Config, name: str | None) -> str:
  """The absolute run directory (not created); a generated name when `name` is None."""
  if name is None:
    name = f"{config.env}-{config.preset}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
  check_name(name)
  return os.path.abspath(os.path.join(config.run_dir, name))


def is_leftover(name: str) -> bool:
  """A file a refused, failed or killed start may leave: never part of a run."""
  return name == LOCK or name.startswith(PROBE) or name.endswith(TMP_SUFFIX)


def has_contents(path: str) -> bool:
  """Whether a folder holds anything of a run (leftovers do not count)."""
  return os.path.isdir(path) and any(not is_leftover(n) for n in os.listdir(path))


def check_reusable(run_dir: str, resume: bool) -> None:
  """An existing run directory is reused only with --resume; --resume needs one."""
  exists = has_contents(run_dir)
  if exists and not resume:
    raise RunError(
      f"run directory {run_dir} already exists; continue it with --resume: "
      f"{resume_command(run_dir)}; or pick another --name"
    )
  if resume and not exists:
    raise RunError(f"--resume: run directory {run_dir} does not exist")


def make_dirs(path: str) -> None:
  """os.makedirs, and a probe write: a read-only or full disk is one line (RunError)."""
  # A name of this process's own: processes sharing a run directory probe it at once.
  probe = os.path.join(path, f"{PROBE}{os.getpid()}")
  try:
    os.makedirs(path, exist_ok=True)
    try:
      with open(probe, "w") as f:
        f.write("ok")
    finally:
      with contextlib.suppress(FileNotFoundError):
        os.remove(probe)
  except OSError as e:
    raise RunError(f"cannot write to run directory {path}: {e.strerror or e}") from None


def remove_if_unused(path: str | None) -> None:
  """Removes a run directory a refused start created, if it holds nothing but leftovers."""
  if not path or not os.path.isdir(path) or has_contents(path):
    return
  for name in os.listdir(path):
    with contextlib.suppress(OSError):
      os.remove(os.path.join(path, name))
  with contextlib.suppress(OSError):
    os.rmdir(path)


def write_json(path: str, data) -> None:
  """Writes JSON atomically (a temporary, then os.replace): never a partial or empty file."""
  tmp = path + TMP_SUFFIX
  try:
    with open(tmp, "w") as f:
      json.dump(data, f, indent=2)
    os.replace(tmp, path)
  except BaseException:
    with contextlib.suppress(OSError):
      os.remove(tmp)
    raise


def write_record(run_dir: str, record: dict) -> None:
  """The run's config.json (config fields, mode, restore, resumes): written once per start."""
  write_json(os.path.join(run_dir, RECORD), record)


def read_record(run_dir: str) -> dict:
  """A run's config.json: its config fields plus mode (and restore, resumes) as it started.

  Runs made before the mode was recorded: a pair run is recognised by its ppo/ branch, and a
  single-branch run by its phases.
  """
  path = os.path.join(run_dir, RECORD)
  mode = None
  if not os.path.isfile(path) and os.path.isfile(os.path.join(run_dir, "ppo", RECORD)):
    path, mode = os.path.join(run_dir, "ppo", RECORD), "pair"
  if not os.path.isfile(path):
    why = "does not exist" if not os.path.isdir(run_dir) else "holds no config.json"
    raise RunError(
      f"--resume: run directory {run_dir} {why}; nothing to resume (start it without --resume)"
    )
  try:
    with open(path) as f:
      record = json.load(f)
  except (OSError, ValueError) as e:
    raise RunError(f"--resume: cannot read {path} ({e})") from None
  if not isinstance(record, dict):
    raise RunError(f"--resume: {path} is not a run's config")
  if mode is None:
    mode = record.get("mode") or {("ppo",): "ppo", ("ppo", "tpo"): "tpo"}.get(
      tuple(record.get("phases") or ()), "pair"
    )
  return {**record, "mode": mode}


def latest_iteration(run_dir: str) -> int:
  """The newest complete checkpoint iteration of a run, over its branches (0: none)."""
  from tpo_jax import checkpoint as checkpoint_lib

  steps = [
    checkpoint_lib.latest_complete(os.path.join(run_dir, *sub, "checkpoints"))
    for sub in ((), ("ppo",), ("tpo",))
  ]
  return max([s for s in steps if s is not None], default=0)


# ------------------------------------------------------------------------------------------------
# The owner: one process at a time.


class Owner:
  """The lock on a run directory, held until `release` (or the process's death)."""

  def __init__(self, run_dir: str, fd: int | None, created: bool):
    self.run_dir, self._fd, self.created = run_dir, fd, created

  def release(self) -> None:
    if self._fd is not None:
      os.close(self._fd)  # closing the file drops the flock
      self._fd = None

  def discard(self) -> None:
    """For a start that is refused after taking the lock: release it, and remove the folder if
    this start made it and left nothing of a run in it."""
    self.release()
    if self.created:
      remove_if_unused(self.run_dir)


def _holder(path: str) -> str:
  try:
    with open(path) as f:
      pid = f.read().split()[0]
  except (OSError, IndexError):
    return "another process"
  return f"another process (pid {pid})"


def lock(run_dir: str, created: bool = False) -> Owner:
  """Takes the run directory's lock (the folder must exist); RunError when another holds it.

  A lock file that a dead process left is no obstacle: the kernel released its lock.
  """
  path = os.path.join(run_dir, LOCK)
  try:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
  except OSError as e:
    raise RunError(f"cannot write to run directory {run_dir}: {e.strerror or e}") from None
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except OSError:
    os.close(fd)
    raise RunError(
      f"run directory {run_dir} is in use by {_holder(path)}; wait for it to finish, or stop "
      f"it (Ctrl-C saves a checkpoint) and resume"
    ) from None
  with contextlib.suppress(OSError):  # the pid is for the message above; a full disk skips it
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
  return Owner(run_dir, fd, created)


@contextlib.contextmanager
def own(run_dir: str):
  """Makes the folder if needed and holds its lock for the block (sweep runs use it)."""
  created = not os.path.isdir(run_dir)
  make_dirs(run_dir)
  owner = lock(run_dir, created)
  try:
    yield owner
  finally:
    owner.release()


def prepare(config: config_lib.Config, name: str | None, resume: bool) -> Owner:
  """Makes (or reuses, with --resume) the run directory and takes its lock.

  Under the lock the folder is checked again, so two starts of one new name cannot both pass.
  A refused start removes the folder it made.
  """
  run_dir = path_for(config, name)
  check_reusable(run_dir, resume)  # before making anything
  created = not os.path.isdir(run_dir)
  try:
    make_dirs(run_dir)
  except RunError:
    remove_if_unused(run_dir if created else None)
    raise
  owner = lock(run_dir, created)
  try:
    check_reusable(run_dir, resume)
  except RunError:
    owner.discard()
    raise
  return owner


def prepare_shared(config: config_lib.Config, name: str | None, resume: bool) -> Owner:
  """`prepare` for a run of one or several processes (jax.distributed) sharing one folder.

  Process 0 alone checks, makes and locks the directory, and holds the lock for the run: it is
  the one writer of the run's files, and one lock per run keeps out a second launch of the whole
  group (its process 0 is refused; the others follow it). The others accept the directory once
  process 0 has, and fail with it (one line, no hang) when process 0 refuses it. A multi-process
  run needs --name, since a generated name has a timestamp the processes could disagree on.
  """
  import jax

  if jax.process_count() == 1:
    return prepare(config, name, resume)
  import numpy as np
  from jax.experimental import multihost_utils

  if name is None:
    raise config_lib.ConfigError(
      "a multi-process run needs --name: every process must name the same run directory"
    )
  refused, owner = None, Owner(path_for(config, name), None, False)
  if jax.process_index() == 0:
    try:
      owner = prepare(config, name, resume)
    except (RunError, OSError) as e:
      refused = e
  # Every process learns whether process 0 accepted the directory (a collective: all call it).
  ok = multihost_utils.broadcast_one_to_all(np.int32(refused is None))
  if refused is not None:
    raise refused
  if not ok:
    raise RunError(f"process 0 refused the run directory of --name {name} (see its error)")
  return owner


# ------------------------------------------------------------------------------------------------
# Status: one definition of done.


def _final_iteration(branch_dir: str) -> int | None:
  """The iteration of a branch's final_metrics.json; -1 when it names none (older runs)."""
  path = os.path.join(branch_dir, FINAL)
  if not os.path.isfile(path):
    return None
  try:
    with open(path) as f:
      row = json.load(f)
  except (OSError, ValueError):
    return None
  it = row.get("train/iteration") if isinstance(row, dict) else None
  return -1 if it is None else int(it)


def branch_done(branch_dir: str, num_iterations: int) -> bool:
  """A branch (or single-branch run) is done when its final metrics are those of its last
  iteration: an extended run (--resume --total_steps) is not done at its old end."""
  it = _final_iteration(branch_dir)
  return it is not None and (it == -1 or it >= num_iterations)


def branches(mode: str) -> tuple[str, ...]:
  """The subfolders holding a run's branches: ppo/ and tpo/ in pair mode, the run itself else."""
  return ("ppo", "tpo") if mode == "pair" else ("",)


def status(run_dir: str, mode: str, num_iterations: int) -> str:
  """'done', 'resume' (a checkpoint to go on from) or 'new'."""
  from tpo_jax import checkpoint as checkpoint_lib

  dirs = [os.path.join(run_dir, b) for b in branches(mode)]
  if all(branch_done(d, num_iterations) for d in dirs):
    return "done"
  started = any(
    checkpoint_lib.latest_complete(os.path.join(d, "checkpoints")) is not None for d in dirs
  )
  return "resume" if started else "new"


def write_summary(run_dir: str, switch: int, critic: float | None) -> dict:
  """A finished pair run's summary.json: both branches' final metrics (the one writer)."""
  summary = {}
  for b in ("ppo", "tpo"):
    with open(os.path.join(run_dir, b, FINAL)) as f:
      summary[b] = json.load(f)
  summary.update(switch_iteration=switch, critic_explained_variance_at_switch=critic)
  write_json(os.path.join(run_dir, SUMMARY), summary)
  return summary


# ------------------------------------------------------------------------------------------------
# Hints that run as printed.


def python_command() -> str:
  """This interpreter (the venv's): relative when inside the current folder, else absolute. A
  bare `python` is, in a fresh shell, the system's, without jax."""
  exe = os.path.abspath(sys.executable)
  rel = os.path.relpath(exe)
  return rel if not rel.startswith("..") else exe


def command(module: str) -> str:
  """`<this python> -m tpo_jax.<module>`: a command that runs as printed."""
  return f"{python_command()} -m tpo_jax.{module}"


def resume_command(run_dir: str) -> str:
  """The command that continues `run_dir` exactly, whatever flags started it."""
  root, name = os.path.split(os.path.abspath(run_dir))
  cmd = f"{command('train')} --resume --name {name}"
  if root != os.path.abspath(config_lib.BASE.run_dir):
    cmd += f" --run_dir {root}"
  return cmd


def checkpoint_note(run_dir: str, mode: str) -> str:
  """Which checkpoints a run holds, in words."""
  from tpo_jax import checkpoint as checkpoint_lib

  notes = []
  for b in branches(mode):
    step = checkpoint_lib.latest_complete(os.path.join(run_dir, b, "checkpoints"))
    if step is not None:
      notes.append(f"{b + ' ' if b else ''}checkpoint {step}")
  if not notes:
    return "before the first checkpoint"
  return f"{' and '.join(notes)} saved in {run_dir}"


def resume_point(run_dir: str, mode: str, config: config_lib.Config) -> str:
  """Where a resume of the run continues from, in words."""
  from tpo_jax import checkpoint as checkpoint_lib

  latest = lambda b: checkpoint_lib.latest_complete(os.path.join(run_dir, b, "checkpoints"))
  if mode == "pair" and branch_done(os.path.join(run_dir, "ppo"), config.num_iterations):
    tpo = latest("tpo")
    if tpo is not None:
      return f"the TPO branch from its checkpoint {tpo}"
    return f"the TPO branch from PPO's checkpoint {config.switch_iteration}"
  step = latest("ppo" if mode == "pair" else "")
  branch = "the PPO branch " if mode == "pair" else ""
  if step is None:
    return f"{branch}from the beginning".lstrip()
  return f"{branch}from checkpoint {step}"


def saved_note(run_dir: str, mode: str, config: config_lib.Config) -> str:
  """What is saved, where a resume continues, and the command."""
  return (
    f"{checkpoint_note(run_dir, mode)}; a resume continues "
    f"{resume_point(run_dir, mode, config)}: {resume_command(run_dir)}"
  )


def interrupted_note(run_dir: str, mode: str, config: config_lib.Config) -> str:
  """The line after Ctrl-C."""
  return f"interrupted: {saved_note(run_dir, mode, config)}"


def next_steps(run_dir: str, mode: str) -> str:
  """Where the results are and the commands to look at them, for the end of a run."""
  rel = os.path.relpath(run_dir)
  rel = run_dir if rel.startswith("..") else rel
  agent = os.path.join(rel, "tpo") if mode == "pair" else rel
  files = (
    "ppo/ tpo/ summary.json"
    if mode == "pair"
    else "config.json metrics.csv metrics.jsonl tb/ checkpoints/ final_metrics.json"
  )
  return (
    f"results: {rel}/ ({files})\n"
    f"next:  {command('evaluate')} {agent} --episodes 10 --render episode.html\n"
    f"       make tensorboard RUN={rel}"
  )
