"""How far MJX solver caps move a task's physics: the same random-action rollout per setting.

    python experiments/solver_agreement.py hopper --solvers 4,50 4,10 1,4

B envs from the same reset keys play the same T uniform random actions under each setting
(iterations,ls_iterations; 0,0 is the task's XML). Prints, against the first setting: whether
the observations are bit-identical, the largest observation difference, the summed reward, and
each setting's time per batched step on this machine. Chaotic contacts make any change grow, so
"identical" is the strong result; the summed reward says how much the task itself moved.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

from tpo_jax import cli, envs


def rollout(name: str, solver, batch: int, steps: int):
  env = envs.load(name, None, solver)
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, batch, env.action_size), minval=-1)

  @jax.jit
  def run(keys, actions):
    def body(state, action):
      state = jax.vmap(env.step)(state, action)
      return state, (state.obs, state.reward)

    return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)[1]

  jax.block_until_ready(run(keys, actions))  # compile
  start = time.perf_counter()
  obs, reward = jax.block_until_ready(run(keys, actions))
  ms = 1e3 * (time.perf_counter() - start) / steps
  return envs.solver_of(env), np.asarray(obs), np.asarray(reward), ms


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("env")
  p.add_argument("--solvers", nargs="+", default=["0,0", "1,4"])
  p.add_argument("--batch", type=int, default=32)
  p.add_argument("--steps", type=int, default=300)
  args = p.parse_args()
  cli.silence_import_noise(import_mujoco=True)
  device = jax.devices()[0].device_kind
  print(f"{args.env}, {args.batch} envs x {args.steps} random steps, {device}")
  print("| solver | identical to the first | max abs obs difference | reward sum | ms per step |")
  print("|---|---|---|---|---|")
  first = None
  for text in args.solvers:
    solver, obs, reward, ms = rollout(
      args.env, tuple(int(x) for x in text.split(",")), args.batch, args.steps
    )
    if first is None:
      first = obs
    same = bool(np.array_equal(obs, first))
    diff = np.abs(obs - first)
    worst = float(np.max(diff[np.isfinite(diff)])) if np.isfinite(diff).any() else float("nan")
    print(f"| {solver[0]} / {solver[1]} | {same} | {worst:.3g} | {reward.sum():.1f} | {ms:.2f} |")


if __name__ == "__main__":
  main()
