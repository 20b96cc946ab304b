"""`make bench-scale`: weak scaling of the PPO and the TPO iteration over 1, 2, 4, 8 devices.

    python benchmarks/bench_scale.py --env ant,humanoid --out bench_scale.json
    # CPU smoke (4 fake devices, the tiny env, a minute):
    XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu \\
      python benchmarks/bench_scale.py --env point --ppo_envs 16 --tpo_envs 4 \\
        --num_simulations 4 --num_actions 4 --parallel_simulations 2 --iterations 2

For every env, phase (ppo, tpo) and device count D in --devices (those above the local device
count are skipped, with a note), one process runs the real train step (`train_step.py`, jitted by
`parallel.jit_train_step` exactly as `train.py` does) on a mesh of the first D devices:

  * weak scaling: the global batch grows with D. num_envs = D x --ppo_envs (PPO) or D x --tpo_envs
    (TPO), unroll_length U, and num_minibatches per epoch fixed, so minibatch_size = D x B x U /
    num_minibatches grows too (each device's share of a minibatch stays the same);
  * timing: one warm-up iteration compiles, then --iterations iterations are dispatched back to
    back and waited on with block_until_ready; env steps/s = iterations x num_envs x U / seconds.
    Real env steps only, as train/sps: the search's own env calls (K x (S+1) per real step with
    expand="all") are not counted;
  * efficiency = sps_D / (D x sps_1), the fraction of perfect linear scaling (the issue's goal is
    >= 0.9). Without D = 1 in --devices, the smallest D measured is the reference.

The TPO iteration starts from a fresh policy (the search costs the same whatever the weights).
Settings not given here are the "fast" preset's (`config.py`). JAX_DEFAULT_MATMUL_PRECISION is
set to "highest" unless already set, as in training. The device, jax version and every size are
in the JSON (--out) beside the Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from tpo_jax import config as config_lib  # noqa: E402
from tpo_jax import envs as envs_lib  # noqa: E402
from tpo_jax import parallel  # noqa: E402
from tpo_jax import train_step as train_step_lib  # noqa: E402

PHASES = ("ppo", "tpo")


class BenchError(ValueError):
  """A bad benchmark setting; one line for the user."""


def _ints(text: str) -> list[int]:
  return [int(x) for x in text.split(",") if x]


def _names(text: str) -> list[str]:
  return [x for x in text.split(",") if x]


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--env", default="ant,humanoid", help="comma-separated envs")
  p.add_argument("--phases", default="ppo,tpo")
  p.add_argument("--devices", default="1,2,4,8", help="device counts D to measure")
  p.add_argument("--ppo_envs", type=int, default=1024, help="envs per device, PPO iteration")
  p.add_argument("--tpo_envs", type=int, default=128, help="envs per device, TPO iteration")
  p.add_argument("--unroll_length", type=int, default=16)
  p.add_argument("--num_minibatches", type=int, default=16, help="per epoch, whatever D")
  p.add_argument("--num_epochs", type=int, default=None, help="(default: the fast preset's)")
  p.add_argument("--num_simulations", type=int, default=32)
  p.add_argument("--num_actions", type=int, default=32)
  p.add_argument("--parallel_simulations", type=int, default=8)
  p.add_argument("--iterations", type=int, default=5, help="timed iterations per measurement")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--out", default=None, help="write the results as JSON to this path")
  return p


def make_config(args, env: str, phase: str, num_devices: int) -> config_lib.Config:
  """The effective config of one measurement: global batch D x per-device envs."""
  per_device = args.ppo_envs if phase == "ppo" else args.tpo_envs
  num_envs = num_devices * per_device
  horizon = num_envs * args.unroll_length
  if horizon % args.num_minibatches:
    raise BenchError(
      f"num_minibatches {args.num_minibatches} must divide the horizon "
      f"{num_envs} x {args.unroll_length} = {horizon} ({phase}, D={num_devices})"
    )
  overrides = {
    "num_envs": num_envs,
    "unroll_length": args.unroll_length,
    "minibatch_size": horizon // args.num_minibatches,
    "num_devices": num_devices,
    "total_steps": horizon * (args.iterations + 1),
    "seed": args.seed,
    "num_simulations": args.num_simulations,
    "num_actions": args.num_actions,
    "parallel_simulations": args.parallel_simulations,
  }
  if args.num_epochs is not None:
    overrides["num_epochs"] = args.num_epochs
  return config_lib.make(env, "fast", overrides)


def measure(config: config_lib.Config, env: envs_lib.Env, phase: str, iterations: int) -> dict:
  """Env steps/s of `iterations` train steps of one phase on a mesh of config.num_devices."""
  mesh = parallel.make_mesh(parallel.resolve_num_devices(config))
  init_fn, step_fn = train_step_lib.make_train_step(config, env, phases=(phase,))
  key = jax.random.PRNGKey(config.seed)
  init_fn, step_fn, _ = parallel.jit_train_step(init_fn, step_fn, key, mesh)
  use_search = jnp.asarray(phase == "tpo")

  state = jax.block_until_ready(init_fn(key))
  start = time.perf_counter()
  state, metrics = jax.block_until_ready(step_fn(state, use_search))
  warmup_s = time.perf_counter() - start

  start = time.perf_counter()
  for _ in range(iterations):
    state, metrics = step_fn(state, use_search)
  jax.block_until_ready((state, metrics))
  seconds = time.perf_counter() - start
  steps = iterations * config.horizon
  return {
    "steps_per_s": steps / seconds,
    "iteration_s": seconds / iterations,
    "compile_s": max(warmup_s - seconds / iterations, 0.0),
    "env_steps": steps,
    "nonfinite_resets": float(metrics["rollout/nonfinite_resets"]),
  }


def add_efficiency(rows: list[dict]) -> None:
  """efficiency = sps_D / (D / D_ref x sps_ref), D_ref the smallest D of each (env, phase)."""
  for row in rows:
    same = [r for r in rows if (r["env"], r["phase"]) == (row["env"], row["phase"])]
    ref = min(same, key=lambda r: r["devices"])
    ideal = ref["steps_per_s"] * row["devices"] / ref["devices"]
    row["efficiency"] = row["steps_per_s"] / ideal
    row["reference_devices"] = ref["devices"]


def table(rows: list[dict]) -> str:
  header = [
    "device",
    "env",
    "phase",
    "D",
    "envs (per device)",
    "minibatch",
    "S x K (P)",
    "iteration s",
    "env steps/s",
    "efficiency",
    "compile s",
  ]
  lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
  for r in rows:
    search = (
      f"{r['num_simulations']} x {r['num_actions']} ({r['parallel_simulations']})"
      if r["phase"] == "tpo"
      else "-"
    )
    cells = [
      r["device"],
      r["env"],
      r["phase"],
      str(r["devices"]),
      f"{r['num_envs']:,} ({r['num_envs'] // r['devices']:,})",
      f"{r['minibatch_size']:,}",
      search,
      f"{r['iteration_s']:.3f}",
      f"{r['steps_per_s']:,.0f}",
      f"{r['efficiency']:.2f}",
      f"{r['compile_s']:.1f}",
    ]
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
  available = jax.device_count()
  wanted = sorted(set(_ints(args.devices)))
  counts = [d for d in wanted if 1 <= d <= available]
  phases = _names(args.phases)
  try:
    if args.iterations < 1:
      raise BenchError(f"--iterations must be >= 1, got {args.iterations}")
    if not counts:
      raise BenchError(f"none of --devices {args.devices} fits the {available} local device(s)")
    if set(phases) - set(PHASES) or not phases:
      raise BenchError(f"--phases must be a subset of {', '.join(PHASES)}, got {args.phases!r}")
    configs = {
      (env, phase, d): make_config(args, env, phase, d)
      for env in _names(args.env)
      for phase in phases
      for d in counts
    }
  except (config_lib.ConfigError, BenchError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  skipped = [d for d in wanted if d not in counts]
  device = jax.devices()[0]
  note = f" (skipped {skipped}: not enough devices)" if skipped else ""
  print(
    f"device {device.device_kind} ({device.platform}) x {available}, jax {jax.__version__}; "
    f"measuring D = {counts}{note}",
    file=sys.stderr,
  )

  rows = []
  for env_name in _names(args.env):
    env = None
    for phase in phases:
      for d in counts:
        config = configs[(env_name, phase, d)]
        env = env or envs_lib.load(env_name, config.episode_length)
        result = measure(config, env, phase, args.iterations)
        rows.append(
          {
            "device": device.device_kind,
            "env": env_name,
            "phase": phase,
            "devices": d,
            "num_envs": config.num_envs,
            "unroll_length": config.unroll_length,
            "minibatch_size": config.minibatch_size,
            "num_minibatches": config.num_minibatches,
            "num_epochs": config.num_epochs,
            "num_simulations": config.search.num_simulations,
            "num_actions": config.search.num_actions,
            "parallel_simulations": config.search.parallel_simulations,
            **result,
          }
        )
        print(
          f"{env_name} {phase} D={d}: {result['steps_per_s']:,.0f} steps/s "
          f"({result['iteration_s']:.3f} s/iteration, compile {result['compile_s']:.1f} s)",
          file=sys.stderr,
        )
  add_efficiency(rows)
  print(table(rows))
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
      json.dump(
        {
          "device": device.device_kind,
          "platform": device.platform,
          "local_devices": available,
          "jax": jax.__version__,
          "matmul_precision": os.environ.get("JAX_DEFAULT_MATMUL_PRECISION"),
          "iterations": args.iterations,
          "skipped_devices": skipped,
          "rows": rows,
        },
        f,
        indent=2,
      )
  return 0


if __name__ == "__main__":
  sys.exit(main())
