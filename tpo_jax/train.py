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
import json
import math
import os
import re
import signal
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from tpo_jax import checkpoint as checkpoint_lib
from tpo_jax import cli, envs, logger, parallel
from tpo_jax import config as config_lib

MODES = ("pair", "tpo", "ppo")


class TrainError(RuntimeError):
  """A run that cannot start or go on; one line for the user."""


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
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]*$")

_EPILOG = """\
modes:
  pair   PPO for the whole budget, checkpointed at the switch point rho*N, then TPO branched
         from that checkpoint (the paper's side-by-side comparison; default)
  tpo    Algorithm 1 alone: PPO up to rho*N, then tree search, in one program
  ppo    PPO alone

{presets}

examples:
  python -m tpo_jax.train --env point --preset smoke --name try
  python -m tpo_jax.train --resume --name try            # every setting from runs/try/config.json
  python -m tpo_jax.train --resume --name try --total_steps 1e6   # extend it
  python -m tpo_jax.train --env hopper --mode tpo --restore runs/<run>/ppo/checkpoints/976

A resumed run takes every setting from its own config.json; only these may change:
{resumable}. Negative values parse in both forms: --learning_rate -1e-3 and --learning_rate=-1e-3.
"""


def build_parser() -> argparse.ArgumentParser:
  p = cli.Parser(
    prog="python -m tpo_jax.train",
    usage="%(prog)s [--env ENV] [--preset PRESET] [--mode MODE] [--name NAME] "
    "[--resume] [--FIELD VALUE ...]",
    description="Trains PPO, then TPO (tree search policy optimisation), on one "
    "task. Every config field is a flag.",
    formatter_class=argparse.RawDescriptionHelpFormatter,
    epilog=_EPILOG.format(presets=cli.presets_text(), resumable=", ".join(RESUMABLE)),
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
    check_name(args.name)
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


def check_name(name: str) -> None:
  """A run name is one folder under run_dir: never a path, never outside it."""
  if not _NAME.match(name) or name in (".", ".."):
    raise config_lib.ConfigError(
      f"--name {name!r}: use letters, digits and . _ - = + only, starting with a letter or "
      f"digit (one folder under run_dir; no '/', no '..')"
    )


def read_record(run_dir: str) -> dict:
  """A run's config.json: its config fields plus mode (and restore, resumes) as it started.

  Runs made before the mode was recorded: a pair run is recognised by its ppo/ branch, and a
  single-branch run by its phases.
  """
  path = os.path.join(run_dir, "config.json")
  if not os.path.isfile(path) and os.path.isfile(os.path.join(run_dir, "ppo", "config.json")):
    path = os.path.join(run_dir, "ppo", "config.json")
    mode = "pair"
  else:
    mode = None
  if not os.path.isfile(path):
    why = "does not exist" if not os.path.isdir(run_dir) else "holds no config.json"
    raise TrainError(
      f"--resume: run directory {run_dir} {why}; nothing to resume (start it without --resume)"
    )
  try:
    with open(path) as f:
      record = json.load(f)
  except (OSError, ValueError) as e:
    raise TrainError(f"--resume: cannot read {path} ({e})") from None
  if not isinstance(record, dict):
    raise TrainError(f"--resume: {path} is not a run's config")
  if mode is None:
    mode = record.get("mode") or {("ppo",): "ppo", ("ppo", "tpo"): "tpo"}.get(
      tuple(record.get("phases") or ()), "pair"
    )
  return {**record, "mode": mode}


def _progress(run_dir: str) -> int:
  """The newest complete checkpoint iteration of a run, over its branches (0: none)."""
  steps = [
    checkpoint_lib.latest_complete(os.path.join(run_dir, *sub, "checkpoints"))
    for sub in ((), ("ppo",), ("tpo",))
  ]
  return max([s for s in steps if s is not None], default=0)


def resume_config(
  args: argparse.Namespace, overrides: dict
) -> tuple[config_lib.Config, dict, dict]:
  """(config, record, changes) of the run to resume, from its config.json and the flags.

  A flag that would change a setting outside RESUMABLE is refused (one line); so are env, preset
  or mode flags that differ from the run's. `changes` is {field: (old, new)}.
  """
  root = overrides.get("run_dir") or config_lib.BASE.run_dir
  run_dir = os.path.abspath(os.path.join(root, args.name))
  record = read_record(run_dir)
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
  done = _progress(run_dir)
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


def resume_command(run_dir: str) -> str:
  """The command that continues `run_dir` exactly, whatever flags started it."""
  root, name = os.path.split(os.path.abspath(run_dir))
  cmd = f"python -m tpo_jax.train --resume --name {name}"
  if root != os.path.abspath(config_lib.BASE.run_dir):
    cmd += f" --run_dir {root}"
  return cmd


def run_dir_for(config: config_lib.Config, name: str | None) -> str:
  """The absolute run directory (not created); a generated name when `name` is None."""
  if name is None:
    name = f"{config.env}-{config.preset}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
  check_name(name)
  return os.path.abspath(os.path.join(config.run_dir, name))


def prepare_run_dir(
  config: config_lib.Config, name: str | None, resume: bool, create: bool = True
) -> str:
  """The run directory; an existing one is reused only with --resume. Created when `create`."""
  run_dir = run_dir_for(config, name)
  exists = os.path.isdir(run_dir) and os.listdir(run_dir)
  if exists and not resume:
    raise TrainError(
      f"run directory {run_dir} already exists; continue it with --resume: "
      f"{resume_command(run_dir)}; or pick another --name"
    )
  if resume and not exists:
    raise TrainError(f"--resume: run directory {run_dir} does not exist")
  if create:
    make_dirs(run_dir)
  return run_dir


def make_dirs(path: str) -> None:
  """os.makedirs, and a probe write: a read-only or full disk is one line (TrainError)."""
  try:
    os.makedirs(path, exist_ok=True)
    # A name of this process's own: processes sharing a run directory probe it at once.
    probe = os.path.join(path, f".write-test-{os.getpid()}")
    with open(probe, "w") as f:
      f.write("ok")
    os.remove(probe)
  except OSError as e:
    raise TrainError(f"cannot write to run directory {path}: {e.strerror or e}") from None


def _is_primary() -> bool:
  """Process 0 of a multi-process run (or the only process) writes the run's files."""
  return jax.process_index() == 0


def prepare_shared_run_dir(
  config: config_lib.Config, name: str | None, resume: bool, create: bool = True
) -> str:
  """`prepare_run_dir` for a run of one or several processes sharing one run directory.

  Process 0 checks and makes the directory; the others accept it once process 0 has, and fail
  with it (one line, no hang) when process 0 refuses it. A multi-process run needs --name, since
  a generated name has a timestamp the processes could disagree on.
  """
  if jax.process_count() == 1:
    return prepare_run_dir(config, name, resume, create)
  if name is None:
    raise config_lib.ConfigError(
      "a multi-process run needs --name: every process must name the same run directory"
    )
  refused = None
  if jax.process_index() == 0:
    try:
      prepare_run_dir(config, name, resume, create=True)
    except (TrainError, OSError) as e:
      refused = e
  # Every process learns whether process 0 accepted the directory (a collective: all call it).
  ok = multihost_utils.broadcast_one_to_all(np.int32(refused is None))
  if refused is not None:
    raise refused
  if not ok:
    raise TrainError(f"process 0 refused the run directory of --name {name} (see its error)")
  return os.path.abspath(os.path.join(config.run_dir, name))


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
    for k in ("train/return", "eval/return"):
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


def _postfix(phase: str, env_steps: int, sps: float | None, ret: float) -> str:
  """The progress bar's text; sps is shown once known (the first iteration holds the compile)."""
  speed = f"{sps:,.0f}" if sps is not None else "…"
  return f"{phase} steps={env_steps:,} sps={speed} return={ret:.1f}"


def train(
  config: config_lib.Config,
  run_dir: str,
  phases=("ppo", "tpo"),
  restore: str | None = None,
  resume: bool = False,
  progress: bool = True,
  keep_steps: tuple[int, ...] = (),
  record: dict | None = None,
) -> dict:
  """Trains from scratch, from `restore`, or (resume) from the run's own latest checkpoint.

  With `resume`, the newest intact checkpoint of the run is used (damaged newer ones are set
  aside); without any, `restore` if given, else the beginning. `record` adds keys (mode, ...) to
  config.json. Returns the final metrics (host floats). Writes config.json, metrics.*, tb/,
  checkpoints/.
  """
  # The jitted program's modules (flax, optax): imported here, not at the top, so that --help
  # and a bad flag need not load them.
  from tpo_jax import agent as agent_lib
  from tpo_jax import rollout as rollout_lib
  from tpo_jax import train_step as train_step_lib

  env = envs.load(config.env, config.episode_length)
  mesh = parallel.make_mesh(parallel.resolve_num_devices(config))  # checks B % D before compiling
  expected = _expected_meta(config, env)
  ckpt_dir = os.path.join(run_dir, "checkpoints")
  source = _resume_source(ckpt_dir, restore) if resume else restore
  if source:  # verify the files and check the metadata before compiling anything
    checkpoint_lib.check_compatible(checkpoint_lib.read_meta(source)[2], expected, source)

  # Several processes: process 0 alone writes the run's files; every process saves checkpoints
  # (orbax's multi-process save is collective: each writes its shards, process 0 the rest).
  primary = _is_primary()
  if primary:
    make_dirs(run_dir)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
      json.dump({**config.to_dict(), "phases": list(phases), **(record or {})}, f, indent=2)

  init_fn, step_fn = train_step_lib.make_train_step(config, env, phases)
  seeds = config.num_seeds
  keys = jax.random.split(jax.random.PRNGKey(config.seed), seeds)
  if seeds > 1:
    init_fn, step_fn = jax.vmap(init_fn), jax.vmap(step_fn, in_axes=(0, None))
  else:
    keys = keys[0]
  # ---- data parallelism (parallel.py): the env batch split over the mesh, the rest replicated;
  # the same program on 1 device or D.
  init_fn, step_fn, shardings = parallel.jit_train_step(init_fn, step_fn, keys, mesh)
  print(parallel.describe(mesh, config.num_envs))

  state = init_fn(keys)
  if source:
    # orbax reads each array straight onto this mesh's sharding (the target's), whatever the
    # device count of the run that saved it; device_put also places the zero-size leaves.
    state, _ = checkpoint_lib.restore(source, state, expected)
    state = jax.device_put(state, shardings)
  checkpointer = checkpoint_lib.Checkpointer(ckpt_dir, config.max_to_keep, keep_steps)
  start = int(np.max(jax.device_get(state.iteration)))
  # Rows logged after the checkpoint we continue from are dropped: they will be logged again.
  keep_until = int(np.max(jax.device_get(state.env_steps)))
  writer = logger.MetricsWriter(run_dir, keep_until=keep_until) if primary else _NoMetrics()
  meta = {**expected, "config": config.to_dict(), "phases": list(phases)}

  def save(st, it):
    checkpointer.save(it, st, {**meta, "iteration": it})

  policy_mean_fn = None

  def evaluate(st):
    nonlocal policy_mean_fn
    if policy_mean_fn is None:
      networks = train_step_lib.make_networks(config, env)

      def one(params, obs_stats, key):
        act = agent_lib.mean_actor(networks, params)
        return rollout_lib.evaluate(env, act, obs_stats, key, config.num_eval_envs)

      policy_mean_fn = jax.jit(jax.vmap(one) if seeds > 1 else one)
    key = jax.random.PRNGKey(config.seed + 10_000)
    key = jax.random.split(key, seeds) if seeds > 1 else key
    return policy_mean_fn(st.params, st.obs_stats, key)

  end = config.num_iterations
  # num_evals evaluations, evenly spaced, the last one at the end of the run.
  eval_at = {int(round(end * (i + 1) / config.num_evals)) for i in range(config.num_evals)}
  bar = None
  if progress and primary:
    from tqdm import tqdm

    bar = tqdm(total=end, initial=start, unit="it", dynamic_ncols=True, file=sys.stdout)

  interrupted = {"flag": False}

  def on_sigint(signum, frame):
    if interrupted["flag"]:  # a second Ctrl-C stops now, without the save
      raise KeyboardInterrupt
    interrupted["flag"] = True
    print(
      "\nstopping after this iteration's checkpoint (Ctrl-C again to stop now)",
      file=sys.stderr,
      flush=True,
    )

  old_handler = signal.signal(signal.SIGINT, on_sigint)
  final_path = os.path.join(run_dir, "final_metrics.json")
  last = json.load(open(final_path)) if os.path.exists(final_path) else {}
  sps_start, steps_start = time.time(), None
  ppo_rows = []  # this launch's rows up to the switch (the critic note)
  try:
    # ---- the pure part ends here: below, Python only loops, logs and saves ----
    for it in range(start, end):
      use_search = jnp.asarray(_uses_search(phases, it, config.switch_iteration))
      tick = time.time()
      state, metrics = step_fn(state, use_search)
      metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
      seconds = time.time() - tick
      env_steps = int(np.max(jax.device_get(state.env_steps)))
      known = steps_start is not None
      if not known:  # the first iteration includes the compile
        sps_start, steps_start = time.time(), env_steps
      sps = (env_steps - steps_start) / max(time.time() - sps_start, 1e-9)
      row = _host_row(metrics, seeds)
      row["train/sps"] = sps
      row["train/iteration"] = it + 1
      row["train/iteration_seconds"] = seconds
      if not all(
        math.isfinite(row.get(k, 0.0)) for k in row if k.startswith(("ppo/", "tpo/", "sgd/"))
      ):
        bad = [
          k for k in row if k.startswith(("ppo/", "tpo/", "sgd/")) and not math.isfinite(row[k])
        ]
        good = checkpoint_lib.latest_complete(ckpt_dir)
        kept = (
          f"the last good checkpoint, iteration {good}, is kept in {ckpt_dir}"
          if good is not None
          else "no checkpoint was saved before it"
        )
        raise NonFiniteError(
          f"non-finite {', '.join(bad)} at iteration {it + 1}; {kept}; a "
          f"resume would repeat it: start a new run (another --name) with "
          f"other settings, e.g. a lower learning_rate"
        )
      if it + 1 in eval_at:
        row.update(_host_row(jax.device_get(evaluate(state)), seeds))
      writer.write(env_steps, row)
      last = row
      if "ppo" in phases and "tpo" in phases and it < config.switch_iteration:
        ppo_rows.append(row)  # one program switching phase: note an unready critic at the switch
        if it + 1 == config.switch_iteration and primary:
          note = critic_note(critic_at_switch(ppo_rows, config.switch_iteration))
          if note:
            (bar.write if bar is not None else print)(note)
      if bar is not None:
        ret = row.get("train/return", float("nan"))
        phase = "tpo" if _uses_search(phases, it, config.switch_iteration) else "ppo"
        bar.set_postfix_str(_postfix(phase, env_steps, sps if known else None, ret))
        bar.update(1)
      due = (it + 1) % config.checkpoint_every == 0 or it + 1 in (config.switch_iteration, end)
      if due or interrupted["flag"]:  # one save per iteration, Ctrl-C or not
        save(state, it + 1)
      if interrupted["flag"]:
        raise KeyboardInterrupt
  finally:
    signal.signal(signal.SIGINT, old_handler)
    if bar is not None:
      bar.close()
    writer.close()
    checkpointer.close()
  if primary:
    with open(final_path, "w") as f:
      json.dump(last, f, indent=2)
  return last


def run_pair(config, run_dir, progress=True) -> dict:
  """PPO to the full budget, then TPO from PPO's checkpoint at the switch iteration."""
  ppo_dir, tpo_dir = os.path.join(run_dir, "ppo"), os.path.join(run_dir, "tpo")
  switch = config.switch_iteration
  ppo_done = os.path.exists(os.path.join(ppo_dir, "final_metrics.json")) and (
    checkpoint_lib.latest_complete(os.path.join(ppo_dir, "checkpoints")) == config.num_iterations
  )
  if ppo_done:
    print(f"PPO branch already complete in {ppo_dir}")
    ppo = json.load(open(os.path.join(ppo_dir, "final_metrics.json")))
  else:
    resume_ppo = checkpoint_lib.latest_complete(os.path.join(ppo_dir, "checkpoints")) is not None
    print(
      f"PPO branch: {config.num_iterations} iterations -> {ppo_dir}"
      + (" (resuming)" if resume_ppo else "")
    )
    ppo = train(
      config, ppo_dir, ("ppo",), resume=resume_ppo, progress=progress, keep_steps=(switch,)
    )
  critic = branch_critic_at_switch(ppo_dir, switch)
  note = critic_note(critic)
  if note and _is_primary():
    print(note)
  resume_tpo = checkpoint_lib.latest_complete(os.path.join(tpo_dir, "checkpoints")) is not None
  source = os.path.join(ppo_dir, "checkpoints", str(switch))
  origin = "resuming its own checkpoint" if resume_tpo else f"from {source}"
  print(f"TPO branch: {origin}, iterations {switch}..{config.num_iterations} -> {tpo_dir}")
  tpo = train(
    config,
    tpo_dir,
    ("tpo",),
    restore=None if resume_tpo else source,
    resume=resume_tpo,
    progress=progress,
  )
  summary = {
    "ppo": ppo,
    "tpo": tpo,
    "switch_iteration": switch,
    "critic_explained_variance_at_switch": critic,
  }
  if _is_primary():
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
      json.dump(summary, f, indent=2)
  return summary


def _checkpoint_note(run_dir: str, mode: str) -> str:
  """Which checkpoints a run holds, in words, for the interrupted message."""
  branches = ("ppo", "tpo") if mode == "pair" else ("",)
  notes = []
  for b in branches:
    step = checkpoint_lib.latest_complete(os.path.join(run_dir, b, "checkpoints"))
    if step is not None:
      notes.append(f"{b + ' ' if b else ''}checkpoint {step}")
  if not notes:
    return "before the first checkpoint (a resume starts the run again from the beginning)"
  return f"{' and '.join(notes)} saved in {run_dir}"


def _next_steps(run_dir: str, mode: str) -> str:
  """Where the results are and the commands to look at them, for the end of a run."""
  rel = os.path.relpath(run_dir)
  rel = run_dir if rel.startswith("..") else rel
  agent = os.path.join(rel, "tpo") if mode == "pair" else rel
  files = (
    "ppo/ tpo/ summary.json"
    if mode == "pair"
    else ("config.json metrics.csv metrics.jsonl tb/ checkpoints/ final_metrics.json")
  )
  return (
    f"results: {rel}/ ({files})\n"
    f"next:  python -m tpo_jax.evaluate {agent} --episodes 10 --render episode.html\n"
    f"       make tensorboard RUN={rel}"
  )


def main(argv: list[str] | None = None) -> int:
  cli.silence_import_noise()
  created = None
  # ---- checks that need no compile; nothing is created before the run is accepted ----
  try:
    args, config = parse(sys.argv[1:] if argv is None else argv)
    if args.distributed or os.environ.get("JAX_COORDINATOR_ADDRESS"):
      parallel.initialize_distributed()  # before anything else touches jax
    run_dir = prepare_shared_run_dir(config, args.name, args.resume, create=False)
    if args.restore:  # fail before compiling on a bad checkpoint
      checkpoint_lib.read_meta(args.restore)
    parallel.resolve_num_devices(config)  # more devices than there are: refused here
    primary = _is_primary()  # process 0 alone makes the directory and writes its files
    created = None if os.path.isdir(run_dir) or not primary else run_dir
    if primary:
      make_dirs(run_dir)
    restore = os.path.abspath(args.restore) if args.restore else args.record.get("restore")
    record = {"mode": args.mode, **({"restore": restore} if restore else {})}
    resumes = list(args.record.get("resumes", []))
    if args.resume_changes:
      for field, (old, new) in args.resume_changes.items():
        print(f"resume: {field} {old} -> {new} (from the command line)")
      resumes.append(
        {
          "time": time.strftime("%Y-%m-%d %H:%M:%S"),
          "changed": {f: list(v) for f, v in args.resume_changes.items()},
        }
      )
    if resumes:
      record["resumes"] = resumes
    if primary:
      with open(os.path.join(run_dir, "config.json"), "w") as f:  # what --resume reads back
        json.dump({**config.to_dict(), **record}, f, indent=2)
  except (config_lib.ConfigError, TrainError, checkpoint_lib.CheckpointError) as e:
    _remove_if_empty(created)
    print(f"error: {e}", file=sys.stderr)
    return 2
  except OSError as e:
    _remove_if_empty(created)
    print(f"error: {e.strerror or e}: {e.filename or run_dir}", file=sys.stderr)
    return 2
  print(json.dumps({**config.to_dict(), "mode": args.mode, "run_dir": run_dir}))
  cli.silence_import_noise(import_mujoco=config.env in _mjx_envs())
  cli.enable_compilation_cache()
  try:
    if args.mode == "pair":
      if args.resume and _progress(run_dir) == 0:
        print(
          "resume: no checkpoint yet; starting the run from the beginning with its saved config"
        )
      summary = run_pair(config, run_dir, progress=not args.no_progress)
      final = {
        k: {m: v.get(m) for m in ("train/return", "eval/return")}
        for k, v in summary.items()
        if isinstance(v, dict)
      }
      print(json.dumps(final))
    else:
      phases = ("ppo",) if args.mode == "ppo" else ("ppo", "tpo")
      last = train(
        config,
        run_dir,
        phases,
        restore=restore,
        resume=args.resume,
        progress=not args.no_progress,
        record=record,
      )
      print(json.dumps({k: last.get(k) for k in ("train/return", "eval/return")}))
  except KeyboardInterrupt:
    print(
      f"interrupted {_checkpoint_note(run_dir, args.mode)}; continue with: "
      f"{resume_command(run_dir)}",
      file=sys.stderr,
    )
    return 130
  except (TrainError, checkpoint_lib.CheckpointError, config_lib.ConfigError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  except OSError as e:  # a full or read-only disk while writing metrics or events
    print(
      f"error: {e.strerror or e}: {e.filename or run_dir}; {_checkpoint_note(run_dir, args.mode)}",
      file=sys.stderr,
    )
    return 1
  print(_next_steps(run_dir, args.mode))
  return 0


def _mjx_envs() -> tuple[str, ...]:
  return envs.MJX_ENVS


def _remove_if_empty(path: str | None) -> None:
  """Removes a run directory this command created, if it is still empty."""
  if path and os.path.isdir(path) and not os.listdir(path):
    os.rmdir(path)


if __name__ == "__main__":
  sys.exit(main())
