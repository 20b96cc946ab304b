"""Latency of one batched MJX env step: the quantity L that bounds the TPO phase's speed.

    python benchmarks/bench_latency.py --env hopper --batch 128,1024,4096 --out lat.json
    python benchmarks/bench_latency.py --env hopper --iterations 1 --ls_iterations 4

Each figure is the median over --repeats calls of a jitted lax.scan of --steps calls of
jax.vmap(env.step) on B states (the physics alone, no networks), divided by --steps. The TPO
phase makes (S/P + 1) such calls per decision, one after another, so this latency times the
number of rounds is the floor of a decision's cost.

XLA flags (command buffers, CUDA graphs) are read when jax initialises, so a comparison of flag
sets runs this script once per set in separate processes, e.g.
    XLA_FLAGS=--xla_gpu_enable_command_buffer= python benchmarks/bench_latency.py ...
and --label names the set in the JSON. --iterations / --ls_iterations override the MJX solver's
options of the env (brax's ant and humanoid already use 1 / 4; hopper and walker2d use
MuJoCo's defaults); the reward of a random-action rollout is reported so that a setting which
changes the physics shows it.
"""

from __future__ import annotations

import argparse
import json
import os

import bench_search  # beside this script: the same raw rollout and timing
import jax
import jax.numpy as jnp

from tpo_jax import envs


def _ints(text: str) -> list[int]:
  return [int(x) for x in text.split(",") if x]


def _solver_override(env: envs.BraxEnv, iterations: int | None, ls_iterations: int | None):
  params = {}
  if iterations is not None:
    params["opt.iterations"] = iterations
  if ls_iterations is not None:
    params["opt.ls_iterations"] = ls_iterations
  if params:
    env._env.sys = env._env.sys.tree_replace(params)


def measure(env, batch: int, steps: int, repeats: int) -> dict:
  rollout, states, actions = bench_search.random_rollout(env, batch, steps, seed=0)
  compile_s, seconds = bench_search._time(rollout, states, actions, repeats=repeats)
  return {
    "batch": batch,
    "steps": steps,
    "compile_s": round(compile_s, 2),
    "ms_per_step": 1e3 * seconds / steps,
    "env_steps_per_s": batch * steps / seconds,
    "mean_reward": float(jnp.mean(rollout(states, actions))),
  }


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("--env", default="hopper")
  p.add_argument("--batch", type=_ints, default=[128, 1024])
  p.add_argument("--steps", type=int, default=50, help="env steps per timed scan")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--iterations", type=int, default=None, help="MJX solver iterations override")
  p.add_argument("--ls_iterations", type=int, default=None, help="line-search iterations override")
  p.add_argument("--label", default="default", help="name of this flag set in the JSON")
  p.add_argument("--out", default=None, help="append one JSON line per batch to this file")
  args = p.parse_args()

  env = envs.load(args.env)
  if isinstance(env, envs.BraxEnv):
    _solver_override(env, args.iterations, args.ls_iterations)
    opt = env.sys.opt
    solver = {"iterations": int(opt.iterations), "ls_iterations": int(opt.ls_iterations)}
  else:
    solver = {}
  for batch in args.batch:
    row = {
      "env": args.env,
      "label": args.label,
      "device": str(jax.devices()[0].device_kind),
      "jax": jax.__version__,
      "xla_flags": os.environ.get("XLA_FLAGS", ""),
      **solver,
      **measure(env, batch, args.steps, args.repeats),
    }
    print(json.dumps(row))
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
  main()
