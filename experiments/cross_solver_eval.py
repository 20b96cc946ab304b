"""Deterministic returns of trained policies under other MJX solver settings than they trained on.

    python experiments/cross_solver_eval.py RUN_OR_CHECKPOINT... --solvers 0,0 1,4 4,10

For each checkpoint and each of its vmapped seeds, the policy mean plays --episodes fresh
episodes (one per env, the same keys for every solver) on the checkpoint's task with each solver
setting (iterations,ls_iterations; 0,0 is the task's XML). A policy trained on cheap physics that
only games that physics scores well on its own solver and badly on the XML's. Prints a markdown
table; --out appends one JSON line per (checkpoint, seed, solver).
"""

from __future__ import annotations

import argparse
import functools
import json

import jax

from tpo_jax import agent as agent_lib
from tpo_jax import cli, envs
from tpo_jax import rollout as rollout_lib


def evaluate(path: str, solvers, episodes: int, seed: int) -> list[dict]:
  rows = []
  for index, agent in enumerate(agent_lib.load_agents(path)):  # the checkpoint read once
    act = agent_lib.mean_actor(agent.networks, agent.params)
    for solver in solvers:
      env = envs.load(agent.config.env, agent.config.episode_length, solver)
      fn = jax.jit(
        functools.partial(rollout_lib.evaluate, env, act, agent.obs_stats, num_envs=episodes)
      )
      out = jax.device_get(fn(jax.random.PRNGKey(seed)))
      rows.append(
        {
          "checkpoint": agent.checkpoint,
          "trained_solver": [agent.config.solver_iterations, agent.config.solver_ls_iterations],
          "seed": agent.config.seed + index,
          "solver": list(envs.solver_of(env)),
          "return": float(out["eval/return"]),
          "return_std": float(out["eval/return_std"]),
          "episode_length": float(out["eval/episode_length"]),
        }
      )
      print(json.dumps(rows[-1]), flush=True)
  return rows


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("checkpoints", nargs="+")
  p.add_argument("--solvers", nargs="+", default=["0,0", "1,4"])
  p.add_argument("--episodes", type=int, default=16)
  p.add_argument("--seed", type=int, default=10_000)
  p.add_argument("--out", default=None)
  args = p.parse_args()
  cli.silence_import_noise(import_mujoco=True)
  solvers = [tuple(int(x) for x in s.split(",")) for s in args.solvers]
  rows = [r for path in args.checkpoints for r in evaluate(path, solvers, args.episodes, args.seed)]
  if args.out:
    with open(args.out, "a") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
  print(
    "| checkpoint | trained on | seed | " + " | ".join(f"solver {a}/{b}" for a, b in solvers) + " |"
  )
  print("|---|---|---|" + "---|" * len(solvers))
  for i in range(0, len(rows), len(solvers)):
    group = rows[i : i + len(solvers)]
    cells = " | ".join(f"{r['return']:.0f} (len {r['episode_length']:.0f})" for r in group)
    g = group[0]
    print(f"| {g['checkpoint']} | {g['trained_solver']} | {g['seed']} | {cells} |")


if __name__ == "__main__":
  main()
