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
import dataclasses
import json
import math
import os
import signal
import sys
import time

from tpo_jax import checkpoint as checkpoint_lib
from tpo_jax import config as config_lib

MODES = ("pair", "tpo", "ppo")


class TrainError(RuntimeError):
  """A run that cannot start or go on; one line for the user."""


class NonFiniteError(TrainError):
  pass


# ------------------------------------------------------------------------------------------------
# Command line.


class _Parser(argparse.ArgumentParser):
  def error(self, message):  # one line, not argparse's usage block
    raise config_lib.ConfigError(f"{message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
  p = _Parser(prog="python -m tpo_jax.train", description=__doc__.split("\n")[0])
  p.add_argument("--env", default="ant")
  p.add_argument("--preset", default="paper")
  p.add_argument("--mode", default="pair")
  p.add_argument("--name", default=None, help="run name under run_dir (default: generated)")
  p.add_argument("--resume", action="store_true", help="continue an existing run directory")
  p.add_argument("--restore", default=None, help="start from this checkpoint (e.g. a PPO one)")
  p.add_argument("--config", default=None, help="JSON file of config overrides")
  p.add_argument("--no-progress", action="store_true")
  p.add_argument("--distributed", action="store_true",
                 help="multi-host: join the other processes first (docs/multi_gpu.md)")
  for field in dataclasses.fields(config_lib.Config):
    if field.name in ("env", "preset"):
      continue
    p.add_argument(f"--{field.name}", default=None, help=f"(default {field.default})")
  return p


def parse(argv: list[str]) -> tuple[argparse.Namespace, config_lib.Config]:
  """Parses flags into (args, effective config); raises ConfigError with one line."""
  args = build_parser().parse_args(argv)
  if args.mode not in MODES:
    raise config_lib.ConfigError(f"unknown mode {args.mode!r}; valid modes: {', '.join(MODES)}")
  overrides = config_lib.load_file(args.config) if args.config else {}
  for field in dataclasses.fields(config_lib.Config):
    value = getattr(args, field.name, None)
    if value is not None and field.name not in ("env", "preset"):
      overrides[field.name] = value
  config = config_lib.make(args.env, args.preset, overrides)
  if args.resume and args.restore:
    raise config_lib.ConfigError("use either --resume (this run) or --restore (another run)")
  if args.resume and not args.name:
    raise config_lib.ConfigError("--resume needs --name of the run to continue")
  return args, config


def prepare_run_dir(config: config_lib.Config, name: str | None, resume: bool) -> str:
  """The run directory; an existing one is reused only with --resume."""
  if name is None:
    name = f"{config.env}-{config.preset}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}"
  run_dir = os.path.abspath(os.path.join(config.run_dir, name))
  exists = os.path.isdir(run_dir) and os.listdir(run_dir)
  if exists and not resume:
    raise TrainError(f"run directory {run_dir} already exists; continue it with "
                     f"--resume --name {name}, or pick another --name")
  if resume and not exists:
    raise TrainError(f"--resume: run directory {run_dir} does not exist")
  os.makedirs(run_dir, exist_ok=True)
  return run_dir


def _is_primary() -> bool:
  """Process 0 of a multi-process run (or the only process) writes the run's files."""
  import jax

  return jax.process_index() == 0


def prepare_shared_run_dir(config: config_lib.Config, name: str | None, resume: bool) -> str:
  """`prepare_run_dir` for a run of one or several processes sharing one run directory.

  Process 0 checks and makes the directory; the others accept it once process 0 has, and fail
  with it (one line, no hang) when process 0 refuses it. A multi-process run needs --name, since
  a generated name has a timestamp the processes could disagree on.
  """
  import jax

  if jax.process_count() == 1:
    return prepare_run_dir(config, name, resume)
  if name is None:
    raise config_lib.ConfigError("a multi-process run needs --name: every process must name the "
                                 "same run directory")
  import numpy as np
  from jax.experimental import multihost_utils

  refused = None
  if jax.process_index() == 0:
    try:
      prepare_run_dir(config, name, resume)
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


def _expected_meta(config, env) -> dict:
  return {"env": config.env, "observation_size": env.observation_size,
          "action_size": env.action_size, "hidden_sizes": list(config.hidden_sizes),
          "num_envs": config.num_envs, "num_seeds": config.num_seeds}


def _enable_compilation_cache() -> None:
  import jax

  cache = os.environ.get("TPO_JAX_CACHE", os.path.join(os.getcwd(), ".cache", "jax"))
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def _host_row(metrics: dict, seeds: int) -> dict:
  """Host floats: the mean over seeds, and with several seeds each seed's returns too."""
  import numpy as np

  row = {k: float(np.mean(v)) for k, v in metrics.items()}
  if seeds > 1:
    for k in ("train/return", "eval/return"):
      if k in metrics:
        row.update({f"{k}/seed{i}": float(v) for i, v in enumerate(np.ravel(metrics[k]))})
  return row


def _uses_search(phases, iteration: int, switch_iteration: int) -> bool:
  """Algorithm 1, line 2: iteration i (0-based) is a TPO iteration iff i >= ρ·N."""
  if "tpo" not in phases:
    return False
  return tuple(phases) == ("tpo",) or iteration >= switch_iteration


def train(config: config_lib.Config, run_dir: str, phases=("ppo", "tpo"), restore: str | None = None,
          resume: bool = False, progress: bool = True, keep_steps: tuple[int, ...] = ()) -> dict:
  """Trains from scratch, from `restore`, or (resume) from the run's own latest checkpoint.

  Returns the final metrics (host floats). Writes config.json, metrics.*, tb/, checkpoints/.
  """
  import jax
  import jax.numpy as jnp
  import numpy as np

  from tpo_jax import envs, logger, parallel
  from tpo_jax import rollout as rollout_lib
  from tpo_jax import train_step as train_step_lib

  env = envs.load(config.env, config.episode_length)
  mesh = parallel.make_mesh(parallel.resolve_num_devices(config))  # checks B % D before compiling
  expected = _expected_meta(config, env)
  ckpt_dir = os.path.join(run_dir, "checkpoints")
  source = None
  if resume:
    if checkpoint_lib.latest_complete(ckpt_dir) is None:
      raise TrainError(f"--resume: no complete checkpoint in {ckpt_dir}")
    source = ckpt_dir
  elif restore:
    source = restore
  if source:  # read and check the metadata before compiling anything
    checkpoint_lib.check_compatible(checkpoint_lib.read_meta(source)[2], expected, source)

  # Several processes: process 0 alone writes the run's files; every process saves checkpoints
  # (orbax's multi-process save is collective: each writes its shards, process 0 the rest).
  primary = _is_primary()
  if primary:
    with open(os.path.join(run_dir, "config.json"), "w") as f:
      json.dump({**config.to_dict(), "phases": list(phases)}, f, indent=2)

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
        act = lambda k, obs, s: (networks.policy(params, obs)[0], {})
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
    interrupted["flag"] = True

  old_handler = signal.signal(signal.SIGINT, on_sigint)
  final_path = os.path.join(run_dir, "final_metrics.json")
  last = json.load(open(final_path)) if os.path.exists(final_path) else {}
  sps_start, steps_start = time.time(), None
  try:
    # ---- the pure part ends here: below, Python only loops, logs and saves ----
    for it in range(start, end):
      use_search = jnp.asarray(_uses_search(phases, it, config.switch_iteration))
      tick = time.time()
      state, metrics = step_fn(state, use_search)
      metrics = {k: np.asarray(v) for k, v in jax.device_get(metrics).items()}
      seconds = time.time() - tick
      env_steps = int(np.max(jax.device_get(state.env_steps)))
      if steps_start is None:  # the first iteration includes the compile
        sps_start, steps_start = time.time(), env_steps
      sps = (env_steps - steps_start) / max(time.time() - sps_start, 1e-9)
      row = _host_row(metrics, seeds)
      row["train/sps"] = sps
      row["train/iteration"] = it + 1
      row["train/iteration_seconds"] = seconds
      if not all(math.isfinite(row.get(k, 0.0)) for k in row if k.startswith(("ppo/", "tpo/",
                                                                               "sgd/"))):
        bad = [k for k in row if k.startswith(("ppo/", "tpo/", "sgd/"))
               and not math.isfinite(row[k])]
        raise NonFiniteError(f"non-finite {', '.join(bad)} at iteration {it + 1}; the last good "
                             f"checkpoint is kept in {ckpt_dir}")
      if it + 1 in eval_at:
        row.update(_host_row(jax.device_get(evaluate(state)), seeds))
      writer.write(env_steps, row)
      last = row
      if bar is not None:
        ret = row.get("train/return", float("nan"))
        phase = "tpo" if _uses_search(phases, it, config.switch_iteration) else "ppo"
        bar.set_postfix_str(f"{phase} steps={env_steps:,} sps={sps:,.0f} return={ret:.1f}")
        bar.update(1)
      if (it + 1) % config.checkpoint_every == 0 or it + 1 in (config.switch_iteration, end):
        save(state, it + 1)
      if interrupted["flag"]:
        save(state, it + 1)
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
      checkpoint_lib.latest_complete(os.path.join(ppo_dir, "checkpoints")) == config.num_iterations)
  if ppo_done:
    print(f"PPO branch already complete in {ppo_dir}")
    ppo = json.load(open(os.path.join(ppo_dir, "final_metrics.json")))
  else:
    resume_ppo = checkpoint_lib.latest_complete(os.path.join(ppo_dir, "checkpoints")) is not None
    print(f"PPO branch: {config.num_iterations} iterations -> {ppo_dir}"
          + (" (resuming)" if resume_ppo else ""))
    os.makedirs(ppo_dir, exist_ok=True)
    ppo = train(config, ppo_dir, ("ppo",), resume=resume_ppo, progress=progress,
                keep_steps=(switch,))
  os.makedirs(tpo_dir, exist_ok=True)
  resume_tpo = checkpoint_lib.latest_complete(os.path.join(tpo_dir, "checkpoints")) is not None
  source = os.path.join(ppo_dir, "checkpoints", str(switch))
  origin = "resuming its own checkpoint" if resume_tpo else f"from {source}"
  print(f"TPO branch: {origin}, iterations {switch}..{config.num_iterations} -> {tpo_dir}")
  tpo = train(config, tpo_dir, ("tpo",), restore=None if resume_tpo else source,
              resume=resume_tpo, progress=progress)
  summary = {"ppo": ppo, "tpo": tpo, "switch_iteration": switch}
  if _is_primary():
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
      json.dump(summary, f, indent=2)
  return summary


def main(argv: list[str] | None = None) -> int:
  try:
    args, config = parse(sys.argv[1:] if argv is None else argv)
    if args.distributed or os.environ.get("JAX_COORDINATOR_ADDRESS"):
      from tpo_jax import parallel

      parallel.initialize_distributed()  # before anything else touches jax
    run_dir = prepare_shared_run_dir(config, args.name, args.resume)
    if args.restore:  # fail before compiling on a bad checkpoint
      checkpoint_lib.read_meta(args.restore)
  except (config_lib.ConfigError, TrainError, checkpoint_lib.CheckpointError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(json.dumps({**config.to_dict(), "mode": args.mode, "run_dir": run_dir}))
  _enable_compilation_cache()
  try:
    if args.mode == "pair":
      if args.restore:
        raise TrainError("--restore is for --mode tpo or ppo; pair mode makes its own checkpoint")
      summary = run_pair(config, run_dir, progress=not args.no_progress)
      final = {k: {m: v.get(m) for m in ("train/return", "eval/return")}
               for k, v in summary.items() if isinstance(v, dict)}
      print(json.dumps(final))
    else:
      phases = ("ppo",) if args.mode == "ppo" else ("ppo", "tpo")
      last = train(config, run_dir, phases, restore=args.restore, resume=args.resume,
                   progress=not args.no_progress)
      print(json.dumps({k: last.get(k) for k in ("train/return", "eval/return")}))
  except KeyboardInterrupt:
    print(f"interrupted: checkpoint saved; continue with --resume --name "
          f"{os.path.basename(run_dir)}", file=sys.stderr)
    return 130
  except (TrainError, checkpoint_lib.CheckpointError, config_lib.ConfigError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
