"""Regenerates the saved PPO checkpoints the TPO regression guards start from
(tests/test_guards.py): tests/data/<task>_ppo, seed 0 of the CPU suite's
run of that task at its switch (128 envs x 16 steps, 50 PPO iterations).

  pendulum  train return about -275, deterministic about -193 (about a minute on CPU)
  reacher   brax's MJX reacher at solver 2 / 5, 50-step episodes (about two minutes on CPU)
  cartpole_swingup  the Control Suite's swing-up on MJX, 200-step episodes (about two minutes)

  python tests/make_guard_checkpoint.py [pendulum|reacher ...]   (default: all)
"""

import os
import shutil
import sys

import jax
import jax.numpy as jnp

from tpo_jax import checkpoint, envs, train_step
from tpo_jax import config as config_lib
from tpo_jax import train as train_cli

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
OVERRIDES = {
  "num_envs": 128,
  "unroll_length": 16,
  "minibatch_size": 128,
  "num_epochs": 10,
  "total_steps": 128 * 16 * 100,
  "num_simulations": 8,
  "num_actions": 8,
}
TASKS = ("pendulum", "reacher", "cartpole_swingup")
PPO_ITERATIONS = 50


def path(task: str) -> str:
  return os.path.join(DATA, f"{task}_ppo")


def config(task: str) -> config_lib.Config:
  return config_lib.make(task, overrides=OVERRIDES)


def main(tasks=TASKS):
  for task in tasks:
    c = config(task)
    env = envs.for_config(c)
    init_fn, step_fn = train_step.make_train_step(c, env, ("ppo",))
    step_fn = jax.jit(step_fn)
    state = jax.jit(init_fn)(jax.random.PRNGKey(0))
    for _ in range(PPO_ITERATIONS):
      state, metrics = step_fn(state, jnp.asarray(False))
    print(task, "train/return at the switch", float(metrics["train/return"]))
    shutil.rmtree(path(task), ignore_errors=True)
    saver = checkpoint.Checkpointer(os.path.join(path(task), "checkpoints"))
    saver.save(PPO_ITERATIONS, state, {**train_cli._expected_meta(c, env), "config": c.to_dict()})
    saver.close()


if __name__ == "__main__":
  main(sys.argv[1:] or TASKS)
