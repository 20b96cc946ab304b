"""`python -m tpo_jax.train --env ant`: the host loop around the jitted train step.

Modes:
  pair (default)  PPO for the whole budget, checkpointed at the switch point ρ·N, then TPO
                  branched from that checkpoint: the paper's side-by-side comparison (Fig. 2).
  tpo             Algorithm 1 alone: PPO up to ρ·N, then tree search, in one program.
  ppo             PPO alone.

Everything here is the thin shell: config and run-directory checks (before any compile), the
progress bar, metrics, evaluation and checkpoints. The pure part is `train_step.py`.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import signal
import sys
import threading
import time
import types
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from tpo_jax import checkpoint as checkpoint_lib
from tpo_jax import cli, envs, logger, parallel
from tpo_jax import config as config_lib
from tpo_jax import run_dir as run_dir_lib

MODES = ("pair", "tpo", "ppo")


# A run that cannot start or go on; one line for the user (the same class as run_dir's).
TrainError = run_dir_lib.RunError


class NonFiniteError(TrainError):
  pass


# ------------------------------------------------------------------------------------------------
# Command line.

# Settings a resumed run may change; every other one comes from the run's own config.json.
# total_steps extends (or shortens) a run, as long as the switch point it moves has not been
# reached; the others do not touch the training state (num_devices re-splits the same batch).
RESUMABLE = ("total_steps", "checkpoint_every", "max_to_keep", "num_devices")
# Keys of a run's config.json beside the config fields.
RECORD_KEYS = ("mode", "phases", "restore", "resumes")

_EPILOG = """\
modes:
  pair   PPO for the whole budget, checkpointed at the switch point rho*N, then TPO branched
         from that checkpoint (the paper's side-by-side comparison; default)
  tpo    Algorithm 1 alone: PPO up to rho*N, then tree search, in one program
  ppo    PPO alone

{presets}

examples (this python; in the repository, `make train ARGS="..."` runs the same):
  {train} --env point --preset smoke --name try
  {train} --env ant --dry-run            # the plan and its cost, nothing started
  {train} --resume --name try            # every setting from runs/try/config.json
  {train} --resume --name try --total_steps 1e6   # extend it
  {train} --env hopper --mode tpo --restore runs/<run>/ppo/checkpoints/976

A resumed run takes every setting from its own config.json; only these may change:
{resumable}. Negative values parse in both forms: --learning_rate -1e-3 and --learning_rate=-1e-3.
A boolean field is a switch: --mean_child, --no-mean_child (or --mean_child true|false).
"""


def build_parser() -> argparse.ArgumentParser:
  p = cli.Parser(
    prog=run_dir_lib.command("train"),
    usage="%(prog)s [--env ENV] [--preset PRESET] [--mode MODE] [--name NAME] "
    "[--resume] [--dry-run] [--FIELD VALUE ...]",
    description="Trains PPO, then TPO (tree search policy optimisation), on one "
    "task. Every config field is a flag.",
    epilog=_EPILOG.format(
      presets=cli.presets_text(),
      resumable=", ".join(RESUMABLE),
      train=run_dir_lib.command("train"),
    ),
  )
  p.add_argument(
    "--env", default=None, metavar="ENV", help=f"the task: {', '.join(envs.ALL_ENVS)} (default ant)"
  )
  p.add_argument(
    "--preset",
    default=None,
    metavar="PRESET",
    help=f"base settings: {', '.join(config_lib.PRESETS)} (default paper; below)",
  )
  p.add_argument(
    "--mode", default=None, metavar="MODE", help=f"{', '.join(MODES)} (default pair; below)"
  )
  p.add_argument(
    "--name",
    default=None,
    help="run folder under run_dir: letters, digits and . _ - = + "
    "(default <env>-<preset>-s<seed>-<time>)",
  )
  p.add_argument(
    "--resume",
    action="store_true",
    help="continue the run --name from its newest intact checkpoint, with its own saved settings",
  )
  p.add_argument(
    "--restore",
    default=None,
    metavar="CHECKPOINT",
    help="start from another run's checkpoint (e.g. a PPO one; modes tpo and ppo)",
  )
  p.add_argument(
    "--config",
    default=None,
    metavar="FILE.json",
    help="JSON object of config fields; flags on the command line override it",
  )
  p.add_argument("--no-progress", action="store_true", help="no progress bar")
  p.add_argument(
    "--dry-run",
    action="store_true",
    help="check everything a start checks (settings, --restore, --resume, the run folder, the "
    "devices) and print the config, the plan and its cost; nothing is created or compiled",
  )
  p.add_argument(
    "--distributed",
    action="store_true",
    help="multi-host: join the other processes first (docs/multi_gpu.md)",
  )
  cli.add_config_flags(p, skip=("env", "preset"))
  return p


def _explicit(args: argparse.Namespace) -> dict:
  """The config fields the command line sets (the --config file's, then the flags')."""
  overrides = config_lib.load_file(args.config) if args.config else {}
  for flag in ("env", "preset"):
    given, in_file = getattr(args, flag), overrides.get(flag)
    if given is not None and in_file is not None and given != in_file:
      raise config_lib.ConfigError(
        f"--config {args.config} sets {flag} {in_file!r} and the "
        f"command line --{flag} {given!r}; give it once"
      )
  for name in config_lib.FIELDS:
    value = getattr(args, name, None)
    if value is not None:
      overrides[name] = value
  return overrides


def parse(argv: list[str]) -> tuple[argparse.Namespace, config_lib.Config]:
  """Parses flags into (args, effective config); raises ConfigError with one line.

  With --resume the config is the run's own (read from its config.json, `resume_config`), and
  args.mode is the run's mode. args.resume_changes lists the settings this resume changes.
  """
  args = build_parser().parse_args(argv)
  if args.mode is not None and args.mode not in MODES:
    raise config_lib.ConfigError(f"unknown mode {args.mode!r}; valid modes: {', '.join(MODES)}")
  if args.resume and args.restore:
    raise config_lib.ConfigError("use either --resume (this run) or --restore (another run)")
  if args.resume and not args.name:
    raise config_lib.ConfigError("--resume needs --name of the run to continue")
  if args.name is not None:
    run_dir_lib.check_name(args.name)
  overrides = _explicit(args)
  args.resume_changes, args.record = {}, {}
  if args.resume:
    config, args.record, args.resume_changes = resume_config(args, overrides)
    args.mode = args.record["mode"]
    return args, config
  env = overrides.pop("env", None) or "ant"
  preset = overrides.pop("preset", None) or "paper"
  args.mode = args.mode or "pair"
  if args.mode == "pair" and args.restore:
    raise config_lib.ConfigError(
      "--restore is for --mode tpo or ppo; pair mode makes its own checkpoint"
    )
  return args, config_lib.make(env, preset, overrides)


def resume_config(
  args: argparse.Namespace, overrides: dict
) -> tuple[config_lib.Config, dict, dict]:
  """(config, record, changes) of the run to resume, from its config.json and the flags.

  A flag that would change a setting outside RESUMABLE is refused (one line); so are env, preset
  or mode flags that differ from the run's. `changes` is {field: (old, new)}.
  """
  root = overrides.get("run_dir") or config_lib.BASE.run_dir
  run_dir = os.path.abspath(os.path.join(root, args.name))
  record = run_dir_lib.read_record(run_dir)
  fields = set(config_lib.FIELDS)
  unknown = [k for k in record if k not in fields and k not in RECORD_KEYS]
  if unknown:
    raise TrainError(f"--resume: {run_dir}/config.json has unknown setting {unknown[0]!r}")
  try:
    saved = config_lib.from_dict({k: v for k, v in record.items() if k in fields})
  except config_lib.ConfigError as e:
    raise TrainError(f"--resume: {run_dir}/config.json is not usable: {e}") from None
  conflicts = (
    [f"mode ({record['mode']} there, {args.mode} here)"]
    if (args.mode is not None and args.mode != record["mode"])
    else []
  )
  # Where the run is found now is no setting of it (a moved or copied run keeps its own folder).
  overrides = {**overrides, "run_dir": root}
  try:
    config = config_lib.with_overrides(saved, overrides, "the command line")
  except config_lib.ConfigError as e:
    raise config_lib.ConfigError(f"--resume: {e}") from None
  changes = {
    f: (saved.get(f), config.get(f))
    for f in sorted(fields)
    if f != "run_dir" and saved.get(f) != config.get(f)
  }
  conflicts += [
    f"{f} ({old!r} there, {new!r} here)" for f, (old, new) in changes.items() if f not in RESUMABLE
  ]
  if conflicts:
    raise config_lib.ConfigError(
      f"--resume takes every setting from {run_dir}/config.json, and these flags differ: "
      f"{', '.join(conflicts)}; drop them (only {', '.join(RESUMABLE)} may change on resume), "
      f"or start a new run under another --name"
    )
  done = run_dir_lib.latest_iteration(run_dir)
  if config.num_iterations < done:
    raise config_lib.ConfigError(
      f"--resume: total_steps {config.total_steps} is {config.num_iterations} iterations, but "
      f"the run has a checkpoint at iteration {done} already"
    )
  if (
    record["mode"] != "ppo"
    and config.switch_iteration != saved.switch_iteration
    and done >= min(config.switch_iteration, saved.switch_iteration)
  ):
    raise config_lib.ConfigError(
      f"--resume: total_steps {config.total_steps} moves the switch point from iteration "
      f"{saved.switch_iteration} to {config.switch_iteration}, and the run is past it "
      f"(iteration {done}); keep total_steps, or start a new run"
    )
  return config, record, changes


def _is_primary() -> bool:
  """Process 0 of a multi-process run (or the only process) writes the run's files."""
  return jax.process_index() == 0


class _NoMetrics:
  """The metrics writer of processes other than 0: they log nothing."""

  def write(self, step, metrics) -> None:
    pass

  def close(self) -> None:
    pass


# ------------------------------------------------------------------------------------------------
# Training.


_expected_meta = checkpoint_lib.expected_meta


def _host_row(metrics: dict, seeds: int) -> dict:
  """Host floats: the mean over seeds, and with several seeds each seed's returns too."""
  row = {k: float(np.mean(v)) for k, v in metrics.items()}
  if seeds > 1:
    for k in ("train/return", "eval/return", AVERAGE_PREFIX + "return"):
      if k in metrics:
        row.update({f"{k}/seed{i}": float(v) for i, v in enumerate(np.ravel(metrics[k]))})
  return row


# The search ranks children by r + gamma v(s'): a TPO phase that starts while the critic explains
# little of the return follows it astray (docs/fidelity.md). Below this mean explained variance of
# the last CRITIC_WINDOW PPO iterations, the switch prints a note.
CRITIC_READY = 0.3
CRITIC_WINDOW = 5


def critic_at_switch(rows: list[dict], switch: int) -> float | None:
  """Mean `value/explained_variance` of the PPO iterations switch - CRITIC_WINDOW + 1 .. switch
  (metrics rows, 1-based `train/iteration`); None when none of them is logged."""
  evs = [
    r["value/explained_variance"]
    for r in rows
    if switch - CRITIC_WINDOW < r.get("train/iteration", 0) <= switch
    and "value/explained_variance" in r
  ]
  return float(np.mean(evs)) if evs else None


def branch_critic_at_switch(ppo_dir: str, switch: int) -> float | None:
  """`critic_at_switch` of a pair run's PPO branch, from its metrics.jsonl."""
  with open(os.path.join(ppo_dir, "metrics.jsonl")) as f:
    return critic_at_switch([json.loads(line) for line in f if line.strip()], switch)


def critic_note(explained_variance: float | None) -> str | None:
  """The one-line note for a switch with an unready critic, or None."""
  if explained_variance is None or explained_variance >= CRITIC_READY:
    return None
  return (
    f"note: at the switch the critic explains {explained_variance:.2f} of the return's variance "
    f"(value/explained_variance, last {CRITIC_WINDOW} PPO iterations); the search ranks children "
    f"by r + gamma v(s'), so TPO may follow a critic that has not learned the task yet "
    f"(docs/fidelity.md); more PPO steps before the switch give it time"
  )


def _uses_search(phases, iteration: int, switch_iteration: int) -> bool:
  """Algorithm 1, line 2: iteration i (0-based) is a TPO iteration iff i >= ρ·N."""
  if "tpo" not in phases:
    return False
  return tuple(phases) == ("tpo",) or iteration >= switch_iteration


def _resume_source(ckpt_dir: str, restore: str | None) -> str | None:
  """What a resumed run starts from: its newest intact checkpoint (damaged newer ones are moved
  to damaged_checkpoints/, saying so), else `restore`, else nothing (the beginning)."""
  step, damaged = checkpoint_lib.newest_intact(ckpt_dir)
  if damaged and step is None:
    raise TrainError(
      f"--resume: every checkpoint in {ckpt_dir} is corrupt ({damaged[0][1]}); nothing was "
      f"changed; to start this run again from the beginning, move {ckpt_dir} away and resume"
    )
  for bad, why in damaged:
    where = checkpoint_lib.set_aside(ckpt_dir, bad)
    print(f"resume: {why}; moved it to {where}; falling back to checkpoint {step}", flush=True)
  if step is not None:
    print(f"resume: continuing from checkpoint {step} ({ckpt_dir}/{step})", flush=True)
    return os.path.join(ckpt_dir, str(step))
  if restore:
    print(f"resume: no checkpoint in {ckpt_dir} yet; starting again from {restore}", flush=True)
    return restore
  print(
    f"resume: no checkpoint in {ckpt_dir} yet; starting the run from the beginning with its "
    f"saved config",
    flush=True,
  )
  return None


def duration(seconds: float) -> str:
  """`3.2 h`, `14 min` or `40 s`."""
  if seconds >= 3600:
    return f"{seconds / 3600:.1f} h"
  if seconds >= 60:
    return f"{seconds / 60:.0f} min"
  return f"{seconds:.0f} s"


def eval_iterations(num_iterations: int, num_evals: int) -> set[int]:
  """The evaluation schedule: num_evals iterations (1-based), evenly spaced, the last at the end."""
  return {int(round(num_iterations * (i + 1) / num_evals)) for i in range(num_evals)}


_LOSS_PREFIXES = ("ppo/", "tpo/", "sgd/")


def check_finite(row: dict, iteration: int, ckpt_dir: str) -> None:
  """Stops the run (NonFiniteError) on a non-finite loss or gradient statistic."""
  bad = [k for k in row if k.startswith(_LOSS_PREFIXES) and not math.isfinite(row[k])]
  if not bad:
    return
  good = checkpoint_lib.latest_complete(ckpt_dir)
  kept = (
    f"the last good checkpoint, iteration {good}, is kept in {ckpt_dir}"
    if good is not None
    else "no checkpoint was saved before it"
  )
  raise NonFiniteError(
    f"non-finite {', '.join(bad)} at iteration {iteration}; {kept}; a resume would repeat it: "
    f"start a new run (another --name) with other settings, e.g. a lower learning_rate"
  )


def _default_sigint() -> None:
  """Gives SIGINT back its default action (the kernel ends the process at once). libc's signal()
  through ctypes: Python's signal.signal works in the main thread only, and that one is busy."""
  libc = ctypes.CDLL(None)
  libc.signal.restype = ctypes.c_void_p
  libc.signal.argtypes = (ctypes.c_int, ctypes.c_void_p)
  libc.signal(int(signal.SIGINT), 0)  # 0 is SIG_DFL


class SigintGuard:
  """Ctrl-C during training: the first finishes the iteration, saves and stops (`requested`);
  a second one ends the process at once, without that save.

  A Python signal handler runs only between bytecodes, and a TPO iteration is one jitted call of
  minutes: so the first Ctrl-C is also written to a wakeup pipe (signal.set_wakeup_fd; the C-level
  handler writes it at once), where a watcher thread reads it, prints the message with
  `abort_note()` (what is saved, and the resume command), and gives SIGINT its default action.
  """

  def __init__(self, abort_note: Callable[[], str]):
    self.abort_note = abort_note
    self.requested = False

  def _on_sigint(self, signum, frame) -> None:
    self.requested = True  # the watcher has said so, and made the next Ctrl-C final

  def _watch(self, fd: int) -> None:
    while data := os.read(fd, 64):
      if bytes([signal.SIGINT]) in data:
        self.requested = True
        try:
          note = self.abort_note()
        except Exception:  # the message must not fail the stop
          note = "see the run's checkpoints"
        _default_sigint()
        os.write(
          2,
          f"\nstopping after this iteration's checkpoint; Ctrl-C again stops at once, without it "
          f"({note})\n".encode(),
        )
        break
    os.close(fd)

  def __enter__(self) -> SigintGuard:
    read, self._write = os.pipe()
    os.set_blocking(self._write, False)
    self._old_handler = signal.signal(signal.SIGINT, self._on_sigint)
    self._old_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
    threading.Thread(target=self._watch, args=(read,), daemon=True).start()
    return self

  def __exit__(self, *exc) -> None:
    signal.set_wakeup_fd(self._old_fd)
    signal.signal(signal.SIGINT, self._old_handler)
    os.close(self._write)  # the watcher reads end-of-file and closes its end


class Progress:
  """The progress line: a tqdm bar on a terminal; plain lines (at the first and the last
  iteration, and every PLAIN_EVERY seconds) into a log or pipe, never `\\r` frames."""

  PLAIN_EVERY = 30.0

  def __init__(self, total: int, initial: int, enabled: bool):
    self.total, self.bar, self.enabled = total, None, enabled
    self._last_line = None
    if enabled and sys.stdout.isatty():
      from tqdm import tqdm

      self.bar = tqdm(total=total, initial=initial, unit="it", dynamic_ncols=True, file=sys.stdout)

  def update(self, iteration: int, text: str) -> None:
    """After `iteration` (1-based) iterations, with the postfix `text`."""
    if self.bar is not None:
      self.bar.set_postfix_str(text)
      self.bar.update(1)
      return
    now = time.time()
    due = self._last_line is None or now - self._last_line >= self.PLAIN_EVERY
    if self.enabled and (due or iteration == self.total):
      print(f"[{iteration}/{self.total}] {text}", flush=True)
      self._last_line = now

  def write(self, line: str) -> None:
    (self.bar.write if self.bar is not None else print)(line)

  def close(self) -> None:
    if self.bar is not None:
      self.bar.close()


def _postfix(phase: str, env_steps: int, sps: float | None, ret: float) -> str:
  """The progress bar's text; sps is shown once known (the first iteration holds the compile)."""
  speed = f"{sps:,.0f}" if sps is not None else "…"
  return f"{phase} steps={env_steps:,} sps={speed} return={ret:.1f}"


# A TPO phase estimated above this many seconds gets the cheaper settings beside its estimate.
COSTLY_SECONDS = 600.0


def tpo_eta_note(seconds: float, left: int, config: config_lib.Config) -> str:
  """The line printed once the TPO phase's iteration time is known: what the rest will take,
  and, when that is long, the settings that make it cheaper."""
  note = (
    f"TPO phase: {seconds:.1f} s per iteration, about {duration(seconds * left)} for the "
    f"{left} iterations left"
  )
  search = config.search
  cheaper = []
  if search.num_simulations > 8 or search.num_actions > 8:
    cheaper.append(
      f"--num_simulations 8 --num_actions 8 (now S = {search.num_simulations}, "
      f"K = {search.num_actions})"
    )
  if search.parallel_simulations == 1 and search.num_simulations % 4 == 0:
    cheaper.append("--parallel_simulations 4 (4 leaves per search round; must divide S)")
  if seconds * left > COSTLY_SECONDS and cheaper:
    note += f"; cheaper: {', or '.join(cheaper)}"
  return note


# The moving average's evaluation (`policy_average`): eval/return of the averaged parameters is
# logged as eval_avg/return.
AVERAGE_PREFIX = "eval_avg/"


def _make_evaluator(config: config_lib.Config, env):
  """evaluate(state) -> metrics of the deterministic policy; compiled on first use."""
  from tpo_jax import agent as agent_lib
  from tpo_jax import rollout as rollout_lib
  from tpo_jax import train_step as train_step_lib

  seeds = config.num_seeds
  networks = train_step_lib.make_networks(config, env)

  def one(params, obs_stats, key):
    act = agent_lib.mean_actor(networks, params)
    return rollout_lib.evaluate(env, act, obs_stats, key, config.num_eval_envs)

  fn = jax.jit(jax.vmap(one) if seeds > 1 else one)

  def evaluate(state):
    # Common random numbers: one key for every vmapped seed, both branches of a pair and every
    # run, so two policies are compared on the same start states (docs/fidelity.md).
    key = jax.random.PRNGKey(config.eval_seed)
    key = jnp.broadcast_to(key, (seeds, *key.shape)) if seeds > 1 else key
    metrics = fn(state.params, state.obs_stats, key)
    if state.average is not None:  # the parameters' moving average, on the same episodes
      averaged = fn(state.average, state.obs_stats, key)
      metrics.update({AVERAGE_PREFIX + k[len("eval/") :]: v for k, v in averaged.items()})
    return metrics

  return evaluate


def restore_state(config: config_lib.Config, target, source: str, expected: dict, meta=None):
  """The TrainState of `config` read from the checkpoint `source`, whatever replay size M it was
  saved with. `target` gives the layout: a fresh state, or only its shapes (`jax.eval_shape` of
  the init, leaves `jax.ShapeDtypeStruct` carrying the shardings to read onto), so a restore
  need not compile and run the init. `meta` is what `checkpoint.read_meta(source)` returned
  (read here when None)."""
  if meta is None:
    meta = checkpoint_lib.read_meta(source)[2]
  # The replay buffer holds M + 1 rollouts; a checkpoint saved with another M (every PPO one
  # holds none) is read at its own size and resized (`Replay.resized`).
  saved = meta["config"].get("replay_iterations", 0) + 1
  want = config.replay_iterations + 1

  def resized(state, size):
    fn = lambda r: r.resized(size)
    return state.replace(replay=(jax.vmap(fn) if config.num_seeds > 1 else fn)(state.replay))

  # orbax reads each array straight onto the target's sharding, whatever the device count of the
  # run that saved it. A buffer of another size keeps the layout: only its slot axis differs.
  def layout(shape, like):
    return jax.ShapeDtypeStruct(shape.shape, shape.dtype, sharding=getattr(like, "sharding", None))

  shapes = target if saved == want else jax.eval_shape(lambda s: resized(s, saved), target)
  target = jax.tree.map(layout, shapes, target)
  # The parameters' moving average is read where the checkpoint holds one; a run that keeps one
  # but starts from a checkpoint without (every PPO one saved before the option) starts it at the
  # restored parameters.
  has_average = meta["config"].get("policy_average", 0.0) > 0
  target = target.replace(average=target.params if has_average else None)
  state, _ = checkpoint_lib.restore(source, target, expected, meta)
  if saved != want:
    state = jax.jit(resized, static_argnums=1)(state, want)
  keep = config.policy_average > 0
  average = state.average if state.average is not None else state.params
  return state.replace(average=average if keep else None)


def _build(
  config: config_lib.Config, env, phases, mesh, source: str | None, expected: dict, meta=None
):
  """(state, step_fn): the jitted, sharded train step and its first state (restored from
  `source` when given; `meta` is what `checkpoint.read_meta(source)` returned)."""
  from tpo_jax import train_step as train_step_lib

  init_fn, step_fn = train_step_lib.make_train_step(config, env, phases)
  keys = jax.random.split(jax.random.PRNGKey(config.seed), config.num_seeds)
  if config.num_seeds > 1:
    init_fn, step_fn = jax.vmap(init_fn), jax.vmap(step_fn, in_axes=(0, None))
  else:
    keys = keys[0]
  # ---- data parallelism (parallel.py): the env batch split over the mesh, the rest replicated;
  # the same program on 1 device or D.
  init_fn, step_fn, shardings = parallel.jit_train_step(init_fn, step_fn, keys, mesh)
  print(parallel.describe(mesh, config.num_envs))
  if source:  # read onto the init's shapes and shardings, without compiling the init
    target = parallel.abstract_state(init_fn, keys, shardings)
    state = restore_state(config, target, source, expected, meta)
    state = jax.device_put(state, shardings)  # places the zero-size leaves too
  else:
    state = init_fn(keys)
  return state, step_fn


def _kept_note(ckpt_dir: str) -> str:
  step = checkpoint_lib.latest_complete(ckpt_dir)
  return f"checkpoint {step} is kept in {ckpt_dir}" if step is not None else "no checkpoint yet"


def train(
  config: config_lib.Config,
  run_dir: str,
  phases=("ppo", "tpo"),
  restore: str | None = None,
  resume: bool = False,
  progress: bool = True,
  keep_steps: tuple[int, ...] = (),
  abort_note: Callable[[], str] | None = None,
) -> dict:
  """Trains from scratch, from `restore`, or (resume) from the run's own latest checkpoint.

  With `resume`, the newest intact checkpoint of the run is used (damaged newer ones are set
  aside); without any, `restore` if given, else the beginning. Returns the final metrics (host
  floats). Writes metrics.*, tb/, checkpoints/ and final_metrics.json; the run's config.json is
  its caller's (`run_dir.write_record`). `abort_note` is what a second Ctrl-C prints.
  """
  env = envs.for_config(config)
  mesh = parallel.make_mesh(parallel.resolve_num_devices(config))  # checks B % D before compiling
  expected = _expected_meta(config, env)
  ckpt_dir = os.path.join(run_dir, "checkpoints")
  source = _resume_source(ckpt_dir, restore) if resume else restore
  source_meta = None
  if source:  # verify the files and check the metadata before compiling anything, once
    source_meta = checkpoint_lib.read_meta(source)[2]
    checkpoint_lib.check_compatible(source_meta, expected, source)
  # Several processes: process 0 alone writes the run's files; every process saves checkpoints
  # (orbax's multi-process save is collective: each writes its shards, process 0 the rest).
  primary = _is_primary()
  if primary:
    run_dir_lib.make_dirs(run_dir)
  state, step_fn = _build(config, env, phases, mesh, source, expected, source_meta)
  # One program of both phases keeps its switch checkpoint too (--max_to_keep's promise).
  if "ppo" in phases and "tpo" in phases:
    keep_steps = (*keep_steps, config.switch_iteration)
  checkpointer = checkpoint_lib.Checkpointer(ckpt_dir, config.max_to_keep, keep_steps)
  start = int(np.max(jax.device_get(state.iteration)))
  # Rows logged after the checkpoint we continue from are dropped: they will be logged again.
  keep_until = int(np.max(jax.device_get(state.env_steps)))
  writer = logger.MetricsWriter(run_dir, keep_until=keep_until) if primary else _NoMetrics()
  bar = Progress(config.num_iterations, start, progress and primary)
  final_path = os.path.join(run_dir, run_dir_lib.FINAL)
  last = json.load(open(final_path)) if os.path.exists(final_path) else {}
  loop = _Loop(config, env, phases, ckpt_dir, start, writer, bar, primary)
  meta = {**expected, "config": config.to_dict(), "phases": list(phases)}
  try:
    with SigintGuard(abort_note or (lambda: _kept_note(ckpt_dir))) as guard:
      # ---- the pure part ends here: below, Python only loops, logs and saves ----
      for it in range(start, config.num_iterations):
        state, last = loop.step(step_fn, state, it)
        end = config.num_iterations
        due = (it + 1) % config.checkpoint_every == 0 or it + 1 in (config.switch_iteration, end)
        if due or guard.requested:  # one save per iteration, Ctrl-C or not
          checkpointer.save(it + 1, state, {**meta, "iteration": it + 1})
        if guard.requested:
          raise KeyboardInterrupt
  finally:
    bar.close()
    writer.close()
    checkpointer.close()
  if primary:
    run_dir_lib.write_json(final_path, last)
  return last


class _Loop:
  """One iteration of the host loop: the train step, its row (finite check, evaluations), the
  log, the progress line and the once-per-phase notes (critic at the switch, TPO estimate)."""

  def __init__(self, config, env, phases, ckpt_dir, start, writer, bar, primary):
    self.config, self.phases, self.ckpt_dir, self.start = config, phases, ckpt_dir, start
    self.writer, self.bar, self.primary = writer, bar, primary
    self.eval_at = eval_iterations(config.num_iterations, config.num_evals)
    self.evaluate = _make_evaluator(config, env) if self.eval_at else None
    self.sps_start, self.steps_start = time.time(), None
    self.ppo_rows = []  # this launch's rows up to the switch (the critic note)
    self.eta_noted = False

  def step(self, step_fn, state, it: int):
    c, seeds = self.config, self.config.num_seeds
    search = _uses_search(self.phases, it, c.switch_iteration)
    tick = time.time()
    state, metrics = step_fn(state, jnp.asarray(search))
    metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
    seconds = time.time() - tick
    env_steps = int(np.max(jax.device_get(state.env_steps)))
    known = self.steps_start is not None
    if not known:  # the first iteration includes the compile
      self.sps_start, self.steps_start = time.time(), env_steps
    sps = (env_steps - self.steps_start) / max(time.time() - self.sps_start, 1e-9)
    row = {**_host_row(metrics, seeds), "train/sps": sps, "train/iteration": it + 1}
    row["train/iteration_seconds"] = seconds
    check_finite(row, it + 1, self.ckpt_dir)
    if it + 1 in self.eval_at:
      row.update(_host_row(jax.device_get(self.evaluate(state)), seeds))
    self.writer.write(env_steps, row)
    self._notes(row, it, search, seconds)
    ret = row.get("train/return", float("nan"))
    text = _postfix("tpo" if search else "ppo", env_steps, sps if known else None, ret)
    self.bar.update(it + 1, text)
    return state, row

  def _notes(self, row: dict, it: int, search: bool, seconds: float) -> None:
    c = self.config
    if "ppo" in self.phases and "tpo" in self.phases and it < c.switch_iteration:
      self.ppo_rows.append(row)  # one program switching phase: an unready critic at the switch
      if it + 1 == c.switch_iteration and self.primary:
        note = critic_note(critic_at_switch(self.ppo_rows, c.switch_iteration))
        if note:
          self.bar.write(note)
    # The TPO phase's estimate, from its first iteration that holds no compile.
    if search and not self.eta_noted and it > self.start and self.primary:
      self.eta_noted = True
      left = c.num_iterations - (it + 1)
      if left > 0:
        self.bar.write(tpo_eta_note(seconds, left, c))


def pair_summary(run_dir: str, config: config_lib.Config, finals: dict | None = None) -> dict:
  """A pair run's summary (both branches' final metrics, the switch and the critic there);
  process 0 writes it to summary.json. `finals` {branch: metrics}, else read from the branches."""
  switch = config.switch_iteration
  finals = finals or {}
  summary = {}
  for b in ("ppo", "tpo"):
    if b not in finals:
      with open(os.path.join(run_dir, b, run_dir_lib.FINAL)) as f:
        finals[b] = json.load(f)
    summary[b] = finals[b]
  summary["switch_iteration"] = switch
  summary["critic_explained_variance_at_switch"] = branch_critic_at_switch(
    os.path.join(run_dir, "ppo"), switch
  )
  if _is_primary():
    run_dir_lib.write_json(os.path.join(run_dir, run_dir_lib.SUMMARY), summary)
  return summary


def _write_branch_record(branch_dir: str, config: config_lib.Config, phases) -> None:
  if _is_primary():
    run_dir_lib.make_dirs(branch_dir)
    run_dir_lib.write_record(branch_dir, {**config.to_dict(), "phases": list(phases)})


def run_pair(config, run_dir, progress=True, abort_note=None) -> dict:
  """PPO to the full budget, then TPO from PPO's checkpoint at the switch iteration."""
  ppo_dir, tpo_dir = os.path.join(run_dir, "ppo"), os.path.join(run_dir, "tpo")
  switch, end = config.switch_iteration, config.num_iterations
  latest = lambda d: checkpoint_lib.latest_complete(os.path.join(d, "checkpoints"))
  finals = {}
  if run_dir_lib.branch_done(ppo_dir, end):
    print(f"PPO branch already complete in {ppo_dir}")
  else:
    ppo_from = latest(ppo_dir)
    print(
      f"PPO branch: iterations {ppo_from or 0}..{end} -> {ppo_dir}"
      + (f" (resuming from checkpoint {ppo_from})" if ppo_from else "")
    )
    _write_branch_record(ppo_dir, config, ("ppo",))
    finals["ppo"] = train(
      config,
      ppo_dir,
      ("ppo",),
      resume=ppo_from is not None,
      progress=progress,
      keep_steps=(switch,),
      abort_note=abort_note,
    )
  note = critic_note(branch_critic_at_switch(ppo_dir, switch))
  if note and _is_primary():
    print(note)
  tpo_from = latest(tpo_dir)
  source = os.path.join(ppo_dir, "checkpoints", str(switch))
  origin = f"resuming its own checkpoint {tpo_from}" if tpo_from else f"from {source}"
  print(f"TPO branch: {origin}, iterations {tpo_from or switch}..{end} -> {tpo_dir}")
  _write_branch_record(tpo_dir, config, ("tpo",))
  finals["tpo"] = train(
    config,
    tpo_dir,
    ("tpo",),
    restore=None if tpo_from else source,
    resume=tpo_from is not None,
    progress=progress,
    abort_note=abort_note,
  )
  return pair_summary(run_dir, config, finals)


def check_restore(path: str, config: config_lib.Config) -> str:
  """The checkpoint --restore names, checked before anything is made: intact, of this env and
  sizes, and before the run's end. Returns its absolute path."""
  _, step, meta = checkpoint_lib.read_meta(path)
  # The observation and action sizes follow from the env; train() checks them on the loaded env.
  sizes = types.SimpleNamespace(**{k: meta.get(k) for k in ("observation_size", "action_size")})
  checkpoint_lib.check_compatible(meta, checkpoint_lib.expected_meta(config, sizes), path)
  iteration = int(meta.get("iteration", step))
  if iteration >= config.num_iterations:
    raise config_lib.ConfigError(
      f"--restore {path} is at iteration {iteration}, and total_steps {config.total_steps} ends "
      f"the run at iteration {config.num_iterations}: nothing to train; pass --total_steps "
      f"above {iteration * config.horizon} (its env steps), or an earlier checkpoint"
    )
  return os.path.abspath(path)


def _start(args, config) -> run_dir_lib.Owner:
  """Every check that needs no compile, then the run directory (made, locked) and its record.
  Nothing is left behind by a refused start."""
  restore = check_restore(args.restore, config) if args.restore else args.record.get("restore")
  parallel.resolve_num_devices(config)  # more devices than there are: refused here
  owner = run_dir_lib.prepare_shared(config, args.name, args.resume)
  record = {**config.to_dict(), "mode": args.mode, **({"restore": restore} if restore else {})}
  resumes = list(args.record.get("resumes", []))
  for field, (old, new) in args.resume_changes.items():
    print(f"resume: {field} {old} -> {new} (from the command line)")
  if args.resume_changes:
    changed = {f: list(v) for f, v in args.resume_changes.items()}
    resumes.append({"time": time.strftime("%Y-%m-%d %H:%M:%S"), "changed": changed})
  if resumes:
    record["resumes"] = resumes
  args.restore = restore
  if _is_primary():  # process 0 alone writes the run's files
    try:
      run_dir_lib.write_record(owner.run_dir, record)  # what --resume reads back
    except OSError:
      owner.discard()
      raise
  return owner


def dry_run(args, config) -> None:
  """What `_start` checks, without making anything, then the config (as a run prints it first)
  and the plan: phases, iterations, env steps and sweep's cost estimate. Raises what `_start`
  raises."""
  from tpo_jax import sweep as sweep_lib  # sweep imports this module

  restore = check_restore(args.restore, config) if args.restore else args.record.get("restore")
  parallel.resolve_num_devices(config)
  run_dir = run_dir_lib.path_for(config, args.name)
  run_dir_lib.check_reusable(run_dir, args.resume)
  print(json.dumps({**config.to_dict(), "mode": args.mode, "run_dir": run_dir}))
  for field, (old, new) in args.resume_changes.items():
    print(f"resume: {field} {old} -> {new} (from the command line)")
  cost = sweep_lib.estimate(config, args.mode)
  start = "from the beginning"
  if args.resume:
    done = run_dir_lib.latest_iteration(run_dir)
    start = f"resumed from iteration {done}" if done else "from the beginning (no checkpoint yet)"
  elif restore:
    start = f"from {restore}"
  seeds = f" x {config.num_seeds} seeds" if config.num_seeds > 1 else ""
  print(
    f"dry run: mode {args.mode}, {config.env} (preset {config.preset}), {start}: "
    f"{config.num_iterations} iterations of T = {config.horizon} ({config.total_steps} env steps"
    f"{seeds}; PPO {cost.ppo_iterations} + TPO {cost.tpo_iterations} iterations, switch at "
    f"{config.switch_iteration}); about {duration(cost.seconds)} on {sweep_lib.ESTIMATE_DEVICE} "
    f"for a run from scratch (env calls only: SGD and compiles not counted); run folder "
    f"{run_dir} ({'reused' if args.resume else 'not created'})"
    + (
      "; --distributed: the other processes are not joined in a dry run" if args.distributed else ""
    )
  )


def _train_run(args, config, run_dir: str) -> None:
  """The run itself, in its mode; prints the final returns."""
  abort_note = lambda: run_dir_lib.saved_note(run_dir, args.mode, config)
  if args.mode == "pair":
    if args.resume and run_dir_lib.latest_iteration(run_dir) == 0:
      print("resume: no checkpoint yet; starting the run from the beginning with its saved config")
    summary = run_pair(config, run_dir, progress=not args.no_progress, abort_note=abort_note)
    final = {
      k: {m: v.get(m) for m in ("train/return", "eval/return")}
      for k, v in summary.items()
      if isinstance(v, dict)
    }
    print(json.dumps(final))
    return
  phases = ("ppo",) if args.mode == "ppo" else ("ppo", "tpo")
  last = train(
    config,
    run_dir,
    phases,
    restore=args.restore,
    resume=args.resume,
    progress=not args.no_progress,
    abort_note=abort_note,
  )
  print(json.dumps({k: last.get(k) for k in ("train/return", "eval/return")}))


def main(argv: list[str] | None = None) -> int:
  cli.silence_import_noise()
  # ---- checks that need no compile; nothing is created before the run is accepted ----
  argv = sys.argv[1:] if argv is None else argv
  try:
    # Before anything else touches jax: parsing a --resume already reads the run's checkpoints
    # through orbax, which starts JAX's backend.
    dry = build_parser().parse_args(argv).dry_run  # a dry run joins no other process
    if not dry and ("--distributed" in argv or os.environ.get("JAX_COORDINATOR_ADDRESS")):
      parallel.initialize_distributed()
    args, config = parse(argv)
    if args.dry_run:
      dry_run(args, config)
      return 0
    owner = _start(args, config)
  except (config_lib.ConfigError, TrainError, checkpoint_lib.CheckpointError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  except OSError as e:
    print(f"error: {e.strerror or e}: {e.filename}", file=sys.stderr)
    return 2
  try:
    return _run(args, config, owner.run_dir)
  finally:
    owner.release()


def _run(args, config, run_dir: str) -> int:
  print(json.dumps({**config.to_dict(), "mode": args.mode, "run_dir": run_dir}))
  cli.silence_import_noise(import_mujoco=config.env in _mjx_envs())
  cli.enable_compilation_cache()
  try:
    _train_run(args, config, run_dir)
  except KeyboardInterrupt:
    print(run_dir_lib.interrupted_note(run_dir, args.mode, config), file=sys.stderr)
    return 130
  except (TrainError, checkpoint_lib.CheckpointError, config_lib.ConfigError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  except OSError as e:  # a full or read-only disk while writing metrics or events
    note = run_dir_lib.checkpoint_note(run_dir, args.mode)
    print(f"error: {e.strerror or e}: {e.filename or run_dir}; {note}", file=sys.stderr)
    return 1
  print(run_dir_lib.next_steps(run_dir, args.mode))
  return 0


def _mjx_envs() -> tuple[str, ...]:
  return envs.MJX_ENVS


if __name__ == "__main__":
  sys.exit(main())
