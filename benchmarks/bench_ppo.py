"""`make bench-ppo`: our PPO phase against `brax.training.agents.ppo.train`, matched, in one run.

    python benchmarks/bench_ppo.py --env ant --num_envs 2048 --unroll_length 16 \
        --minibatch_size 2048 --num_epochs 4 --iterations 20 --out bench_ppo_ant.json

Both trainers run on the same device in the same process, on the same brax MJX env object (the
one `tpo_jax.envs` wraps: `brax.envs.get_environment(env, backend="mjx")`, or our MJX swimmer),
and the script prints env steps/s of each and the ratio ours / brax as a Markdown table (and as
JSON to --out). On GPU set JAX_DEFAULT_MATMUL_PRECISION=highest (this script sets it by default,
before jax is imported; it applies to both sides), so neither side gets TF32 matmuls for free.

Matched config. Ours is `config.make(env, "fast", overrides)` with num_envs B, unroll_length U,
minibatch_size m and num_epochs E: an iteration plays T = B*U transitions, then E epochs of
M = T/m Adam steps on shuffled minibatches of m transitions. Brax's PPO is mapped onto it as

    brax num_envs              = B
    brax unroll_length         = U
    brax num_minibatches       = M = B*U/m
    brax batch_size            = B/M   (sequences of U steps per minibatch; needs M | B)
    brax num_updates_per_batch = E

so that brax's training step (batch_size*num_minibatches/num_envs = 1 unroll of every env)
collects env_step_per_training_step = batch_size*U*num_minibatches = T transitions, and each of
its M*E SGD steps sees batch_size*U = m transitions, as ours. Both use 64-64 tanh MLPs for the
policy (2A outputs: mean and a state-dependent scale) and the value; observation normalisation;
Adam with the same learning rate, global-norm clip, clip epsilon, discount, GAE lambda and value
coefficient; entropy cost 0. What remains different is each trainer's own design: brax shuffles
whole U-step sequences and recomputes GAE per minibatch, squashes its Gaussian with tanh and
auto-resets to the episode's first state; we shuffle transitions, compute GAE once per iteration
and auto-reset from a pool of fresh resets drawn per rollout.

Timing. Ours: init and train step are jitted (the step donates its state, as `train.py`); one
warm-up iteration compiles, then `--iterations` iterations are dispatched back to back and timed
to `jax.block_until_ready`; steps/s = iterations*T / seconds. Brax: `train` runs `num_evals - 1`
epochs of S training steps (one fused, pmapped program each) and calls `progress_fn` after each
with its metrics; `training/walltime` there sums only the epochs' own time (dispatch to
`block_until_ready` of the metrics), so eval rollouts and host work between epochs are outside
it, and `run_evals=False` turns brax's evaluations off altogether. The first epoch holds the
compile; steps/s is measured from the first callback to the last: (steps_last - steps_first) /
(walltime_last - walltime_first). "compile s" is, for both, the first call's time minus the steady
time of the iterations it ran. The JSON also keeps brax's per-epoch times and the host wall time
between callbacks (which adds brax's Python between epochs).

Shim: brax 0.14.2's trainer calls `jax.device_put_replicated`, which jax 0.10 turned into a
deprecation error and jax 0.11 removed. If it is missing, we install an equivalent built on
public APIs before importing the trainer: each leaf on a new leading axis of len(devices), one
slice per device, as a NamedSharding over a 1-D mesh (jax's own implementation). The mesh axis is
named as brax's pmap axis ("i"): the new `jax.pmap` (jit + shard_map) returns NamedShardings on
a mesh of that name, and a state put on a differently named mesh makes the second epoch compile
the whole training program again. Nothing else brax's PPO path uses (`jax.pmap`,
`jax.tree_util.*`, `jax.local_devices`, `jax.process_count`) is gone.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import sys
import time

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from tpo_jax import config as config_lib  # noqa: E402
from tpo_jax import envs as envs_lib  # noqa: E402

BRAX_INTERVALS = 4  # timed brax epochs (after the compiling one), when --iterations allows


class BenchError(ValueError):
  """A bad benchmark setting; one line for the user."""


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--env", default="ant")
  p.add_argument("--num_envs", type=int, default=2048)
  p.add_argument("--unroll_length", type=int, default=16)
  p.add_argument(
    "--minibatch_size",
    type=int,
    default=2048,
    help="transitions per SGD step (ours); brax gets the same number of minibatches",
  )
  p.add_argument("--num_epochs", type=int, default=4)
  p.add_argument("--iterations", type=int, default=20, help="timed training iterations per side")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=None, help="write the results as JSON to this path")
  p.add_argument("--skip_brax", action="store_true", help="time our PPO only")
  return p


def make_config(args) -> config_lib.Config:
  overrides = {
    "num_envs": args.num_envs,
    "unroll_length": args.unroll_length,
    "minibatch_size": args.minibatch_size,
    "num_epochs": args.num_epochs,
    "seed": args.seed,
  }
  config = config_lib.make(args.env, "fast", overrides)
  if args.iterations < 1:
    raise BenchError(f"--iterations must be >= 1, got {args.iterations}")
  if not args.skip_brax:
    if args.env not in envs_lib.MJX_ENVS:
      raise BenchError(
        f"brax's PPO needs an MJX env ({', '.join(envs_lib.MJX_ENVS)}); "
        f"got {args.env!r} (or pass --skip_brax)"
      )
    if config.num_envs % config.num_minibatches:
      raise BenchError(
        f"num_minibatches {config.num_minibatches} (= num_envs*unroll_length/"
        f"minibatch_size) must divide num_envs {config.num_envs} for brax's "
        f"batch_size = num_envs/num_minibatches"
      )
  return config


# ------------------------------------------------------------------------------------------------
# Ours.


def bench_ours(config: config_lib.Config, env: envs_lib.Env, iterations: int) -> dict:
  from tpo_jax import train_step as train_step_lib

  init_fn, step_fn = train_step_lib.make_train_step(config, env, phases=("ppo",))
  init_fn, step_fn = jax.jit(init_fn), jax.jit(step_fn, donate_argnums=0)
  use_search = jnp.zeros((), jnp.bool_)

  start = time.perf_counter()
  state = jax.block_until_ready(init_fn(jax.random.PRNGKey(config.seed)))
  init_s = time.perf_counter() - start

  start = time.perf_counter()
  state, metrics = step_fn(state, use_search)
  jax.block_until_ready((state, metrics))
  warmup_s = time.perf_counter() - start

  start = time.perf_counter()
  for _ in range(iterations):
    state, metrics = step_fn(state, use_search)
  jax.block_until_ready((state, metrics))
  seconds = time.perf_counter() - start

  steps = iterations * config.horizon
  return {
    "steps_per_s": steps / seconds,
    "seconds": seconds,
    "iterations": iterations,
    "env_steps": steps,
    "compile_s": max(warmup_s - seconds / iterations, 0.0),
    "warmup_s": warmup_s,
    "init_s": init_s,
    "return": float(metrics["train/return"]),
  }


# ------------------------------------------------------------------------------------------------
# Brax.


BRAX_PMAP_AXIS = "i"  # brax.training.agents.ppo.train._PMAP_AXIS_NAME


def _device_put_replicated(x, devices, axis_name: str = BRAX_PMAP_AXIS):
  """jax's removed `device_put_replicated`: each leaf on a new leading axis, one row a device.

  The mesh axis carries brax's pmap axis name, so the pmapped epoch's outputs have the same
  sharding as this state and its second call hits the compile cache.
  """
  devices = list(devices)
  if not devices:
    raise ValueError("device_put_replicated needs a non-empty sequence of devices")
  mesh = jax.sharding.Mesh(np.array(devices), (axis_name,))
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axis_name))

  def put(leaf):
    leaf = jnp.asarray(leaf)
    rows = [jax.device_put(leaf[None], d) for d in devices]
    return jax.make_array_from_single_device_arrays((len(devices),) + leaf.shape, sharding, rows)

  return jax.tree.map(put, x)


def patch_jax_for_brax() -> list[str]:
  """Installs the jax APIs brax 0.14.2's trainers call and this jax lacks; returns their names."""
  patched = []
  if not hasattr(jax, "device_put_replicated"):
    jax.device_put_replicated = _device_put_replicated
    patched.append("device_put_replicated")
  return patched


def brax_schedule(iterations: int) -> tuple[int, int]:
  """(timed epochs, training steps per epoch): their product covers at least `iterations`."""
  intervals = min(BRAX_INTERVALS, iterations)
  return intervals, -(-iterations // intervals)


def bench_brax(config: config_lib.Config, env: envs_lib.Env, iterations: int) -> dict:
  patched = patch_jax_for_brax()
  from brax.training.agents.ppo import networks as ppo_networks
  from brax.training.agents.ppo import train as ppo_train
  from flax import linen

  axis = getattr(ppo_train, "_PMAP_AXIS_NAME", BRAX_PMAP_AXIS)
  if patched and axis != BRAX_PMAP_AXIS:
    jax.device_put_replicated = functools.partial(_device_put_replicated, axis_name=axis)
  intervals, per_epoch = brax_schedule(iterations)
  epochs = intervals + 1  # the first one compiles
  horizon, num_minibatches = config.horizon, config.num_minibatches
  calls = []

  def progress_fn(step, metrics):
    calls.append((int(step), float(metrics["training/walltime"]), time.perf_counter()))

  network_factory = functools.partial(
    ppo_networks.make_ppo_networks,
    policy_hidden_layer_sizes=config.hidden_sizes,
    value_hidden_layer_sizes=config.hidden_sizes,
    activation=linen.tanh,
  )
  start = time.perf_counter()
  ppo_train.train(
    environment=env._env,  # the brax PipelineEnv our `BraxEnv` wraps; brax wraps it itself
    num_timesteps=epochs * per_epoch * horizon,
    episode_length=config.episode_length,
    num_envs=config.num_envs,
    unroll_length=config.unroll_length,
    batch_size=config.num_envs // num_minibatches,
    num_minibatches=num_minibatches,
    num_updates_per_batch=config.num_epochs,
    normalize_observations=True,
    learning_rate=config.learning_rate,
    entropy_cost=0.0,
    discounting=config.discount,
    gae_lambda=config.gae_lambda,
    clipping_epsilon=config.clip_eps,
    max_grad_norm=config.max_grad_norm,
    normalize_advantage=config.normalize_advantages,
    vf_loss_coefficient=config.value_coef,
    network_factory=network_factory,
    seed=config.seed,
    num_evals=epochs + 1,  # brax runs num_evals - 1 epochs
    num_eval_envs=1,
    run_evals=False,
    progress_fn=progress_fn,
  )
  total_s = time.perf_counter() - start
  if len(calls) != epochs:
    raise RuntimeError(f"brax called progress_fn {len(calls)} times, expected {epochs}")

  (step0, wall0, host0), (step1, wall1, host1) = calls[0], calls[-1]
  epoch_s = [calls[0][1]] + [b[1] - a[1] for a, b in zip(calls, calls[1:], strict=False)]
  seconds = wall1 - wall0
  steady_epoch_s = seconds / intervals
  if max(epoch_s[1:]) > 1.5 * statistics.median(epoch_s[1:]):
    print(
      f"warning: uneven brax epochs {[round(s, 3) for s in epoch_s]} s (a recompile?)",
      file=sys.stderr,
    )
  return {
    "steps_per_s": (step1 - step0) / seconds,
    "seconds": seconds,
    "iterations": intervals * per_epoch,
    "env_steps": step1 - step0,
    "compile_s": max(epoch_s[0] - steady_epoch_s, 0.0),
    "steps_per_s_host_wall": (step1 - step0) / (host1 - host0),
    "epoch_s": epoch_s,
    "iterations_per_epoch": per_epoch,
    "total_s": total_s,
    "batch_size": config.num_envs // num_minibatches,
    "num_minibatches": num_minibatches,
    "patched_jax": patched,
  }


# ------------------------------------------------------------------------------------------------
# Report.


def _fmt(x, digits=0) -> str:
  return "n/a" if x is None else f"{x:,.{digits}f}"


def table(result: dict) -> str:
  ours, brax = result["ours"], result.get("brax")
  header = [
    "device",
    "env",
    "num_envs",
    "unroll",
    "minibatches",
    "epochs",
    "ours steps/s",
    "brax steps/s",
    "ours/brax",
    "ours compile s",
    "brax compile s",
  ]
  row = [
    result["device"],
    result["env"],
    str(result["num_envs"]),
    str(result["unroll_length"]),
    str(result["num_minibatches"]),
    str(result["num_epochs"]),
    _fmt(ours["steps_per_s"]),
    _fmt(brax and brax["steps_per_s"]),
    _fmt(result["ratio"], 2),
    _fmt(ours["compile_s"], 1),
    _fmt(brax and brax["compile_s"], 1),
  ]
  lines = [
    "| " + " | ".join(header) + " |",
    "|" + "|".join("---" for _ in header) + "|",
    "| " + " | ".join(row) + " |",
  ]
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
  try:
    config = make_config(args)
  except (config_lib.ConfigError, BenchError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  env = envs_lib.load(config.env, config.episode_length)
  device = jax.devices()[0]
  print(
    f"device {device.device_kind} ({device.platform}), jax {jax.__version__}, env {config.env}"
    f", T = {config.num_envs} x {config.unroll_length}, {config.num_minibatches} minibatches "
    f"of {config.minibatch_size}, {config.num_epochs} epochs, {args.iterations} iterations",
    file=sys.stderr,
  )

  ours = bench_ours(config, env, args.iterations)
  print(
    f"ours: {ours['steps_per_s']:,.0f} steps/s (compile {ours['compile_s']:.1f} s)", file=sys.stderr
  )
  brax = None
  if not args.skip_brax:
    brax = bench_brax(config, env, args.iterations)
    print(
      f"brax: {brax['steps_per_s']:,.0f} steps/s (compile {brax['compile_s']:.1f} s)",
      file=sys.stderr,
    )

  import brax as brax_pkg

  result = {
    "device": device.device_kind,
    "platform": device.platform,
    "jax": jax.__version__,
    "brax_version": brax_pkg.__version__,
    "matmul_precision": os.environ.get("JAX_DEFAULT_MATMUL_PRECISION"),
    "env": config.env,
    "num_envs": config.num_envs,
    "unroll_length": config.unroll_length,
    "minibatch_size": config.minibatch_size,
    "num_minibatches": config.num_minibatches,
    "num_epochs": config.num_epochs,
    "hidden_sizes": list(config.hidden_sizes),
    "iterations": args.iterations,
    "ours": ours,
    "brax": brax,
    "ratio": ours["steps_per_s"] / brax["steps_per_s"] if brax else None,
  }
  print(table(result))
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
      json.dump(result, f, indent=2)
  return 0


if __name__ == "__main__":
  sys.exit(main())
