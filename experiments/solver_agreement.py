"""How far MJX solver caps move a task's physics: the same random-action rollout per setting.

    python experiments/solver_agreement.py hopper --solvers 4,50 4,10 1,4
    python experiments/solver_agreement.py reacher --actions bang --steps 1000

B envs from the same reset keys play the same T random actions under each setting
(iterations,ls_iterations; 0,0 is the task's XML): uniform in [-1, 1] (`--actions uniform`),
±1 held for 10 steps at a time (`bang`, which drives joints into their limits), or a slow random
walk (`smooth`). Without `--reset` an ended episode plays on (past a termination too); with it
the env restarts from its reset state, as in training. Prints, against the first setting: whether
the observations are bit-identical, the largest observation difference, the summed reward, and
each setting's time per batched step on this machine. Chaotic contacts make any change grow, so
"identical" is the strong result; the summed reward says how much the task itself moved.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from tpo_jax import cli, envs


def random_actions(kind: str, steps: int, batch: int, size: int) -> jax.Array:
  """[steps, batch, size] actions in [-1, 1], the same for every solver setting."""
  key = jax.random.PRNGKey(1)
  if kind == "uniform":
    return jax.random.uniform(key, (steps, batch, size), minval=-1)
  if kind == "bang":
    signs = jax.random.rademacher(key, ((steps + 9) // 10, batch, size), dtype=jnp.float32)
    return jnp.repeat(signs, 10, axis=0)[:steps]
  noise = 0.1 * jax.random.normal(key, (steps, batch, size))
  return jnp.clip(jnp.cumsum(noise, axis=0), -1.0, 1.0)


def rollout(name: str, solver, batch: int, steps: int, kind: str = "uniform", reset: bool = False):
  env = envs.load(name, None, solver)
  keys = jax.random.split(jax.random.PRNGKey(0), batch)
  actions = random_actions(kind, steps, batch, env.action_size)

  @jax.jit
  def run(keys, actions):
    first = jax.vmap(env.reset)(keys)

    def body(state, action):
      state = jax.vmap(env.step)(state, action)
      out = (state.obs, state.reward, state.done)
      if reset:  # as rollout.py: an env whose episode ended restarts from its reset state
        done = state.done
        state = jax.tree.map(
          lambda new, old: jnp.where(jnp.reshape(done, (-1,) + (1,) * (old.ndim - 1)), new, old),
          first,
          state,
        )
      return state, out

    return jax.lax.scan(body, first, actions)[1]

  jax.block_until_ready(run(keys, actions))  # compile
  start = time.perf_counter()
  obs, reward, done = jax.block_until_ready(run(keys, actions))
  ms = 1e3 * (time.perf_counter() - start) / steps
  return envs.solver_of(env), np.asarray(obs), np.asarray(reward), int(np.sum(done)), ms


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
  p.add_argument("env")
  p.add_argument("--solvers", nargs="+", default=["0,0", "1,4"])
  p.add_argument("--batch", type=int, default=32)
  p.add_argument("--steps", type=int, default=300)
  p.add_argument("--actions", choices=("uniform", "bang", "smooth"), default="uniform")
  p.add_argument("--reset", action="store_true", help="restart an env when its episode ends")
  args = p.parse_args()
  cli.silence_import_noise(import_mujoco=True)
  device = jax.devices()[0].device_kind
  resets = ", auto-reset" if args.reset else ""
  print(
    f"{args.env}, {args.batch} envs x {args.steps} {args.actions} random steps{resets}, {device}"
  )
  print(
    "| solver | identical to the first | max abs obs difference | reward sum | episode ends "
    "| ms per step |"
  )
  print("|---|---|---|---|---|---|")
  first = None
  for text in args.solvers:
    solver, obs, reward, ends, ms = rollout(
      args.env,
      tuple(int(x) for x in text.split(",")),
      args.batch,
      args.steps,
      args.actions,
      args.reset,
    )
    if first is None:
      first = obs
    same = bool(np.array_equal(obs, first))
    diff = np.abs(obs - first)
    worst = float(np.max(diff[np.isfinite(diff)])) if np.isfinite(diff).any() else float("nan")
    print(
      f"| {solver[0]} / {solver[1]} | {same} | {worst:.3g} | {reward.sum():.1f} | {ends} "
      f"| {ms:.2f} |"
    )


if __name__ == "__main__":
  main()
